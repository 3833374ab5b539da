"""Evaluation: task and robustness metrics, motion-window FID and MultiModality, command suites.

Definitions with units: ``docs/metrics.md``. The pieces, bottom up: a recorded
:class:`~racon_warp.rollout.trajectory.Trajectory` (:mod:`racon_warp.rollout`, the one recording
that play and the exporters use too) -> :mod:`.metrics` (MVE, TRate, Len, ...) and :mod:`.embedding` + :mod:`.distances` (FID,
MModality) -> :mod:`.suites` (seeded commands) -> :mod:`.evaluate` (rollouts, reports) ->
:mod:`.table` (the paper's tables) -> ``racon eval``.

The names load on first use (``racon eval --help`` imports no torch).
"""

from .._lazy import lazy_exports

__all__ = [
    "SUITES", "WINDOW_FEATURE_NAMES", "CommandSchedule", "DatabaseSet", "DistanceConfig", "EvalConfig", "RealReference",
    "Standardiser", "SuiteConfig", "WindowConfig", "Windows", "clip_speeds", "database_windows",
    "episode_metrics", "evaluate", "facing_error_deg", "fid", "fid_floor",
    "frechet_distance", "gaussian_stats", "make_schedule", "motion_windows", "multimodality",
    "rollout", "score", "steps_since_command_change", "trajectory_metrics", "trajectory_windows", "velocity_errors", "window_embedding",
]  # fmt: skip
__getattr__ = lazy_exports(
    __name__,
    {
        "CommandSchedule": "suites",
        "DatabaseSet": "evaluate",
        "DistanceConfig": "distances",
        "EvalConfig": "evaluate",
        "RealReference": "evaluate",
        "SUITES": "suites",
        "Standardiser": "distances",
        "SuiteConfig": "suites",
        "WINDOW_FEATURE_NAMES": "embedding",
        "WindowConfig": "embedding",
        "Windows": "embedding",
        "clip_speeds": "suites",
        "database_windows": "embedding",
        "episode_metrics": "metrics",
        "evaluate": "evaluate",
        "facing_error_deg": "metrics",
        "fid": "distances",
        "fid_floor": "distances",
        "frechet_distance": "distances",
        "gaussian_stats": "distances",
        "make_schedule": "suites",
        "motion_windows": "embedding",
        "multimodality": "distances",
        "rollout": "evaluate",
        "score": "evaluate",
        "steps_since_command_change": "metrics",
        "trajectory_metrics": "metrics",
        "trajectory_windows": "embedding",
        "velocity_errors": "metrics",
        "window_embedding": "embedding",
    },
)
