"""ASE's skill latents (Peng et al. 2022, "Adversarial Skill Embeddings"), in the shared runner.

A skill is a latent z on the unit hypersphere S^(D-1) (D = ``latent_dim``, 64 by default). The
low-level controller pi(a | s, z) reads it after its state observation; the discriminator gets
an encoder head q(z | s, s') whose mean direction mu(s, s') (unit length) models a von
Mises-Fisher distribution, log q(z | s, s') = kappa mu(s, s') . z + const.

- **Pre-training** (``ase-llc``): every environment holds a latent drawn uniformly on the sphere
  for a random number of control steps, uniform in [``resample_min_steps``,
  ``resample_max_steps``], and a new one at each episode start (:class:`SkillLatents`). The
  controller's reward adds the mutual-information term r_mi = kappa max(0, mu(s, s') . z) (the
  vMF log-likelihood up to its constant, clipped at 0 as ASE's released code does, so that it
  never pays to end an episode) to the style reward; the encoder learns to predict z from the
  controller's own transitions (loss -E[mu . z]); the diversity objective (:class:`DiversityLoss`)
  asks distinct latents for distinct actions.
- **Steering** (``ase``): a high-level policy in the retriever's place emits latents
  (:meth:`SkillLatents.steer`: its actions scaled to unit length) every decision interval; the
  low-level controller and the discriminator stay frozen.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict

from ..errors import RaconError
from ..limits import MAX_ACTION_DIM, brief_value


@dataclass(frozen=True, kw_only=True)
class SkillConfig:
    """ASE's latent skill space and its learning signals; ``TrainConfig.skills``."""

    latent_dim: int = 64
    """Dimension D of the latent z on the unit hypersphere (ASE's 64)."""
    resample_min_steps: int = 1
    """Fewest control steps a pre-training latent is held before it is redrawn (ASE's 1)."""
    resample_max_steps: int = 150
    """Most control steps a pre-training latent is held (ASE's 150, 5 s at 30 Hz)."""
    kappa: float = 1.0
    """Concentration of the encoder's von Mises-Fisher distribution: r_mi = kappa max(0, mu . z) (ASE's 1)."""
    encoder_weight: float = 1.0
    """Weight of the encoder loss -E[mu . z] beside the discriminator's loss, which shares its
    hidden layers (ASE weighs both 5: equal)."""
    diversity_weight: float = 0.01
    """Weight of the diversity objective in the controller's PPO loss (ASE's 0.01; 0: off)."""
    diversity_target: float = 1.0
    """Target of the ratio of action change to latent change in the diversity objective (ASE's 1)."""

    def __post_init__(self):
        if not MAX_ACTION_DIM.ok(self.latent_dim, 2):  # the steering policy's actions are the latent
            raise RaconError(
                f"SkillConfig.latent_dim must be {MAX_ACTION_DIM.span(2)}, got {brief_value(self.latent_dim)}"
            )
        if not 1 <= self.resample_min_steps <= self.resample_max_steps:
            raise RaconError(
                f"SkillConfig.resample_min_steps and resample_max_steps must satisfy 1 <= min <= max, got {self.resample_min_steps}, {self.resample_max_steps}"
            )
        for name in ("kappa", "encoder_weight"):
            if not getattr(self, name) > 0:
                raise RaconError(f"SkillConfig.{name} must be > 0, got {getattr(self, name)}")
        if not self.diversity_weight >= 0 or not self.diversity_target > 0:
            raise RaconError(
                f"SkillConfig.diversity_weight must be >= 0 and diversity_target > 0, got {self.diversity_weight}, {self.diversity_target}"
            )


UNIT_EPS = 1e-6
"""Smallest norm :func:`unit_latents` divides by: a zero vector stays zero instead of NaN."""


def unit_latents(x: torch.Tensor) -> torch.Tensor:
    """``x`` (..., D) scaled onto the unit hypersphere along the last axis: x / max(|x|, eps)."""
    return torch.nn.functional.normalize(x, dim=-1, eps=UNIT_EPS)


def sample_unit_latents(n: int, dim: int, device, generator: torch.Generator | None = None) -> torch.Tensor:
    """(n, dim) latents uniform on the unit hypersphere: normalised standard normals (an
    isotropic Gaussian's direction is uniform)."""
    return unit_latents(torch.randn(n, dim, device=device, generator=generator))


