"""The environment's configuration: what a character's world, task and rewards are.

:class:`EnvConfig` is everything :class:`~racon_warp.task.env.RaconEnv` reads; the learners'
settings (PPO, discriminator, rollout length) live beside it in
:class:`~racon_warp.learning.configs.TrainConfig`, which nests it as ``env`` (an environment
configuration apart from the agent's, as rsl-rl and mjlab keep them).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from ..errors import RaconError, RaconTypeError
from ..limits import MAX_EPISODE_S, brief_value
from ..motion.features import FEATURE_NAMES
from ..options import Metric, check_choice
from ..sim.world import WorldConfig
from .commands import CommandConfig
from .rewards import RewardConfig


@dataclass(frozen=True, kw_only=True)
class RetrievalConfig:
    """How the query meets the keys, and the weights when no retriever is learned."""

    metric: Metric = "literal"
    """``literal`` (Q = w * q against the keys, the paper's) or ``weighted`` (sum w (q - k)^2);
    :data:`racon_warp.options.Metric`."""
    fixed_weights: dict[str, float] = field(default_factory=dict)
    """Weight (> 0) per retrieval feature, by the names of
    :data:`~racon_warp.motion.features.FEATURE_NAMES`, used when the retriever is not learned;
    features not named weigh 1 (the fixed-retriever ablation names none)."""

    def __post_init__(self):
        check_choice(self.metric, Metric, "RetrievalConfig.metric")
        unknown = [name for name in self.fixed_weights if name not in FEATURE_NAMES]
        if unknown:
            raise RaconError(
                f"RetrievalConfig.fixed_weights names unknown features {unknown}; the features are {', '.join(FEATURE_NAMES)}"
            )
        bad = {
            name: w
            for name, w in self.fixed_weights.items()
            if not (isinstance(w, int | float) and math.isfinite(w) and w > 0)
        }
        if bad:
            raise RaconError(f"RetrievalConfig.fixed_weights must be finite numbers > 0, got {bad}")

    def weight_vector(self) -> tuple[float, ...]:
        """The fixed weights in feature order, (FEATURE_DIM,) = (21,)."""
        return tuple(float(self.fixed_weights.get(name, 1.0)) for name in FEATURE_NAMES)


@dataclass(frozen=True, kw_only=True)
class DatabaseConfig:
    """The environment's training databases."""

    names: tuple[str, ...] = ("locomotion", "cartwheel")
    """Databases assigned at random to environments at reset (registry names, .npz files or folders of motion files: :class:`~racon_warp.motion.registry.DatabaseRef`)."""
    weights: tuple[float, ...] | None = None
    """Probability weights of the databases at reset, also used for the demonstrations (None: equal)."""

    def __post_init__(self):
        if not self.names:
            raise RaconError("DatabaseConfig.names must name at least one database")
        if self.weights is not None and (
            len(self.weights) != len(self.names) or min(self.weights) < 0 or sum(self.weights) <= 0
        ):
            raise RaconError(
                f"DatabaseConfig.weights needs one weight >= 0 per database ({len(self.names)}) with a positive sum, got {self.weights}"
            )


@dataclass(frozen=True, kw_only=True)
class EnvConfig:
    """The RACon environment: databases, physics, retrieval, commands, rewards and episodes."""

    databases: DatabaseConfig = field(default_factory=DatabaseConfig)
    world: WorldConfig = field(default_factory=WorldConfig)
    """Physics: substeps, solver, PD gain scale, termination, contact capacity."""
    retrieval: RetrievalConfig = field(default_factory=RetrievalConfig)
    commands: CommandConfig = field(default_factory=CommandConfig)
    rewards: RewardConfig = field(default_factory=RewardConfig)
    use_retrieval: bool = True
    """False for the AMP baseline: no reference, the controller sees state and goal only."""
    controller_goal: bool = True
    """The controller observes the goal. False for ASE's latent-conditioned controller, which
    observes its state (and, after it, the runner's skill latent) only: the goal reaches it
    through the high-level policy that picks the latent."""
    residual_actions: bool = True
    """PD targets = reference hinge angles + action_scale * action (else action_scale * action)."""
    action_scale: float = 0.5
    """[rad] per unit action."""
    episode_s: float = 10.0
    """Episode length [s]; time-outs bootstrap."""
    randomize_episode_start: bool = True
    """Start the environments at random points of their first episode, so that time-outs spread
    over the iterations instead of arriving all at once (training only)."""
    reference_termination_m: float = 0.5
    """End a training episode when the key bodies (hands, feet, head) are farther than this from
    those of the reference s_retr(t+1) they track, on average [m, world frame] (DeepMimic/PHC-style
    early termination: a character that has lost its reference stops collecting samples of
    states it cannot recover from). 0 turns it off; evaluation and play always run without it, so
    that their TRate counts falls only. Counted apart as ``episode/reference_far_share``."""

    def __post_init__(self):
        for name in ("use_retrieval", "residual_actions", "randomize_episode_start"):
            if type(getattr(self, name)) is not bool:
                raise RaconTypeError(
                    f"EnvConfig.{name} must be True or False, got {getattr(self, name)!r:.40} ({type(getattr(self, name)).__name__})"
                )
        if not (MAX_EPISODE_S.ok(self.episode_s) and self.episode_s > 0):  # the episode length in steps is made from it
            raise RaconError(
                f"EnvConfig.episode_s must be in (0, {MAX_EPISODE_S.value}] s ({MAX_EPISODE_S.name}), got {brief_value(self.episode_s)}"
            )
        if not math.isfinite(self.action_scale):
            raise RaconError(f"EnvConfig.action_scale must be finite, got {self.action_scale}")
        if not (math.isfinite(self.reference_termination_m) and self.reference_termination_m >= 0):
            raise RaconError(
                f"EnvConfig.reference_termination_m must be finite and >= 0 (0: off), got {self.reference_termination_m}"
            )

    def replace(self, **changes) -> EnvConfig:
        return dataclasses.replace(self, **changes)
