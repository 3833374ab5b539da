"""A trainer's checkpoints: what one holds of the learners and the environment, and putting it back.

:class:`Checkpointer` works on the parts of a training run (:class:`TrainingRun`, what
:class:`~.trainer.Trainer` is: controller and retriever PPO, discriminator and its trainer, skill
latents, environment): :meth:`~Checkpointer.state`
is the checkpoint dict (:data:`~.checkpoint.SCHEMA`), :meth:`~Checkpointer.load_state` puts one back
after checking it against the run, :meth:`~Checkpointer.save` / :meth:`~Checkpointer.load` go through
the file format of :mod:`.checkpoint`, :meth:`~Checkpointer.init_from` takes another run's networks,
and :meth:`~Checkpointer.rollback_point` / :meth:`~Checkpointer.roll_back` keep and restore an
in-memory copy when an iteration goes non-finite. The trainer keeps the rollout and the updates;
a player loads weights with :func:`~.learners.load_networks` alone.
"""

from __future__ import annotations

import copy
import logging
from pathlib import Path
from typing import Protocol

import torch
from rsl_rl.algorithms import PPO
from tensordict import TensorDict

from ..character import load_skeleton, skeleton_fingerprint
from ..task.env import RaconEnv
from .checkpoint import (
    CHECKPOINT_VERSION,
    CheckpointError,
    check_rng_state,
    restore_rng_state,
    rng_state,
    save_checkpoint,
)
from .configs import TrainConfig
from .discriminator import Discriminator, DiscriminatorTrainer
from .learners import Learners, load_networks, load_strictly
from .ppo import SyncFreePPO
from .skills import SkillLatents
from .speed import float_learning_rates, load_optimizer_state, set_step_size

log = logging.getLogger(__name__)

LR_BACKOFF = 0.5
"""Learning-rate factor applied at each rollback."""
MAX_REPLAY_BYTES_IN_CHECKPOINT = 64 << 20
"""A full checkpoint stores the discriminator's replay up to this size [bytes] (exact resume);
a larger replay (thousands of environments) is refilled after a resume instead."""
SKILL_ENV_KEYS = ("action_scale", "residual_actions", "controller_goal", "use_retrieval")
"""The environment's settings that a latent-conditioned controller was trained under and a
run that starts from it must share (what it observes and how its actions become PD targets)."""


class TrainingRun(Protocol):
    """What a checkpoint holds and puts back (:class:`~.trainer.Trainer` is one)."""

    config: TrainConfig
    env: RaconEnv
    learners: Learners
    iteration: int
    controller: PPO
    retriever: PPO | None
    discriminator: Discriminator | None
    disc_trainer: DiscriminatorTrainer | None
    latents: SkillLatents | None

    def controller_obs(self) -> TensorDict: ...


def _load_ppo(algo, state: dict, where: str, what: str, optimizer: bool) -> None:
    """A PPO learner's actor and critic (and optimiser, when ``optimizer``) from its checkpoint
    entry (rsl-rl ``PPO.save``), strictly (:func:`load_strictly`)."""
    load_strictly(
        lambda: algo.load(state, {"actor": True, "critic": True, "optimizer": optimizer}, strict=True), where, what
    )


def _set_learning_rate(algo: PPO, lr: float) -> None:
    """Set a PPO's step size where its update reads it (rsl-rl's: the optimiser's groups)."""
    algo.learning_rate = lr
    if not isinstance(algo, SyncFreePPO):  # its optimiser reads the device step size itself
        for group in algo.optimizer.param_groups:
            set_step_size(group, lr)


