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
gamma 0.97, learning rate 5e-5, Adam, 30 Hz control.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from ..errors import UnknownNameError
from ..sim.commands import CommandConfig
from .discriminator import DiscriminatorConfig
from .rewards import RewardConfig


@dataclass(frozen=True, kw_only=True)
class PPOConfig:
    hidden_dims: tuple[int, ...] = (1024, 512)
    activation: str = "elu"
    gamma: float = 0.97
    """Discount per control step (the retriever's per-decision discount is gamma ** interval)."""
    lam: float = 0.95
    learning_rate: float = 5e-5
    num_learning_epochs: int = 5
    num_mini_batches: int = 4
    clip_param: float = 0.2
    entropy_coef: float = 0.0
    value_loss_coef: float = 1.0
    max_grad_norm: float = 1.0
    desired_kl: float = 0.01
    schedule: str = "fixed"
    init_std: float = 0.5

    def algorithm_kwargs(self, gamma: float) -> dict:
        return dict(
            num_learning_epochs=self.num_learning_epochs, num_mini_batches=self.num_mini_batches, clip_param=self.clip_param,
            gamma=gamma, lam=self.lam, value_loss_coef=self.value_loss_coef, entropy_coef=self.entropy_coef,
            learning_rate=self.learning_rate, max_grad_norm=self.max_grad_norm, optimizer="adam",
            schedule=self.schedule, desired_kl=self.desired_kl,
        )  # fmt: skip


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    name: str = "racon"
    train_databases: tuple[str, ...] = ("locomotion", "cartwheel")
    """Databases assigned at random to environments at reset (names or .npz paths)."""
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
    steps_per_iteration: int = 56
    """Control steps per environment per iteration (a multiple of the retrieval interval, 14)."""
    discriminator: DiscriminatorConfig | None = field(default_factory=DiscriminatorConfig)
    """None: no motion prior (DReCon)."""
    disc_updates_per_iteration: int = 4
    rewards: RewardConfig = field(default_factory=RewardConfig)
    controller: PPOConfig = field(default_factory=PPOConfig)
    retriever: PPOConfig = field(default_factory=PPOConfig)
    commands: CommandConfig = field(default_factory=CommandConfig)
    substeps: int = 4
    hands_may_touch: bool | None = None
    """Whether hands may touch the ground; None: when a training database is named *cartwheel*."""
    seed: int = 0

    def __post_init__(self):
        if self.steps_per_iteration <= 0:
            raise ValueError(f"TrainConfig.steps_per_iteration must be > 0, got {self.steps_per_iteration}")
        if self.episode_s <= 0:
            raise ValueError(f"TrainConfig.episode_s must be > 0, got {self.episode_s}")
        if not self.train_databases:
            raise ValueError("TrainConfig.train_databases must name at least one database")

    def replace(self, **changes) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        d = dict(d)
        d["discriminator"] = DiscriminatorConfig(**_tuples(d["discriminator"])) if d.get("discriminator") else None
        d["rewards"] = RewardConfig(**d["rewards"])
        d["controller"] = PPOConfig(**_tuples(d["controller"]))
        d["retriever"] = PPOConfig(**_tuples(d["retriever"]))
        d["commands"] = CommandConfig(**_tuples(d["commands"]))
        return cls(**_tuples(d))


def _tuples(d: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


# DReCon's motion matching weighs velocities and feet most (hand-set, as motion matching does).
DRECON_WEIGHTS = (2.0, 2.0, 1.0, 3.0, 3.0) + (0.5,) * 6 + (1.5,) * 6 + (0.5,) * 3 + (1.0,)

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
