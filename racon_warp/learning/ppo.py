"""rsl-rl's PPO without host syncs in its update.

rsl-rl 5.5's ``PPO.update`` reads back, after every mini-batch, the KL mean (the adaptive step
size is a Python float compared with it), three losses (``.item()``) and, in ``torch.normal``'s
argument check, the action std: 7 x 20 device syncs per update at 5 epochs x 4 mini-batches
(the counts measured: docs/benchmarks.md, "Learner throughput"), each stalling the host until
the GPU has drained its queue.
:class:`SyncFreePPO` runs the same mathematics with the step size as a 0-d float64 tensor on the
device (the optimiser reads it there) and the losses summed on the device, read once at the end.
"""

from __future__ import annotations

from typing import Protocol

import torch
from rsl_rl.algorithms import PPO
from rsl_rl.modules import EmpiricalNormalization
from rsl_rl.modules.distribution import GaussianDistribution
from rsl_rl.storage import RolloutStorage
from tensordict import TensorDict
from torch import nn

from .graphs import CapturedStep, optimizer_inputs
from .speed import DeviceCountNormalization, SpeedConfig, float_learning_rates, load_optimizer_state, make_adam


class SyncFreeGaussian(GaussianDistribution):
    """rsl-rl's Gaussian policy distribution whose :meth:`sample` makes no host read.

    ``Normal.sample`` calls ``torch.normal(mean, std)``, whose std >= 0 check reads the device:
    one sync per rollout step, which stalls the host until the GPU has drained its queue, so the
    host's launches and the GPU's work no longer overlap. torch.normal fills the output with
    standard normals and then scales and shifts it in place; this does the same, on the same
    random stream, so the actions are bit-identical."""

    def sample(self) -> torch.Tensor:
        normal = self._distribution
        with torch.no_grad():
            return (
                torch.empty(normal.batch_shape, dtype=normal.loc.dtype, device=normal.loc.device)
                .normal_()
                .mul_(normal.scale)
                .add_(normal.loc)
            )


class AuxiliaryLoss(Protocol):
    """A further actor loss of :class:`SyncFreePPO` (e.g. :class:`~.skills.DiversityLoss`)."""

    name: str
    """Its key in the update's statistics."""

    def __call__(self, actor, observations: TensorDict, mean: torch.Tensor) -> torch.Tensor:
        """The weighted loss (scalar) of ``actor`` on a mini-batch's ``observations``, whose
        mean actions are ``mean`` (B, num_actions) (with their gradient)."""
        ...