class Checkpointer:
    """Checkpoint state, files and the rollback point of ``runner``'s learners and environment.

    Reads and writes the runner's networks, optimisers, ``iteration`` and environment in place;
    holds nothing of its own.
    """

    def __init__(self, runner: TrainingRun):
        self.runner = runner

    # -- the checkpoint dict --------------------------------------------------------------------
    def state(self, optimizers: bool = True) -> dict:
        """Everything a checkpoint holds: weights and normalisers of the three networks, the
        configuration, the retrieval statistics and databases with their contact rules, and
        (``optimizers``) the optimiser states for an exact continuation."""
        run = self.runner
        env = run.env

        def ppo(algo):
            if algo is None:
                return None
            d = algo.save()
            if not optimizers:
                d.pop("optimizer_state_dict", None)
            return d

        return {
            "version": CHECKPOINT_VERSION,
            "iteration": run.iteration,
            "config": run.config.to_dict(),
            "skeleton": skeleton_fingerprint(load_skeleton()),
            "state_dim": env.state_dim,
            "obs_dims": {
                "controller": run.controller_obs()["policy"].shape[1],
                "retriever": env.retriever_obs().shape[1],
            },
            "action_dims": {
                "controller": env.num_actions,
                "retriever": env.num_retriever_actions if run.latents is None else run.latents.z.shape[1],
            },
            "databases": {name: {"contacts": db.contacts} for name, db in env.databases.items()},
            "retrieval": {
                "key_mean": env.key_stats[0].tolist(),
                "key_std": env.key_stats[1].tolist(),
                "metric": run.config.env.retrieval.metric,
            },
            "controller": ppo(run.controller),
            "retriever": ppo(run.retriever),
            "discriminator": run.discriminator.state_dict() if run.discriminator is not None else None,
            "disc_optimizer": float_learning_rates(run.disc_trainer.optimizer.state_dict())
            if (run.disc_trainer is not None and optimizers)
            else None,
            **(self._resume_state() if optimizers else {}),
        }

    def _generators(self) -> dict[str, torch.Generator]:
        run = self.runner
        gens = run.env.generators()
        if run.disc_trainer is not None:
            gens.update(demo=run.disc_trainer.demo.generator, replay=run.disc_trainer.generator)
        if run.latents is not None:
            gens["latents"] = run.latents.generator
        return gens

    def _resume_state(self) -> dict:
        """What an exact continuation needs beyond the weights and optimisers: the environment's
        state, every random generator, the skill latents (ASE) and the discriminator's replay
        (when it is small enough to store; a run resumed without it refills it, the one
        documented difference)."""
        run = self.runner
        out = {
            "env": run.env.state_dict(),
            "rng": rng_state(self._generators()),
            "commands_advanced": run.env.commands_advanced,
        }
        if run.latents is not None:
            out["latents"] = run.latents.state_dict()
        if run.disc_trainer is not None:
            replay = run.disc_trainer.replay
            if replay.data.numel() * replay.data.element_size() <= MAX_REPLAY_BYTES_IN_CHECKPOINT:
                out["replay"] = {"data": replay.data.clone(), "size": replay.size, "head": replay.head}
        return out

    def load_state(self, ckpt: dict, optimizers: bool = True, where: str = "checkpoint") -> None:
        """Load weights (and, where the checkpoint has them and ``optimizers``, optimiser states,
        the environment's state, the generators and the replay). The environment's state is
        checked against this run first (:meth:`RaconEnv.check_state_dict`: its N, shapes, and
        indices within the databases in force) before anything is loaded: nothing from a state that does
        not fit, nor are generator states of another size; :class:`CheckpointError` names ``where``
        (the file) and the key."""
        run = self.runner
        resume = optimizers and "env" in ckpt
        if resume:
            try:
                run.env.check_state_dict(ckpt["env"])
            except ValueError as e:
                raise CheckpointError(f"{where}: {e}") from None
            if "rng" not in ckpt:
                raise CheckpointError(
                    f"{where}: key 'rng' is missing (a checkpoint with an environment state holds its generators)"
                )
            check_rng_state(ckpt["rng"], self._generators(), where)
            if run.latents is not None:
                try:
                    run.latents.check_state_dict(ckpt.get("latents"))
                except ValueError as e:
                    raise CheckpointError(f"{where}: {e}") from None

        def ppo(algo, state, what):
            _load_ppo(algo, state, where, what, optimizer=optimizers and "optimizer_state_dict" in state)

        ppo(run.controller, ckpt["controller"], "controller")
        if run.retriever is not None:
            ppo(run.retriever, ckpt["retriever"], "retriever")
        if run.discriminator is not None:
            load_strictly(lambda: run.discriminator.load_state_dict(ckpt["discriminator"]), where, "discriminator")
            if optimizers and run.disc_trainer is not None and ckpt.get("disc_optimizer") is not None:
                load_optimizer_state(run.disc_trainer.optimizer, ckpt["disc_optimizer"])
        run.iteration = int(ckpt["iteration"])
        if resume:
            run.env.load_state_dict(ckpt["env"])
            restore_rng_state(ckpt["rng"], self._generators(), where)
            run.env.commands_advanced = bool(ckpt.get("commands_advanced", False))
            if run.latents is not None:
                run.latents.load_state_dict(ckpt["latents"])
            replay = ckpt.get("replay")
            if (
                replay is not None
                and run.disc_trainer is not None
                and replay["data"].shape == run.disc_trainer.replay.data.shape
            ):
                r = run.disc_trainer.replay
                r.data.copy_(replay["data"])
                r.size, r.head = int(replay["size"]), int(replay["head"])

    # -- files ----------------------------------------------------------------------------------
    def save(self, path: str | Path, optimizers: bool = True) -> Path:
        """Write the checkpoint atomically, keeping the last few ``model_<it>.pt``
        (:mod:`.checkpoint`); ``optimizers=False`` writes the compact resume checkpoint
        (weights and normalisers only)."""
        path = save_checkpoint(self.state(optimizers), path)
        log.info("checkpoint %s (iteration %d)", path, self.runner.iteration)
        return path

    def init_from(self, ckpt: dict, where: str) -> list[str]:
        """Start from the networks of another run's checkpoint, of any configuration (the staged
        recipe: ``racon-fixed-retriever``, then ``racon`` from it): the controller, and the
        retriever and the discriminator where both runs have them, with their normalisers and
        action noise; optimisers, environment state and iteration count stay new. Networks of
        another shape are a :class:`CheckpointError`. Returns the names of the networks taken.

        With skills (ASE's steering stage from its pre-training), the checkpoint's controller must
        read latents of this run's dimension and act as this run's environment applies actions
        (:meth:`_check_skill_source`). ``ckpt`` is the checkpoint as read and checked once
        (:func:`~.policy.open_checkpoint`), ``where`` its file."""
        run = self.runner
        if run.latents is not None:
            self._check_skill_source(TrainConfig.from_dict(ckpt["config"]), where)
        return load_networks(run.learners, ckpt, where)

    def _check_skill_source(self, source: TrainConfig, where: str) -> None:
        """:class:`CheckpointError` unless ``source`` (the configuration of an ``init_from``
        checkpoint) trained a controller on this run's skill latents and action settings
        (:data:`SKILL_ENV_KEYS`)."""
        config = self.runner.config
        dim = config.skills.latent_dim
        if source.skills is None or source.skills.latent_dim != dim:
            has = "no skill latents" if source.skills is None else f"{source.skills.latent_dim}-d skill latents"
            raise CheckpointError(
                f"{where}: config {source.name!r} has {has}; {config.name!r} needs a controller of {dim}-d latents (an ase-llc checkpoint)"
            )
        for key in SKILL_ENV_KEYS:
            theirs, ours = getattr(source.env, key), getattr(config.env, key)
            if theirs != ours:
                raise CheckpointError(
                    f"{where}: its controller was trained with env.{key} = {theirs!r}, this run has {ours!r}"
                )

    # -- rollback -------------------------------------------------------------------------------
    def rollback_point(self) -> dict:
        """A deep copy of the full state (weights, normalisers, optimisers): the rollback point."""
        return copy.deepcopy(self.state(optimizers=True))

    def roll_back(self, good: dict, reason: str) -> None:
        """Return to ``good`` with every learning rate at :data:`LR_BACKOFF` times the one in
        force now (a non-finite loss): a second rollback to the same point halves again.

        ``good`` is loaded from a copy: ``load_state_dict`` keeps the tensors it is given where
        their device and dtype already fit, so loading ``good`` itself would make the optimisers'
        moments *be* its tensors, and training would then overwrite the rollback point."""
        run = self.runner
        learners = [a for a in (run.controller, run.retriever) if a is not None]
        rates = [algo.learning_rate for algo in learners]
        disc_rates = (
            [] if run.disc_trainer is None else [float(g["lr"]) for g in run.disc_trainer.optimizer.param_groups]
        )
        self.load_state(copy.deepcopy(good), optimizers=True)
        for algo, lr in zip(learners, rates):
            _set_learning_rate(algo, lr * LR_BACKOFF)
        if run.disc_trainer is not None:
            for group, lr in zip(run.disc_trainer.optimizer.param_groups, disc_rates):
                set_step_size(group, lr * LR_BACKOFF)
        log.warning("%s: rolled back to iteration %d with learning rates x%g", reason, run.iteration, LR_BACKOFF)
