"""The enumerated options of the project, each a ``Literal`` type named once (standard library
only: the command line reads them without importing Warp or torch).

A configuration field is annotated with its type (``metric: Metric = "literal"``);
:func:`check_choice` checks a value in the field's ``__post_init__`` and the configuration
reader (:func:`racon_warp.learning.configs.from_dict`) checks it by the annotation; the command
line offers :func:`choices` of the same type.
"""

from __future__ import annotations

import typing
from typing import Literal

from .errors import RaconError

Solver = Literal["mujoco-warp", "featherstone", "xpbd"]
"""Newton solvers a world can use (``mujoco-warp``, the default, is the stable one)."""
Metric = Literal["literal", "weighted"]
"""Retrieval metrics: ``literal`` compares Q = w * q with the keys (the paper's), ``weighted``
sums w (q - k)^2."""
ContactRule = Literal["feet", "hands"]
"""Which bodies of a database's motion may touch the ground without ending an episode."""
Schedule = Literal["adaptive", "fixed"]
"""rsl-rl PPO learning-rate schedules."""
Suite = Literal["in-range", "turns", "speed-changes", "paper"]
"""Command suites of ``racon eval`` (:mod:`racon_warp.evaluation.suites`)."""
DiscriminatorLoss = Literal["lsq", "bce"]
"""The discriminator's loss: least squares (AMP's, the default) or binary cross-entropy (the paper's)."""
Activation = Literal[
    "elu", "selu", "relu", "crelu", "lrelu", "tanh", "sigmoid", "softplus", "gelu", "swish", "mish", "identity"
]
"""Hidden-layer activations of the MLPs (rsl-rl's ``resolve_nn_activation`` names)."""


def choices(option) -> tuple[str, ...]:
    """The values of an option type, in order."""
    return typing.get_args(option)


def check_choice(value, option, what: str) -> None:
    """``ValueError`` naming ``what`` unless ``value`` is one of the option's values."""
    if value not in choices(option):
        raise RaconError(f"{what} must be one of {', '.join(choices(option))}, got {value!r}")


__all__ = [
    "Activation",
    "ContactRule",
    "DiscriminatorLoss",
    "Metric",
    "Schedule",
    "Solver",
    "Suite",
    "check_choice",
    "choices",
]
