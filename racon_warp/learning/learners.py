"""The learners of a run, built once: the networks a trainer trains and a player plays.

:func:`build_learners` makes them from a :class:`~.configs.TrainConfig` and the environment's
sizes, in one order (the controller's actor and critic, the retriever's, the discriminator), so
that a seeded run draws the same initial weights wherever it is built. :class:`Learners` holds
them with their observation normalisers and ASE's skill latents; :func:`load_networks` puts a
checkpoint's weights into them. A :class:`~.trainer.Trainer` wraps them in PPO algorithms with
rollout storage and optimisers; a :class:`~.player.Player` only steps with their mean actions.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from rsl_rl.models import MLPModel
from tensordict import TensorDict

from ..constants import SEED_OFFSET_LATENTS, SEED_STRIDE_PER_RANK
from ..errors import RaconError
from ..task.env import RaconEnv
from .checkpoint import CheckpointError
from .configs import PPOConfig, TrainConfig
from .discriminator import Discriminator
from .ppo import SyncFreeGaussian
from .skills import SkillLatents

OBS_GROUPS = {"actor": ["policy"], "critic": ["policy"]}
"""rsl-rl observation groups: both networks read the flat ``policy`` observation."""


def policy_obs(x: torch.Tensor) -> TensorDict:
    """An observation (N, D) as rsl-rl's networks read it (the group ``policy``, :data:`OBS_GROUPS`)."""
    return TensorDict({"policy": x}, batch_size=[x.shape[0]])


def make_actor(obs: TensorDict, num_actions: int, cfg: PPOConfig, sync_free: bool = True) -> MLPModel:
    """The Gaussian policy network of a :class:`~racon_warp.learning.configs.PPOConfig` (one
    definition for training, play and export); ``sync_free`` samples actions without a host read
    (:class:`~.ppo.SyncFreeGaussian`, same samples)."""
    dist = {
        "class_name": SyncFreeGaussian if sync_free else "GaussianDistribution",
        "init_std": cfg.init_std,
        "std_type": "log",
    }
    return MLPModel(
        obs,
        OBS_GROUPS,
        "actor",
        num_actions,
        list(cfg.hidden_dims),
        cfg.activation,
        obs_normalization=True,
        distribution_cfg=dist,
    )


def make_critic(obs: TensorDict, cfg: PPOConfig) -> MLPModel:
    """The value network of a :class:`~racon_warp.learning.configs.PPOConfig`."""
    return MLPModel(obs, OBS_GROUPS, "critic", 1, list(cfg.hidden_dims), cfg.activation, obs_normalization=True)


@dataclass(eq=False)
class Learners:
    """A run's networks on one device (see the module docstring)."""

    config: TrainConfig
    controller_actor: MLPModel
    """Reads the controller observation (N, 177) ((N, 87) without retrieval; with skills (N, 84 +
    latent_dim)), outputs (N, 28) PD-target actions (x ``action_scale`` [rad])."""
    controller_critic: MLPModel
    retriever_actor: MLPModel | None
    """Reads the retriever observation (N, 109) at each decision, outputs (N, 21) retrieval
    log-weights, or with skills ASE's steering latents (N, latent_dim); None where the weights are fixed."""
    retriever_critic: MLPModel | None
    discriminator: Discriminator | None
    """Scores the environment's discriminator samples; None without a motion prior (DReCon)."""
    latents: SkillLatents | None
    """ASE's skill latents z (N, latent_dim); None without ``config.skills``."""

    @property
    def latents_scheduled(self) -> bool:
        """Pre-training (ASE's ``ase-llc``): the latents follow ASE's schedule (else a steering
        policy in the retriever's place sets them, or there are none)."""
        return self.latents is not None and not self.config.learn_retriever

    def controller_obs(self, env: RaconEnv) -> TensorDict:
        """The controller's observation: the environment's, and with skills the latents z after it."""
        return self.with_latents(policy_obs(env.controller_obs()))

    def with_latents(self, obs: TensorDict) -> TensorDict:
        if self.latents is not None:
            obs["policy"] = torch.cat([obs["policy"], self.latents.z], dim=1)
        return obs

    def retrieval_decision(self, env: RaconEnv, act: Callable[[TensorDict], torch.Tensor] | None) -> torch.Tensor:
        """One retriever decision: the retriever slot's policy ``act`` (observation -> actions;
        None: the fixed weights) observes :meth:`RaconEnv.decision_obs`, and the environment
        retrieves. Without skills its actions are the retrieval log-weights (N, 21); with skills
        they are the steering policy's latents (N, latent_dim), set as the controller's (unit
        length), and retrieval (whose reference such a controller does not read) keeps the fixed
        weights. Returns (N,) the new clips (:meth:`RaconEnv.retrieve`)."""
        if act is None:
            return env.retrieve(None)
        actions = act(policy_obs(env.decision_obs()))
        if self.latents is None:
            return env.retrieve(actions)
        self.latents.steer(actions)
        return env.retrieve(None)


