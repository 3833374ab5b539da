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
from .learners import Learners


class Player:
    """Steps ``env`` with the mean actions of ``learners``: the retriever (or the fixed weights)
    at each decision, every ``env.interval`` steps counted from the first call, then the controller."""

    def __init__(self, learners: Learners, env: RaconEnv, iteration: int = 0):
        self.learners = learners
        self.env = env
        self.config = learners.config
        """The run's configuration (as played: see :meth:`TrainedPolicy.open <racon_warp.learning.policy.TrainedPolicy.open>`)."""
        self.iteration = iteration
        """The training iteration of the weights played (a checkpoint's)."""
        self.step_count = 0
        """Control steps played so far."""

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
            actions = learners.controller_actor(learners.controller_obs(env))
            _, _, dones, extras = env.step(actions)
            if learners.latents_scheduled:
                learners.latents.redraw(dones)
        self.step_count += 1
        extras["retrieved"] = torch.full((env.num_envs,), at_decision, dtype=torch.bool, device=env.torch_device)
        return extras
