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
============================  =============================================================

The paper's hyper-parameters are the defaults where it gives them: MLPs [1024, 512], PPO,
gamma 0.97, Adam, 30 Hz control. Where training needs more than the paper says, the choice is
ours and documented at the field: an adaptive PPO step size from 3e-4 (the paper's fixed 5e-5
learned too slowly at thousands of environments), no value clipping (returns of 15-25 made the
clipped critic learn half as fast), exploration noise of 0.2 rad on the PD targets.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field

from ..errors import UnknownNameError
from ..sim.commands import CommandConfig
from .discriminator import DiscriminatorConfig
from ..sim.rewards import RewardConfig


@dataclass(frozen=True, kw_only=True)
class PPOConfig:
    """One policy's network and PPO settings (rsl-rl ``PPO``); ``TrainConfig.controller`` and
    ``TrainConfig.retriever``."""

    hidden_dims: tuple[int, ...] = (1024, 512)
    """Hidden layer widths of the actor and the critic MLPs (the paper's [1024, 512])."""
    activation: str = "elu"
    """Activation of the hidden layers (an rsl-rl activation name)."""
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
    schedule: str = "adaptive"
    """Step-size schedule: ``adaptive`` (KL-driven) or ``fixed``."""
    init_std: float = 0.4
    """Initial action noise std in action units (controller: x action_scale 0.5 = 0.2 rad)."""

    def algorithm_kwargs(self, gamma: float) -> dict:
        return dict(
            num_learning_epochs=self.num_learning_epochs, num_mini_batches=self.num_mini_batches, clip_param=self.clip_param,
            gamma=gamma, lam=self.lam, value_loss_coef=self.value_loss_coef, entropy_coef=self.entropy_coef,
            learning_rate=self.learning_rate, max_grad_norm=self.max_grad_norm, optimizer="adam",
            schedule=self.schedule, desired_kl=self.desired_kl, use_clipped_value_loss=self.use_clipped_value_loss,
        )  # fmt: skip


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    name: str = "racon"
    train_databases: tuple[str, ...] = ("locomotion", "cartwheel")
    """Databases assigned at random to environments at reset (names or .npz paths)."""
    database_weights: tuple[float, ...] | None = None
    """Probability weights of the databases at reset, also used for the demonstrations (None: equal)."""
    use_retrieval: bool = True
    """False for the AMP baseline: no reference, the controller sees state and goal only."""
    learn_retriever: bool = True
    """False: fixed weights ``fixed_weights`` (1 for the ablation, hand-set for DReCon)."""
    fixed_weights: tuple[float, ...] | None = None
    """Weights per retrieval feature when the retriever is not learned (None: all ones)."""
    residual_actions: bool = True
    """PD targets = reference hinge angles + action_scale * action (else action_scale * action)."""
    action_scale: float = 0.5
    """[rad] per unit action."""
    episode_s: float = 10.0
    """Episode length [s]; time-outs bootstrap."""
    randomize_episode_start: bool = True
    """Start the environments at random points of their first episode, so that time-outs spread
    over the iterations instead of arriving all at once (training only)."""
    steps_per_iteration: int = 56
    """Control steps per environment per iteration (a multiple of the retrieval interval, 14)."""
    discriminator: DiscriminatorConfig | None = field(default_factory=DiscriminatorConfig)
    """None: no motion prior (DReCon)."""
    rewards: RewardConfig = field(default_factory=RewardConfig)
    controller: PPOConfig = field(default_factory=PPOConfig)
    retriever: PPOConfig = field(default_factory=PPOConfig)
    commands: CommandConfig = field(default_factory=CommandConfig)
    substeps: int = 4
    """Physics steps per 30 Hz control step."""
    retrieval_metric: str = "literal"
    """``literal`` (Q = w * q against the keys, the paper's) or ``weighted`` (sum w (q - k)^2)."""
    seed: int = 0

    def __post_init__(self):
        if self.steps_per_iteration <= 0:
            raise ValueError(f"TrainConfig.steps_per_iteration must be > 0, got {self.steps_per_iteration}")
        if self.episode_s <= 0:
            raise ValueError(f"TrainConfig.episode_s must be > 0, got {self.episode_s}")
        if not self.train_databases:
            raise ValueError("TrainConfig.train_databases must name at least one database")
        if self.database_weights is not None and len(self.database_weights) != len(self.train_databases):
            raise ValueError(f"TrainConfig.database_weights needs one weight per training database, got {self.database_weights}")

    def replace(self, **changes) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        """The inverse of :meth:`to_dict`; unknown keys are an error naming them."""
        return _from_dict(cls, d)


def _from_dict(cls, d: dict):
    """Build dataclass ``cls`` from a plain dict, recursing into nested dataclass fields (also
    optional ones) and turning lists back into tuples."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown fields {sorted(unknown)}")
    kwargs = {}
    for name, value in d.items():
        kinds = [t for t in (typing.get_args(hints[name]) or (hints[name],)) if dataclasses.is_dataclass(t)]
        if kinds and isinstance(value, dict):
            value = _from_dict(kinds[0], value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    return cls(**kwargs)


def feature_weights(**by_group: float) -> tuple[float, ...]:
    """Retrieval weights in the feature order, from weights per feature name or name prefix
    (``root_vel``, ``mean_vel``, ``right_foot``, ...); features not named weigh 1."""
    from ..motion.features import FEATURE_NAMES

    out = []
    for name in FEATURE_NAMES:
        match = [w for prefix, w in by_group.items() if name == prefix or name.startswith(prefix + "_")]
        out.append(match[0] if match else 1.0)
    unused = [p for p in by_group if not any(n == p or n.startswith(p + "_") for n in FEATURE_NAMES)]
    if unused:
        raise ValueError(f"feature_weights: no retrieval feature named {unused}")
    return tuple(out)


# DReCon's motion matching weighs velocities and feet most (hand-set, as motion matching does).
DRECON_WEIGHTS = feature_weights(
    root_vel=2.0, root_yaw_rate=1.0, mean_vel=3.0, right_hand=0.5, left_hand=0.5, right_foot=1.5, left_foot=1.5, head=0.5, root_height=1.0,
)
CONFIGS: dict[str, TrainConfig] = {
    "racon": TrainConfig(),
    "racon-fixed-retriever": TrainConfig(name="racon-fixed-retriever", learn_retriever=False),
    "racon-no-ragail": TrainConfig(name="racon-no-ragail", discriminator=DiscriminatorConfig(history=2)),
    "amp": TrainConfig(
        name="amp", use_retrieval=False, learn_retriever=False, residual_actions=False, discriminator=DiscriminatorConfig(history=2),
        rewards=RewardConfig(w_g=0.5, w_ref=0.0, w_prior=0.5),
    ),
    "drecon": TrainConfig(
        name="drecon", learn_retriever=False, fixed_weights=DRECON_WEIGHTS, discriminator=None,
        rewards=RewardConfig(w_g=0.0, w_ref=1.0, w_prior=0.0, w_h=0.1, w_rrot=0.2, w_ravel=0.1, w_loc=0.3, w_pose=0.3),
    ),
}  # fmt: skip


def get_config(name: str) -> TrainConfig:
    try:
        return CONFIGS[name]
    except KeyError:
        raise UnknownNameError(f"unknown config {name!r}; choose one of {', '.join(CONFIGS)}") from None
