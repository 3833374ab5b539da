"""Training configurations as dataclasses, selectable by name (``racon train --config NAME``).

============================  =============================================================
name                          what it is
============================  =============================================================
``racon``                     the paper: learned retriever + controller, RA discriminator
``racon-fixed-retriever``     ablation: retriever weights fixed to 1 (no retriever PPO)
``racon-no-ragail``           ablation: discriminator on (s_t, s_t+1) only
``amp``                       baseline: no retrieval; controller sees state and goal; AMP prior
``drecon``                    baseline: motion matching with hand-set weights, full-pose tracking
                              controller, no discriminator
``ase-llc``                   baseline, ASE stage 1: a skill-latent-conditioned controller
                              pi(a | s, z) pre-trained with the AMP prior, the encoder's
                              mutual-information reward and the diversity objective; random
                              latents, no task reward
``ase``                       baseline, ASE stage 2: a steering policy in the retriever's place
                              picks latents for the frozen ``ase-llc`` controller every decision,
                              on the gamepad-command task (``--init-from`` an ``ase-llc`` run)
============================  =============================================================

The paper's hyper-parameters are the defaults where it gives them: MLPs [1024, 512], PPO,
gamma 0.97, Adam, 30 Hz control. Where training needs more than the paper says, the choice is
ours and documented at the field: an adaptive PPO step size from 3e-4 (the paper's fixed 5e-5
learned too slowly at thousands of environments), no value clipping (returns of 15-25 made the
clipped critic learn half as fast), exploration noise of 0.2 rad on the PD targets.

One tree describes a run, and a checkpoint stores it (:meth:`TrainConfig.to_dict`)::

    TrainConfig(name, env=EnvConfig(databases, world, retrieval, commands, rewards, ...),
                discriminator=DiscriminatorConfig | None, controller=PPOConfig, retriever=PPOConfig,
                skills=SkillConfig | None, ...)

The number of environments and the device are the run's, not the configuration's: they are
arguments of :class:`~racon_warp.task.env.RaconEnv`. :func:`from_dict` rebuilds any of these
dataclasses from plain data by their field types, and :func:`apply_overrides` sets dotted keys
(``controller.learning_rate=1e-4``, ``env.world.substeps=8``), as ``racon train --set`` does.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

from ..errors import RaconError, RaconTypeError, UnknownNameError
from ..limits import MAX_STEPS_PER_ITERATION, brief_value, check_network
from ..motion.database import CLIP_FRAMES
from ..options import Activation, Schedule, check_choice
from ..task.config import DatabaseConfig, EnvConfig, RetrievalConfig
from ..task.rewards import RewardConfig
from .discriminator import DiscriminatorConfig
from .skills import SkillConfig

RETRIEVAL_INTERVAL = CLIP_FRAMES - 1
"""Control steps between retriever decisions (one clip: s_retr(t) to s_retr(t+14))."""


@dataclass(frozen=True, kw_only=True)
class PPOConfig:
    """One policy's network and PPO settings (rsl-rl ``PPO``); ``TrainConfig.controller`` and
    ``TrainConfig.retriever``."""

    hidden_dims: tuple[int, ...] = (1024, 512)
    """Hidden layer widths of the actor and the critic MLPs (the paper's [1024, 512])."""
    activation: Activation = "elu"
    """Activation of the hidden layers (:data:`~racon_warp.options.Activation`)."""
    gamma: float = 0.97
    """Discount per control step (the retriever's per-decision discount is gamma ** interval)."""
    lam: float = 0.95
    """GAE lambda."""
    learning_rate: float = 3e-4
    """Initial Adam step size; ``schedule="adaptive"`` adapts it to keep the KL near ``desired_kl``."""
    num_learning_epochs: int = 5
    """Passes over each rollout per update."""
    num_mini_batches: int = 4
    """Mini-batches per pass (each a 1/num_mini_batches share of the rollout's samples)."""
    clip_param: float = 0.2
    """PPO ratio clip epsilon."""
    entropy_coef: float = 0.0
    """Weight of the entropy bonus in the loss."""
    value_loss_coef: float = 1.0
    """Weight of the value loss in the loss."""
    use_clipped_value_loss: bool = False
    """rsl-rl's clipped value loss (off: it slowed the critic with returns of 15-25)."""
    max_grad_norm: float = 1.0
    """Gradient norm clip per step."""
    desired_kl: float = 0.01
    """Target KL divergence per update of the adaptive schedule."""
    schedule: Schedule = "adaptive"
    """Step-size schedule (:data:`~racon_warp.options.Schedule`): ``adaptive`` (KL-driven) or ``fixed``."""
    init_std: float = 0.4
    """Initial action noise std in action units (controller: x action_scale 0.5 = 0.2 rad)."""

    def __post_init__(self):
        check_network(self.hidden_dims, "PPOConfig.hidden_dims")
        if not 0 < self.gamma <= 1 or not 0 <= self.lam <= 1:
            raise RaconError(f"PPOConfig.gamma must be in (0, 1] and lam in [0, 1], got {self.gamma}, {self.lam}")
        for name in (
            "learning_rate",
            "init_std",
            "num_learning_epochs",
            "num_mini_batches",
            "clip_param",
            "desired_kl",
        ):
            if not getattr(self, name) > 0:
                raise RaconError(f"PPOConfig.{name} must be > 0, got {getattr(self, name)}")
        check_choice(self.schedule, Schedule, "PPOConfig.schedule")
        check_choice(self.activation, Activation, "PPOConfig.activation")

    def algorithm_kwargs(self, gamma: float) -> dict:
        return dict(
            num_learning_epochs=self.num_learning_epochs, num_mini_batches=self.num_mini_batches, clip_param=self.clip_param,
            gamma=gamma, lam=self.lam, value_loss_coef=self.value_loss_coef, entropy_coef=self.entropy_coef,
            learning_rate=self.learning_rate, max_grad_norm=self.max_grad_norm, optimizer="adam",
            schedule=self.schedule, desired_kl=self.desired_kl, use_clipped_value_loss=self.use_clipped_value_loss,
        )  # fmt: skip


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """One run: the environment (``env``) and the learners that train in it."""

    name: str = "racon"
    env: EnvConfig = field(default_factory=EnvConfig)
    learn_retriever: bool = True
    """False: the fixed weights ``env.retrieval.fixed_weights`` (1 for the ablation, hand-set for
    DReCon). With ``skills``, the learned policy in the retriever's place is ASE's steering policy:
    it picks the controller's latent instead of retrieval weights (retrieval keeps the fixed ones)."""
    learn_controller: bool = True
    """False: the controller and the discriminator stay as loaded (``--init-from``) and only the
    retriever (or steering) policy learns; the controller acts with its mean action."""
    steps_per_iteration: int = 56
    """Control steps per environment per iteration (a multiple of the retrieval interval, 14)."""
    discriminator: DiscriminatorConfig | None = field(default_factory=DiscriminatorConfig)
    """None: no motion prior (DReCon)."""
    controller: PPOConfig = field(default_factory=PPOConfig)
    retriever: PPOConfig = field(default_factory=PPOConfig)
    skills: SkillConfig | None = None
    """ASE's skill latents (:mod:`.skills`): the controller reads a latent z after its observation
    and the discriminator carries an encoder head; None: no latents (every other configuration)."""
    seed: int = 0

    def __post_init__(self):
        if not MAX_STEPS_PER_ITERATION.ok(self.steps_per_iteration, 1):
            raise RaconError(
                f"TrainConfig.steps_per_iteration must be {MAX_STEPS_PER_ITERATION.span(1)}, got {brief_value(self.steps_per_iteration)}"
            )
        if self.steps_per_iteration % RETRIEVAL_INTERVAL:
            raise RaconError(
                f"TrainConfig.steps_per_iteration must be a multiple of the retrieval interval {RETRIEVAL_INTERVAL}, got {self.steps_per_iteration}"
            )
        if self.discriminator is not None and self.discriminator.history == 3 and not self.env.use_retrieval:
            raise RaconError(
                "discriminator.history 3 needs the retrieved reference (env.use_retrieval): use history 2 without retrieval"
            )
        if not self.learn_controller and not self.learn_retriever:
            raise RaconError("TrainConfig.learn_controller and learn_retriever are both false: nothing would learn")
        if self.skills is not None:
            if self.discriminator is None:
                raise RaconError("TrainConfig.skills needs a discriminator: the skill encoder is a head of it")
            if self.env.use_retrieval:
                raise RaconError("TrainConfig.skills replace the retrieved reference: set env.use_retrieval false")
            if self.learn_retriever and self.learn_controller:
                raise RaconError(
                    "TrainConfig.skills with learn_retriever steers a frozen, pre-trained controller: set learn_controller false "
                    "(ASE's two stages are the configurations ase-llc, then ase)"
                )

    def with_env(self, **changes) -> TrainConfig:
        """This configuration with ``env`` fields changed (``cfg.with_env(episode_s=5.0)``)."""
        return dataclasses.replace(self, env=dataclasses.replace(self.env, **changes))

    def replace(self, **changes) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """Plain data (dicts, lists, strings, numbers, None): what a checkpoint stores."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping) -> TrainConfig:
        """The inverse of :meth:`to_dict` (see :func:`from_dict`)."""
        return from_dict(cls, d)


def from_dict(cls: type, data: Mapping, path: str = ""):
    """Build the dataclass ``cls`` from plain data, recursing by its fields' types
    (:func:`typing.get_type_hints`): nested and optional (``X | None``) dataclasses, tuples
    (from lists), dicts, and scalars (an int is accepted for a float). Missing keys take the
    field's default. Unknown keys are a ``ValueError`` and wrong types a ``TypeError``, both
    naming the key's dotted path from the root (``controller.lr``); ``path`` prefixes it."""
    return _build(cls, data, path)


def _join(path: str, key) -> str:
    return f"{path}.{key}" if path else str(key)


def _build(tp, value, path: str):
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Literal:  # an option (racon_warp.options): one of its values
        if value not in args:
            raise RaconError(
                f"configuration key {path!r} must be one of {', '.join(map(str, args))}, got {value!r:.60}"
            )
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        arms = [a for a in args if a is not type(None)]
        if len(arms) != 1:
            raise RaconTypeError(f"configuration key {path!r}: unions of several types are not supported ({tp})")
        return _build(arms[0], value, path)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise RaconTypeError(
                f"configuration key {path or tp.__name__!r} must be a mapping of {tp.__name__} fields, got {value!r:.60}"
            )
        hints = typing.get_type_hints(tp)
        names = [f.name for f in dataclasses.fields(tp) if f.init]
        unknown = [_join(path, k) for k in value if k not in names]
        if unknown:
            raise RaconError(
                f"unknown configuration key{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))}; {tp.__name__} has {', '.join(names)}"
            )
        return tp(**{k: _build(hints[k], v, _join(path, k)) for k, v in value.items()})
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise RaconTypeError(f"configuration key {path!r} must be a list, got {value!r:.60}")
        if len(args) == 2 and args[1] is Ellipsis:
            args = (args[0],) * len(value)
        elif len(args) != len(value):
            raise RaconTypeError(f"configuration key {path!r} must have {len(args)} entries, got {len(value)}")
        return tuple(_build(t, v, f"{path}[{i}]") for i, (t, v) in enumerate(zip(args, value)))
    if origin is dict:
        if not isinstance(value, Mapping):
            raise RaconTypeError(f"configuration key {path!r} must be a mapping, got {value!r:.60}")
        key_type, value_type = args
        return {_build(key_type, k, _join(path, k)): _build(value_type, v, _join(path, k)) for k, v in value.items()}
    accepted = {float: (int, float), int: (int,), bool: (bool,), str: (str,)}.get(tp)
    if accepted is None:
        raise RaconTypeError(f"configuration key {path!r}: unsupported field type {tp}")
    if not isinstance(value, accepted) or (tp is not bool and isinstance(value, bool)):
        raise RaconTypeError(
            f"configuration key {path!r} must be {tp.__name__}, got {value!r:.60} ({type(value).__name__})"
        )
    if tp is float:
        try:
            return float(value)
        except OverflowError:  # an integer beyond float's range (JSON admits any number of digits)
            raise RaconError(f"configuration key {path!r} must be a float, got {brief_value(value)}") from None
    return value


def apply_overrides(config: TrainConfig, overrides: Iterable[str]) -> TrainConfig:
    """``config`` with ``KEY=VALUE`` overrides applied, in order: KEY is a dotted path into the
    tree (``controller.learning_rate``, ``world.substeps``, ``retrieval.fixed_weights.head_z``),
    VALUE is JSON (``1e-4``, ``[512, 256]``, ``true``, ``null``) or else a plain string
    (``weighted``). The result is rebuilt with :func:`from_dict`, so unknown keys and wrong
    types fail as they would in a checkpoint; a key below a disabled (None) part is an error."""
    tree = config.to_dict()
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise RaconError(f"override {item!r} must be KEY=VALUE, e.g. controller.learning_rate=1e-4")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        *parents, leaf = key.split(".")
        node = tree
        for i, part in enumerate(parents):
            child = node.get(part)
            if not isinstance(child, dict):
                what = (
                    f"is None in configuration {config.name!r}"
                    if part in node and child is None
                    else "is not a configuration group"
                )
                raise RaconError(f"override {key!r}: {'.'.join(parents[: i + 1])!r} {what}")
            node = child
        node[leaf] = value
        try:  # rebuilt after each override, so that an error names the one that caused it
            config = from_dict(TrainConfig, tree)
        except (TypeError, ValueError) as e:
            raise RaconError(f"override {item!r}: {e}") from None
    return config


# DReCon's motion matching weighs velocities and feet most (hand-set, as motion matching does).
DRECON_WEIGHTS: dict[str, float] = {
    "root_vel_x": 2.0, "root_vel_y": 2.0, "root_yaw_rate": 1.0, "mean_vel_x": 3.0, "mean_vel_y": 3.0,
    **{f"{body}_{axis}": w for body, w in (("right_hand", 0.5), ("left_hand", 0.5), ("right_foot", 1.5), ("left_foot", 1.5), ("head", 0.5)) for axis in "xyz"},
    "root_height": 1.0,
}  # fmt: skip
ASE_ENV = EnvConfig(
    databases=DatabaseConfig(names=("locomotion",)), use_retrieval=False, residual_actions=False, controller_goal=False
)
"""The environment of both ASE stages (the steering stage acts through the controller as it was
pre-trained): no retrieval, absolute PD targets, a controller that sees its state and latent."""
CONFIGS: dict[str, TrainConfig] = {
    "racon": TrainConfig(),
    "racon-fixed-retriever": TrainConfig(name="racon-fixed-retriever", learn_retriever=False),
    "racon-no-ragail": TrainConfig(name="racon-no-ragail", discriminator=DiscriminatorConfig(history=2)),
    "amp": TrainConfig(
        name="amp", learn_retriever=False, discriminator=DiscriminatorConfig(history=2),
        env=EnvConfig(use_retrieval=False, residual_actions=False, rewards=RewardConfig(w_g=0.5, w_ref=0.0, w_prior=0.5)),
    ),
    "drecon": TrainConfig(
        name="drecon", learn_retriever=False, discriminator=None,
        env=EnvConfig(
            retrieval=RetrievalConfig(fixed_weights=DRECON_WEIGHTS),
            rewards=RewardConfig(w_g=0.0, w_ref=1.0, w_prior=0.0, w_h=0.1, w_rrot=0.2, w_ravel=0.1, w_loc=0.3, w_pose=0.3),
        ),
    ),
    # ASE's pre-training: the style and the mutual-information rewards weigh 0.5 each, no task reward
    "ase-llc": TrainConfig(
        name="ase-llc", learn_retriever=False, skills=SkillConfig(), discriminator=DiscriminatorConfig(history=2),
        env=ASE_ENV.replace(rewards=RewardConfig(w_g=0.0, w_ref=0.0, w_prior=0.5, w_mi=0.5)),
    ),
    # ASE's steering: task 0.9, style 0.1 from the frozen discriminator; latent noise 0.1 (ASE's exp(-2.3))
    "ase": TrainConfig(
        name="ase", learn_controller=False, skills=SkillConfig(), discriminator=DiscriminatorConfig(history=2),
        retriever=PPOConfig(init_std=0.1), env=ASE_ENV.replace(rewards=RewardConfig(w_g=0.9, w_ref=0.0, w_prior=0.1)),
    ),
}  # fmt: skip


def get_config(name: str) -> TrainConfig:
    try:
        return CONFIGS[name]
    except KeyError:
        raise UnknownNameError(f"unknown config {name!r}; choose one of {', '.join(CONFIGS)}") from None