class SkillLatents:
    """Every environment's skill latent: drawn on a schedule (pre-training) or steered.

    :attr:`z` (N, D) float32, unit length, the latent the controller reads at the next control
    step; :attr:`steps_left` (N,) int64 control steps it is still held for. Pre-training (ASE's
    schedule): a latent drawn before step t is held for h steps, t to t + h - 1, h uniform in
    [``resample_min_steps``, ``resample_max_steps``]; call :meth:`tick` before each control step
    (it redraws the expired latents and counts the step) and :meth:`redraw` with the step's
    ``dones`` after it (a new episode starts with a new latent). Every draw is made for all N
    environments, so the random stream does not depend on which expired; the generator is this
    object's own (seeded; a checkpoint stores its state). Steering: :meth:`steer` sets the
    latents from a high-level policy's actions, and nothing is drawn.
    """

    def __init__(self, num_envs: int, config: SkillConfig, device, seed: int = 0):
        self.config = config
        self.generator = torch.Generator(device=device).manual_seed(seed)
        self.z = torch.zeros(num_envs, config.latent_dim, device=device)
        self.steps_left = torch.zeros(num_envs, dtype=torch.long, device=device)
        self.redraw(torch.ones(num_envs, dtype=torch.bool, device=device))

    def redraw(self, mask: torch.Tensor) -> None:
        """New latents and hold times where ``mask`` (N,) bool is set."""
        n, c = len(mask), self.config
        fresh = sample_unit_latents(n, c.latent_dim, self.z.device, self.generator)
        hold = torch.randint(
            c.resample_min_steps, c.resample_max_steps + 1, (n,), device=self.z.device, generator=self.generator
        )
        self.z.copy_(torch.where(mask[:, None], fresh, self.z))
        self.steps_left.copy_(torch.where(mask, hold, self.steps_left))

    def tick(self) -> None:
        """Before a control step: redraw the latents whose hold is over, then count the step."""
        self.redraw(self.steps_left <= 0)
        self.steps_left -= 1

    def steer(self, actions: torch.Tensor) -> None:
        """Set the latents to a high-level policy's actions (N, D), scaled to unit length."""
        self.z.copy_(unit_latents(actions))

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"z": self.z.clone(), "steps_left": self.steps_left.clone()}

    def check_state_dict(self, state) -> None:
        """``ValueError`` unless ``state`` holds this schedule's tensors, of its shapes and dtypes."""
        want = self.state_dict()
        if not isinstance(state, dict) or set(state) != set(want):
            raise RaconError(f"key 'latents' must hold {', '.join(sorted(want))}")
        for key, ours in want.items():
            theirs = state[key]
            if not isinstance(theirs, torch.Tensor) or theirs.shape != ours.shape or theirs.dtype != ours.dtype:
                got = (
                    f"{tuple(theirs.shape)} {theirs.dtype}"
                    if isinstance(theirs, torch.Tensor)
                    else type(theirs).__name__
                )
                raise RaconError(
                    f"key 'latents.{key}' must be {tuple(ours.shape)} {ours.dtype} for this run, got {got}"
                )

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.check_state_dict(state)
        self.z.copy_(state["z"])
        self.steps_left.copy_(state["steps_left"])


class DiversityLoss:
    """ASE's diversity objective on a latent-conditioned actor, for :class:`~.ppo.SyncFreePPO`.

    For a mini-batch of observations [s, z] (the latent in the last D columns) and the actor's
    mean actions mu(s, z) (B, A), with a fresh latent z' uniform on the sphere per sample:

        ratio = mean_a (clip(mu(s, z)) - clip(mu(s, z')))^2 / ((1 - z . z') / 2 + eps)
        loss  = weight * E[(target - ratio)^2]

    (clip to [-1, 1] action units): distinct latents should change the actions in proportion to
    their distance on the sphere. Gradients flow through both action means. z' is drawn from
    torch's default generator (a checkpoint stores its state; a CUDA graph replays draws from it).
    """

    name = "diversity"
    EPS = 1e-5
    """Added to the latent distance (1 - z . z') / 2 (in [0, 1]) before dividing by it."""

    def __init__(self, latent_dim: int, weight: float, target: float):
        self.latent_dim = latent_dim
        self.weight = weight
        self.target = target

    def __eq__(self, other) -> bool:  # a captured PPO step compares its settings with ==
        return isinstance(other, DiversityLoss) and (self.latent_dim, self.weight, self.target) == (
            other.latent_dim,
            other.weight,
            other.target,
        )

    __hash__ = None

    @staticmethod
    def ratio(mean: torch.Tensor, other_mean: torch.Tensor, z: torch.Tensor, other_z: torch.Tensor) -> torch.Tensor:
        """(B,) action change per latent change of two latents (B, D) and their mean actions (B, A)."""
        action_change = (mean.clamp(-1.0, 1.0) - other_mean.clamp(-1.0, 1.0)).square().mean(-1)
        latent_change = 0.5 - 0.5 * (z * other_z).sum(-1)
        return action_change / (latent_change + DiversityLoss.EPS)

    def __call__(self, actor, observations: TensorDict, mean: torch.Tensor) -> torch.Tensor:
        """The weighted loss (scalar) of ``actor`` (an rsl-rl ``MLPModel`` on the ``policy``
        observation) on ``observations`` whose actions' means are ``mean`` (B, A)."""
        obs = observations["policy"]
        d = self.latent_dim
        z = obs[:, -d:]
        other_z = sample_unit_latents(len(obs), d, obs.device)
        other = TensorDict({"policy": torch.cat([obs[:, :-d], other_z], dim=1)}, batch_size=[len(obs)])
        ratio = self.ratio(mean, actor(other), z, other_z)
        return self.weight * (self.target - ratio).square().mean()
