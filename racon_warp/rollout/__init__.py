"""Rollouts of trained policies: the recorded :class:`~.trajectory.Trajectory`, play scripts
(:mod:`.script`) and the play session (:mod:`.play`), below the evaluation that scores them and
the export that displays them. The names load on first use."""

from .._lazy import lazy_exports

__all__ = [
    "EVAL_FIELDS",
    "EXPORT_FIELDS",
    "Trajectory",
    "TrajectoryRecorder",
    "first_episode_fell",
    "first_episode_length",
    "first_episode_mask",
]
__getattr__ = lazy_exports(__name__, {name: "trajectory" for name in __all__})
