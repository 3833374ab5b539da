"""A trained policy played: deterministic control steps of the learners' mean actions.

:class:`Player` takes the :class:`~.learners.Learners` of a run (weights loaded,
:func:`~.learners.load_networks`) and its environment; it builds no PPO, rollout storage,
optimiser or discriminator trainer, and computes no rewards. Evaluation, play and the exporters
step it (:meth:`Player.play_step`); :meth:`TrainedPolicy.open <racon_warp.learning.policy.TrainedPolicy.open>`
makes one.
"""

from __future__ import annotations

import torch

from ..task.env import RaconEnv
from .checkpoint import CheckpointError
from .learners import Learners


class Player:
    """Steps ``env`` with the mean actions of ``learners``: the retriever (or the fixed weights)
    at each decision, every ``env.interval`` steps counted from the first call, then the controller."""

    def __init__(self, learners: Learners, env: RaconEnv, iteration: int = 0, source: str = "the policy"):
        self.learners = learners
        self.env = env
        self.config = learners.config
        """The run's configuration (as played: see :meth:`TrainedPolicy.open <racon_warp.learning.policy.TrainedPolicy.open>`)."""
        self.iteration = iteration
        """The training iteration of the weights played (a checkpoint's)."""
        self.source = source
        """What :meth:`check_actions_finite` names when the controller's actions stop being finite
        (the checkpoint file, given by :meth:`TrainedPolicy.open <racon_warp.learning.policy.TrainedPolicy.open>`)."""
        self.step_count = 0
        """Control steps played so far."""
        self._actions_finite = torch.ones((), dtype=torch.bool, device=env.torch_device)
        """Whether every action :meth:`play_step` took so far was finite, kept on the device."""

    def play_step(self) -> dict:
        """One control step with deterministic policies (the mean actions); the retriever acts
        first at decision steps. Returns the environment's extras with the pre-reset snapshots
        (``RaconEnv._snapshot``) and ``retrieved`` (N,) bool, True where a retrieval happened this step."""
        env, learners = self.env, self.learners
        with torch.inference_mode():
            at_decision = self.step_count % env.interval == 0
            if at_decision:
                learners.retrieval_decision(env, learners.retriever_actor)
            if learners.latents_scheduled:
                learners.latents.tick()
            if at_decision and self.step_count:  # one host read per decision interval, never per step
                self.check_actions_finite()
            actions = learners.controller_actor(learners.controller_obs(env))
            self._actions_finite &= torch.isfinite(actions).all()
            _, _, dones, extras = env.step(actions)
            if learners.latents_scheduled:
                learners.latents.redraw(dones)
        self.step_count += 1
        extras["retrieved"] = torch.full((env.num_envs,), at_decision, dtype=torch.bool, device=env.torch_device)
        return extras

    def check_actions_finite(self) -> None:
        """:class:`~.checkpoint.CheckpointError` naming :attr:`source` once an action of
        :meth:`play_step` was NaN or infinite (weights finite in float32 whose products are not):
        an evaluation, play or export must stop rather than record a character driven by NaN.
        :meth:`play_step` calls it once per decision interval; a caller calls it after the last step."""
        if not bool(self._actions_finite):
            raise CheckpointError(
                f"{self.source}: the controller's actions are not finite (NaN or inf) before play step {self.step_count}; the policy is refused"
            )