class SyncFreePPO(PPO):
    """:class:`rsl_rl.algorithms.PPO` (feed-forward models, no RND or symmetry extensions) whose
    :meth:`update` makes one host read instead of four per mini-batch (with an actor whose
    distribution is a :class:`SyncFreeGaussian`, as the runner builds it).

    ``learning_rate`` stays a float property for callers (reading it is one sync); the update
    uses ``lr_tensor``, float64 so that the schedule's x1.5 / /1.5 steps round as Python's floats
    do, and on CPU training is bit-identical to rsl-rl's PPO. On CUDA the optimiser reads a
    float32 copy (the fused and capturable kernels take the parameters' dtype).

    ``auxiliary_loss`` (optional, :class:`AuxiliaryLoss`) is added to PPO's loss in every
    mini-batch (ASE's diversity objective); :meth:`update` reports its mean under its name.
    """

    def __init__(
        self, *args, speed: SpeedConfig = SpeedConfig(), auxiliary_loss: AuxiliaryLoss | None = None, **kwargs
    ):
        super().__init__(*args, **kwargs)
        if self.rnd is not None or self.symmetry is not None or self.actor.is_recurrent or self.critic.is_recurrent:
            raise ValueError("SyncFreePPO supports feed-forward actor and critic without RND or symmetry extensions")
        for model in (self.actor, self.critic):
            # the observation normaliser's update without its host copy, in place (see there)
            if type(model.obs_normalizer) is EmpiricalNormalization:
                model.obs_normalizer = DeviceCountNormalization.like(model.obs_normalizer)
        cuda = torch.device(self.device).type == "cuda"
        self._adam_lr = self.lr_tensor.float() if cuda else self.lr_tensor
        # one process only: the all-reduced gradients cannot be captured
        self._graphed = speed.graph_ppo and cuda and not self.is_multi_gpu
        # same parameters in the same order as rsl-rl's optimiser, stepped with the device step size
        self.optimizer = make_adam(
            [p for g in self.optimizer.param_groups for p in g["params"]],
            self._adam_lr,
            self.device,
            speed,
            capturable=self._graphed,
        )
        self._graph: CapturedStep | None = None
        self._batch: RolloutStorage.Batch | None = None
        """The captured mini-batch step's static input buffers (built from the first mini-batch)."""
        self.auxiliary_loss = auxiliary_loss
        """A further actor loss added to PPO's in every mini-batch (ASE's diversity objective), or None."""
        self._sums = torch.zeros(3 if auxiliary_loss is None else 4, device=self.device)
        """Value loss, surrogate loss, entropy (and the auxiliary loss) summed over an update's mini-batches."""

    @property
    def learning_rate(self) -> float:
        return float(self.lr_tensor)

    @learning_rate.setter
    def learning_rate(self, value: float) -> None:
        # PPO.__init__ sets it before the optimiser exists; PPO.load after loading optimiser state
        if not hasattr(self, "lr_tensor"):
            self.lr_tensor = torch.tensor(float(value), dtype=torch.float64, device=self.device)
            return
        self.lr_tensor.fill_(float(value))
        self._sync_adam_lr()

    def _sync_adam_lr(self) -> None:
        if self._adam_lr is not self.lr_tensor:
            self._adam_lr.copy_(self.lr_tensor)

    def _adapt_learning_rate(self, old_params: tuple[torch.Tensor, ...], new_params: tuple[torch.Tensor, ...]) -> None:
        """rsl-rl's adaptive schedule on the device: /1.5 (floor 1e-5) where the mini-batch's KL
        exceeds 2 x desired, x1.5 (cap 1e-2) where it is in (0, desired / 2)."""
        with torch.inference_mode():
            kl_mean = torch.mean(self.actor.get_kl_divergence(old_params, new_params))
            if self.is_multi_gpu:
                torch.distributed.all_reduce(kl_mean, op=torch.distributed.ReduceOp.SUM)
                kl_mean /= self.gpu_world_size
            if self.gpu_global_rank == 0:
                lr = self.lr_tensor
                down = (lr / 1.5).clamp_min(1e-5)
                up = (lr * 1.5).clamp_max(1e-2)
                grow = (kl_mean < self.desired_kl / 2.0) & (kl_mean > 0.0)
                lr.copy_(torch.where(kl_mean > self.desired_kl * 2.0, down, torch.where(grow, up, lr)))
            if self.is_multi_gpu:
                torch.distributed.broadcast(self.lr_tensor, src=0)
            self._sync_adam_lr()

    def update(self) -> dict[str, float]:
        """rsl-rl's ``PPO.update`` (same mini-batches, losses, clipping and schedule); returns the
        mean value loss, surrogate loss and entropy over the mini-batches (one host read).
        On CUDA in one process with ``speed.graph_ppo``, each mini-batch step replays as a CUDA
        graph (:class:`~.graphs.CapturedStep`) that reads the mini-batch from static buffers."""
        self._sums.zero_()
        if self._graph is not None:
            self._graph.check()
        for batch in self.storage.mini_batch_generator(self.num_mini_batches, self.num_learning_epochs):
            if not self._graphed:
                self._mini_batch_step(batch)
                continue
            if self._graph is None or self._batch.actions.shape != batch.actions.shape:
                self._batch = _clone_batch(batch)
                self._graph = CapturedStep(
                    self.device,
                    lambda: self._mini_batch_step(self._batch),
                    self._graph_inputs,
                    "the PPO mini-batch step",
                )
            _copy_batch(self._batch, batch)
            self._graph()
        obs = self.storage.observations.flatten(0, 1)
        # in place (DeviceCountNormalization), so the captured step reads the current statistics
        self.actor.update_normalization(obs)
        self.critic.update_normalization(obs)
        means = (self._sums / (self.num_learning_epochs * self.num_mini_batches)).tolist()
        self.storage.clear()
        names = ("value", "surrogate", "entropy") + (() if self.auxiliary_loss is None else (self.auxiliary_loss.name,))
        return dict(zip(names, means))

    def _mini_batch_step(self, batch: RolloutStorage.Batch) -> None:
        """One optimiser step on a mini-batch, its losses added to ``_sums``. It reads ``batch``
        and changes nothing in it (the captured step's input buffers stay the ones it reads)."""
        advantages = batch.advantages
        if self.normalize_advantage_per_mini_batch:
            with torch.no_grad():
                advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        with torch.amp.autocast(
            device_type=torch.device(self.device).type, enabled=self.use_mixed_precision, dtype=torch.bfloat16
        ):
            actor = self.actor
            actor.distribution.update(
                actor.mlp(actor.get_latent(batch.observations, batch.masks, batch.hidden_states[0]))
            )
            # rsl-rl samples (and discards) actions here; the same draw keeps the random
            # stream, and so the training, identical (SyncFreeGaussian: no device read)
            actor.distribution.sample()
            actions_log_prob = self.actor.get_output_log_prob(batch.actions)
            values = self.critic(batch.observations, masks=batch.masks, hidden_state=batch.hidden_states[1])
            distribution_params = self.actor.output_distribution_params
            entropy = self.actor.output_entropy
            if self.desired_kl is not None and self.schedule == "adaptive":
                self._adapt_learning_rate(batch.old_distribution_params, distribution_params)
            ratio = torch.exp(actions_log_prob - torch.squeeze(batch.old_actions_log_prob))
            advantages = torch.squeeze(advantages)
            surrogate = -advantages * ratio
            surrogate_clipped = -advantages * torch.clamp(ratio, 1.0 - self.clip_param, 1.0 + self.clip_param)
            surrogate_loss = torch.max(surrogate, surrogate_clipped).mean()
            if self.use_clipped_value_loss:
                value_clipped = batch.values + (values - batch.values).clamp(-self.clip_param, self.clip_param)
                value_loss = torch.max((values - batch.returns).pow(2), (value_clipped - batch.returns).pow(2)).mean()
            else:
                value_loss = (batch.returns - values).pow(2).mean()
            entropy_mean = entropy.mean()
            loss = surrogate_loss + self.value_loss_coef * value_loss - self.entropy_coef * entropy_mean
            terms = [value_loss, surrogate_loss, entropy_mean]
            if self.auxiliary_loss is not None:
                terms.append(self.auxiliary_loss(actor, batch.observations, actor.output_mean))
                loss = loss + terms[-1]
        self.optimizer.zero_grad()
        loss.backward()
        if self.is_multi_gpu:
            self.reduce_parameters()
        nn.utils.clip_grad_norm_(self.actor.parameters(), self.max_grad_norm)
        nn.utils.clip_grad_norm_(self.critic.parameters(), self.max_grad_norm)
        self.optimizer.step()
        self._sums += torch.stack(terms).detach()

    def _graph_inputs(self) -> list:
        """What the captured mini-batch step reads or bakes in besides the optimiser's: the
        schedule's step size, the normalisers' buffers, train modes and the loss settings."""
        settings = (
            self.desired_kl, self.schedule, self.clip_param, self.value_loss_coef, self.entropy_coef, self.max_grad_norm,
            self.use_clipped_value_loss, self.normalize_advantage_per_mini_batch, self.use_mixed_precision, self.auxiliary_loss,
        )  # fmt: skip
        return optimizer_inputs(self.optimizer) + [
            self.lr_tensor,
            *self.actor.buffers(),
            *self.critic.buffers(),
            self.actor.training,
            self.critic.training,
            settings,
        ]

    def save(self) -> dict:
        """As rsl-rl's, with the step size written as a float (loadable by rsl-rl's PPO)."""
        saved = super().save()
        saved["optimizer_state_dict"] = float_learning_rates(saved["optimizer_state_dict"])
        return saved

    def load(self, loaded_dict: dict, load_cfg: dict | None, strict: bool) -> bool:
        """As rsl-rl's; the optimiser keeps its implementation and device step size."""
        optimizer = load_cfg is None or load_cfg.get("optimizer")
        cfg = {**(load_cfg or {"actor": True, "critic": True, "iteration": True}), "optimizer": False}
        out = super().load(loaded_dict, cfg, strict)
        if optimizer:
            load_optimizer_state(self.optimizer, loaded_dict["optimizer_state_dict"])
            self.learning_rate = float(loaded_dict["optimizer_state_dict"]["param_groups"][0]["lr"])
        return out


def _clone_batch(batch: RolloutStorage.Batch) -> RolloutStorage.Batch:
    """Static buffers shaped as a feed-forward mini-batch, holding a copy of it."""
    return RolloutStorage.Batch(
        observations=batch.observations.clone(), actions=batch.actions.clone(), values=batch.values.clone(),
        advantages=batch.advantages.clone(), returns=batch.returns.clone(), old_actions_log_prob=batch.old_actions_log_prob.clone(),
        old_distribution_params=tuple(p.clone() for p in batch.old_distribution_params),
    )  # fmt: skip


def _copy_batch(static: RolloutStorage.Batch, batch: RolloutStorage.Batch) -> None:
    """Copy a feed-forward mini-batch into static buffers of :func:`_clone_batch`."""
    for key, value in batch.observations.items():
        static.observations[key].copy_(value)
    for name in ("actions", "values", "advantages", "returns", "old_actions_log_prob"):
        getattr(static, name).copy_(getattr(batch, name))
    for s, b in zip(static.old_distribution_params, batch.old_distribution_params, strict=True):
        s.copy_(b)
