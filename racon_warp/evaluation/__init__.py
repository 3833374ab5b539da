"""Evaluation: task and robustness metrics, motion-window FID and MultiModality, command suites,
and the scripted play loop (:mod:`.play`, :mod:`.script`) of trained policies.

Definitions with units: ``docs/metrics.md``. The pieces, bottom up: :class:`Trajectory` (recorded
arrays) -> :mod:`.metrics` (MVE, TRate, Len, ...) and :mod:`.embedding` + :mod:`.distances` (FID,
MModality) -> :mod:`.suites` (seeded commands) -> :mod:`.evaluate` (rollouts, reports) ->
:mod:`.table` (the paper's tables) -> ``racon eval``.
"""

from .distances import DistanceConfig, Standardiser, fid, frechet_distance, gaussian_stats, multimodality
from .embedding import WINDOW_FEATURE_NAMES, WindowConfig, Windows, database_windows, motion_windows, trajectory_windows, window_embedding
from .evaluate import DatabaseSet, EvalConfig, RealReference, evaluate, rollout, score
from .metrics import episode_metrics, facing_error_deg, steps_since_command_change, trajectory_metrics, velocity_errors
from .suites import SUITES, CommandSchedule, SuiteConfig, clip_speeds, make_schedule
from .trajectory import Trajectory, first_episode_fell, first_episode_length, first_episode_mask

__all__ = [
    "SUITES", "WINDOW_FEATURE_NAMES", "CommandSchedule", "DatabaseSet", "DistanceConfig", "EvalConfig", "RealReference",
    "Standardiser", "SuiteConfig", "Trajectory", "WindowConfig", "Windows", "clip_speeds", "database_windows",
    "episode_metrics", "evaluate", "facing_error_deg", "fid", "first_episode_fell", "first_episode_length",
    "first_episode_mask", "frechet_distance", "gaussian_stats", "make_schedule", "motion_windows", "multimodality",
    "rollout", "score", "steps_since_command_change", "trajectory_metrics", "trajectory_windows", "velocity_errors", "window_embedding",
]  # fmt: skip