def build_learners(
    config: TrainConfig, env: RaconEnv, device: str, *, sync_free: bool = True, rank: int = 0
) -> Learners:
    """The networks of ``config`` for ``env``'s observation and action sizes on ``device``, drawn
    from torch's global generator in a fixed order (module docstring); the skill latents from
    their own generator, seeded by ``config.seed`` and ``rank``."""
    skills = config.skills
    latents = (
        None
        if skills is None
        else SkillLatents(env.num_envs, skills, device, seed=config.seed + SEED_OFFSET_LATENTS + rank)
    )
    learners = Learners(config, None, None, None, None, None, latents)  # type: ignore[arg-type]  (filled below)
    obs = learners.controller_obs(env)
    learners.controller_actor = make_actor(obs, env.num_actions, config.controller, sync_free=sync_free)
    learners.controller_critic = make_critic(obs, config.controller)
    if config.learn_retriever:
        robs = policy_obs(env.retriever_obs())
        actions = env.num_retriever_actions if skills is None else skills.latent_dim
        learners.retriever_actor = make_actor(robs, actions, config.retriever, sync_free=sync_free)
        learners.retriever_critic = make_critic(robs, config.retriever)
    if config.discriminator is not None:
        if config.discriminator.history > env.disc_history:
            raise RaconError(
                f"the discriminator's history {config.discriminator.history} needs more than the environment's samples of {env.disc_history} states"
            )
        learners.discriminator = Discriminator(
            env.state_dim, config.discriminator, latent_dim=0 if skills is None else skills.latent_dim
        ).to(device)
    return learners


def load_strictly(load, where: str, what: str) -> None:
    """Run ``load()`` (a strict state-dict load); networks of another shape or layout than this
    configuration's are a :class:`CheckpointError` naming the file, not torch's traceback."""
    try:
        load()
    except (RuntimeError, KeyError, ValueError) as e:
        first = " ".join(str(e).strip().splitlines()[:3])[:300]
        raise CheckpointError(
            f"{where}: the {what} in it does not match this configuration's networks ({first})"
        ) from None


def load_networks(learners: Learners, ckpt: dict, where: str) -> list[str]:
    """The weights and normalisers of a checkpoint's networks into ``learners``, strictly: the
    controller's actor and critic, and the retriever's and the discriminator where both have
    them. Returns the names of the networks taken; ``where`` (the file) names a mismatch."""
    taken = ["controller"]
    _load_actor_critic(learners.controller_actor, learners.controller_critic, ckpt["controller"], where, "controller")
    if learners.retriever_actor is not None and ckpt.get("retriever") is not None:
        _load_actor_critic(learners.retriever_actor, learners.retriever_critic, ckpt["retriever"], where, "retriever")
        taken.append("retriever")
    if learners.discriminator is not None and ckpt.get("discriminator") is not None:
        load_strictly(lambda: learners.discriminator.load_state_dict(ckpt["discriminator"]), where, "discriminator")
        taken.append("discriminator")
    return taken


def _load_actor_critic(actor: MLPModel, critic: MLPModel, state: dict, where: str, what: str) -> None:
    """A PPO learner's actor and critic from its checkpoint entry (rsl-rl ``PPO.save``)."""

    def load():
        actor.load_state_dict(state["actor_state_dict"], strict=True)
        critic.load_state_dict(state["critic_state_dict"], strict=True)

    load_strictly(load, where, what)


def open_run(
    config: TrainConfig, num_envs: int, device: str = "cpu", *, databases: dict | None = None,
    key_stats: tuple[np.ndarray, np.ndarray] | None = None, capture_step: bool = False, rank: int = 0,
) -> tuple[RaconEnv, Learners]:  # fmt: skip
    """The environment and the learners of a run, the one way ``racon train`` and a trained
    policy (:meth:`TrainedPolicy.open <racon_warp.learning.policy.TrainedPolicy.open>`) build
    them: ``num_envs`` characters on ``device`` over ``databases`` ({name: MotionDatabase};
    None: the configuration's, resolved here), seeded with ``config.seed`` (rank r adds
    :data:`~racon_warp.constants.SEED_STRIDE_PER_RANK` r), torch's global generator too (it
    draws the initial weights and rsl-rl's action noise). ``key_stats`` fixes the retrieval
    normalisation (a checkpoint's); ``capture_step`` replays the environment's step as a CUDA graph."""
    from ..motion.registry import resolve_databases

    dbs = databases if databases is not None else resolve_databases(config.env.databases.names)
    seed = config.seed + SEED_STRIDE_PER_RANK * rank
    torch.manual_seed(seed)
    env = RaconEnv(config.env, dbs, num_envs, device, seed=seed, key_stats=key_stats, capture_step=capture_step)
    return env, build_learners(config, env, str(env.torch_device), rank=rank)
