"""The learned reward terms and what each policy is paid: the learner's side of the rewards.

The environment (:mod:`racon_warp.task.rewards`) computes the task terms from the simulation
(r_g, r~_g, r_ref and its parts); the terms below come from the learner's networks, computed
here from the observations the step returned:

- prior: from the discriminator output d on the step's sample (s_t, s_t+1[, s~_t+2]), in the
  form of its loss: least squares gives r_prior = alpha max(0, 1 - (d - 1)^2 / 4) (bounded,
  AMP's); BCE r_prior = -alpha log max(1 - D, eps), D = sigmoid(d) (the paper's).
- mutual information (ASE's skill pre-training, :mod:`.skills`): from the encoder's unit mean
  direction mu(s_t, s_t+1) and the step's unit latent z, r_mi = kappa max(0, mu . z), the von
  Mises-Fisher log-likelihood up to its constant, clipped at 0.

:func:`policy_rewards` combines both kinds with the weights of
:class:`~racon_warp.task.rewards.RewardConfig`: controller r = w_g r_g + w_ref r_ref + w_prior
r_prior + w_mi r_mi; retriever r_retr = w~_g r~_g + w_prior r_prior.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
import warp as wp

from ..task.rewards import RewardConfig

wp.set_module_options({"enable_backward": False})  # rewards are never differentiated

LEARNED_TERMS = ("r_prior", "r_mi")
"""The terms a learner computes from its networks (zeros where it has no such network)."""

PRIOR_LSQ = wp.constant(0)
"""Prior form of the least-squares discriminator: max(0, 1 - (d - 1)^2 / 4), bounded in [0, 1]."""
PRIOR_BCE = wp.constant(1)
"""Prior form of the BCE discriminator (the paper's): -log max(1 - D, eps), D = sigmoid(d)."""


@wp.kernel
def prior_reward_kernel(
    # in
    logits: wp.array[float],  # (N,) discriminator outputs d
    form: int,  # PRIOR_LSQ or PRIOR_BCE
    alpha: float,
    eps: float,
    # out
    reward: wp.array[float],  # (N,) alpha * prior(d)
):
    i = wp.tid()
    x = logits[i]
    if form == PRIOR_LSQ:
        reward[i] = alpha * wp.max(0.0, 1.0 - 0.25 * (x - 1.0) * (x - 1.0))
    else:
        # -log(1 - sigmoid(x)) = softplus(x), computed without the cancellation of 1 - D
        softplus = wp.max(x, 0.0) + wp.log(1.0 + wp.exp(-wp.abs(x)))
        reward[i] = alpha * wp.min(softplus, -wp.log(eps))


@wp.kernel
def mutual_information_reward_kernel(
    # in
    mean_direction: wp.array2d[float],  # (N, D) the encoder's unit mean direction mu(s_t, s_t+1)
    latent: wp.array2d[float],  # (N, D) the unit latent z the step was taken under
    kappa: float,  # von Mises-Fisher concentration
    # out
    reward: wp.array[float],  # (N,) kappa * max(0, mu . z)
):
    i = wp.tid()
    dot = float(0.0)
    for j in range(latent.shape[1]):
        dot += mean_direction[i, j] * latent[i, j]
    reward[i] = kappa * wp.max(dot, 0.0)


def prior_reward(logits: torch.Tensor, loss: str, config: RewardConfig) -> torch.Tensor:
    """r_prior (N,) from discriminator outputs d (N,) of a discriminator trained with ``loss``
    (``lsq`` or ``bce``), with ``config``'s alpha and eps."""
    form = {"lsq": PRIOR_LSQ, "bce": PRIOR_BCE}[loss]
    logits = logits.detach().contiguous()
    out = torch.empty_like(logits)
    wp.launch(
        prior_reward_kernel, dim=logits.shape[0], inputs=[wp.from_torch(logits), form, config.prior_alpha, config.prior_eps],
        outputs=[wp.from_torch(out)], device=wp.device_from_torch(logits.device),
    )  # fmt: skip
    return out


def mutual_information_reward(mean_direction: torch.Tensor, latent: torch.Tensor, kappa: float) -> torch.Tensor:
    """r_mi (N,) = kappa max(0, mu . z) from the encoder's unit mean directions mu (N, D) and
    the unit latents z (N, D) the step was taken under."""
    if mean_direction.shape != latent.shape or latent.dim() != 2:
        raise ValueError(
            f"mean_direction and latent must both be (num_envs, D), got {tuple(mean_direction.shape)} and {tuple(latent.shape)}"
        )
    f = wp.from_torch
    out = torch.empty(latent.shape[0], dtype=torch.float32, device=latent.device)
    wp.launch(
        mutual_information_reward_kernel, dim=latent.shape[0], inputs=[f(mean_direction.detach().contiguous()), f(latent.detach().contiguous()), float(kappa)],
        outputs=[f(out)], device=wp.device_from_torch(latent.device),
    )  # fmt: skip
    return out


@dataclass(frozen=True)
class StepRewards:
    """What one control step pays each policy: (N,) float32, unitless weighted sums of the terms
    of the module docstring, 0 where the step faulted (its transition ends without reward)."""

    controller: torch.Tensor
    """(N,) r = w_g r_g + w_ref r_ref + w_prior r_prior + w_mi r_mi."""
    retriever: torch.Tensor
    """(N,) r_retr = w~_g r~_g + w_prior r_prior."""


def policy_rewards(
    task: Mapping[str, torch.Tensor], learned: Mapping[str, torch.Tensor], config: RewardConfig, faulted: torch.Tensor
) -> StepRewards:
    """Both policies' rewards of a step from its task terms (the environment's, {name: (N,)}),
    its learned terms ({``r_prior``, ``r_mi``: (N,)}) and the weights of ``config``; zero where
    ``faulted`` (N,) bool. The sums run in this order (task part first) so that a change of where
    a term is computed changes no bit."""
    c = config
    controller = c.w_g * task["r_g"] + c.w_ref * task["r_ref"]
    controller = controller + c.w_prior * learned["r_prior"]
    if c.w_mi:
        controller = controller + c.w_mi * learned["r_mi"]
    retriever = c.w_g_retr * task["r_g_retr"] + c.w_prior * learned["r_prior"]
    return StepRewards(controller=torch.where(faulted, 0.0, controller), retriever=torch.where(faulted, 0.0, retriever))
