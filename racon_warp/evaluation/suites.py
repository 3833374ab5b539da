"""Seeded command suites: what the gamepad asks of every character, step by step.

A suite is a sequence of *segments* per character: a command (direction, speed) held for 2-3 s,
rounded to whole retriever intervals, so that every change meets a retrieval decision (as in
training). Directions are angles relative to the character's heading at t = 0 (0 = straight
ahead, counter-clockwise positive); :meth:`CommandSchedule.commands` anchors them in the world.

=================  ===========================================================================
suite              segments
=================  ===========================================================================
``in-range``       speeds drawn from the database's own clip-speed distribution (between its
                   5th and 95th percentiles); after the first segment, half the segments keep
                   the direction and half turn by up to +-90 deg
``turns``          one in-range speed per character; every new segment reverses by 135-180 deg
                   (either side)
``speed-changes``  straight ahead; alternating slow (5th-25th percentile of the clip speeds)
                   and fast (75th-95th) segments, starting with either
``paper``          the paper's extreme switch, 1 -> 8 -> 1 m/s straight ahead, then random
                   gamepad segments: any turn (+-180 deg), speed uniform in 0-8 m/s
=================  ===========================================================================

A database's clip speeds are the norms of its keys' clip-mean horizontal velocity (``mean_vel``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ..constants import CONTROL_HZ
from ..errors import RaconError
from ..motion.database import MotionDatabase
from ..options import Suite, choices

SUITES = choices(Suite)


@dataclass(frozen=True, kw_only=True)
class SuiteConfig:
    hold_s: tuple[float, float] = (2.0, 3.0)
    """How long a command is held [s], uniform in this range, rounded to whole retriever intervals."""
    max_turn_deg: float = 90.0
    """``in-range``: largest turn between segments [deg]."""
    straight_fraction: float = 0.5
    """``in-range``: share of the segments after the first that keep the direction."""
    reversal_deg: tuple[float, float] = (135.0, 180.0)
    """``turns``: turn between segments [deg], either side."""
    speed_quantiles: tuple[float, float] = (0.05, 0.95)
    """``in-range``, ``turns``: the clip-speed quantiles commanded speeds lie between."""
    slow_quantiles: tuple[float, float] = (0.05, 0.25)
    """``speed-changes``: clip-speed quantiles of the slow segments."""
    fast_quantiles: tuple[float, float] = (0.75, 0.95)
    """``speed-changes``: clip-speed quantiles of the fast segments."""
    paper_switch: tuple[float, ...] = (1.0, 8.0, 1.0)
    """``paper``: speeds [m/s] of the opening segments, straight ahead (the paper's 1 <-> 8 m/s)."""
    paper_speed_range: tuple[float, float] = (0.0, 8.0)
    """``paper``: speed range [m/s] of the random gamepad segments."""

    def __post_init__(self):
        lo, hi = self.hold_s
        if not 0 < lo <= hi:
            raise RaconError(f"SuiteConfig.hold_s must satisfy 0 < low <= high, got {self.hold_s}")
        if not 0 <= self.max_turn_deg <= 180:
            raise RaconError(f"SuiteConfig.max_turn_deg must be in [0, 180], got {self.max_turn_deg}")
        if not 0 <= self.straight_fraction <= 1:
            raise RaconError(f"SuiteConfig.straight_fraction must be in [0, 1], got {self.straight_fraction}")
        a, b = self.reversal_deg
        if not 0 <= a <= b <= 180:
            raise RaconError(f"SuiteConfig.reversal_deg must satisfy 0 <= low <= high <= 180, got {self.reversal_deg}")
        for name in ("speed_quantiles", "slow_quantiles", "fast_quantiles"):
            a, b = getattr(self, name)
            if not 0 <= a <= b <= 1:
                raise RaconError(f"SuiteConfig.{name} must satisfy 0 <= low <= high <= 1, got {(a, b)}")
        a, b = self.paper_speed_range
        if not 0 <= a <= b:
            raise RaconError(
                f"SuiteConfig.paper_speed_range must satisfy 0 <= low <= high, got {self.paper_speed_range}"
            )
        if not self.paper_switch or min(self.paper_switch) < 0:
            raise RaconError(f"SuiteConfig.paper_switch must be non-empty speeds >= 0, got {self.paper_switch}")


@dataclass(kw_only=True)
class CommandSchedule:
    """Every character's command at every control step (numpy, host)."""

    suite: str
    angle: np.ndarray
    """Commanded direction [rad] relative to the character's heading at t = 0, float64 (T, N)."""
    speed: np.ndarray
    """Commanded speed [m/s], float64 (T, N)."""
    interval: int
    """Control steps between retriever decisions; commands change only at multiples of it."""

    @property
    def num_steps(self) -> int:
        return self.angle.shape[0]

    @property
    def num_envs(self) -> int:
        return self.angle.shape[1]

    def commands(self, initial_yaw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """World-frame commands for characters whose headings at t = 0 are ``initial_yaw`` (N,)
        [rad]: direction (T, N, 2) unit and speed (T, N) [m/s], float32 on its device."""
        if tuple(initial_yaw.shape) != (self.num_envs,):
            raise RaconError(f"initial_yaw must have shape ({self.num_envs},), got {tuple(initial_yaw.shape)}")
        device = initial_yaw.device
        world = torch.as_tensor(self.angle, dtype=torch.float64, device=device) + initial_yaw.to(torch.float64)[None, :]
        direction = torch.stack([torch.cos(world), torch.sin(world)], dim=-1).float()
        return direction, torch.as_tensor(self.speed, dtype=torch.float32, device=device)


def clip_speeds(db: MotionDatabase) -> np.ndarray:
    """Clip-mean horizontal speed [m/s] of every clip of ``db``, float64 (num_clips,)."""
    v = db.clip_velocity.astype(np.float64)
    return np.hypot(v[:, 0], v[:, 1])


def make_schedule(
    suite: str,
    *,
    num_steps: int,
    speed_pools: Sequence[np.ndarray],
    env_database: np.ndarray,
    interval: int,
    seed: int = 0,
    config: SuiteConfig = SuiteConfig(),
    fps: float = CONTROL_HZ,
) -> CommandSchedule:
    """The commands of ``suite`` for ``len(env_database)`` characters over ``num_steps`` steps.

    speed_pools: per database, its clip speeds [m/s] (:func:`clip_speeds`); env_database (N,)
    int: each character's database index into ``speed_pools``; interval: control steps between
    retriever decisions. The same arguments and seed give the same schedule.
    """
    if suite not in SUITES:
        raise RaconError(f"unknown suite {suite!r}; choose one of {', '.join(SUITES)}")
    if num_steps <= 0 or interval <= 0:
        raise RaconError(f"num_steps and interval must be > 0, got {num_steps} and {interval}")
    env_database = np.asarray(env_database, dtype=np.int64)
    if env_database.ndim != 1 or len(env_database) == 0:
        raise RaconError(f"env_database must have shape (N >= 1,), got {env_database.shape}")
    if env_database.min() < 0 or env_database.max() >= len(speed_pools):
        raise RaconError(
            f"env_database indexes {len(speed_pools)} speed pools, got indices {env_database.min()}..{env_database.max()}"
        )
    for i, pool in enumerate(speed_pools):
        if len(pool) == 0:
            raise RaconError(f"speed pool {i} is empty (a database without clips)")
    n = len(env_database)
    rng = np.random.default_rng(seed)
    lo = max(1, round(config.hold_s[0] * fps / interval))
    hi = max(lo, round(config.hold_s[1] * fps / interval))
    num_segments = math.ceil(num_steps / (lo * interval)) + 1
    hold = rng.integers(lo, hi + 1, size=(n, num_segments)) * interval  # (N, K) steps

    def quantile_speeds(q: tuple[float, float], shape) -> np.ndarray:
        """Speeds drawn from each character's clip-speed distribution between quantiles q."""
        u = rng.uniform(q[0], q[1], size=(n,) + shape)
        out = np.empty_like(u)
        for d, pool in enumerate(speed_pools):
            rows = env_database == d
            out[rows] = np.quantile(pool, u[rows])
        return out

    k = num_segments
    turn = np.zeros((n, k))
    if suite == "in-range":
        speed = quantile_speeds(config.speed_quantiles, (k,))
        turns = np.deg2rad(rng.uniform(-config.max_turn_deg, config.max_turn_deg, size=(n, k - 1)))
        turn[:, 1:] = np.where(rng.random((n, k - 1)) < config.straight_fraction, 0.0, turns)
    elif suite == "turns":
        speed = np.repeat(quantile_speeds(config.speed_quantiles, (1,)), k, axis=1)
        side = np.where(rng.random((n, k - 1)) < 0.5, -1.0, 1.0)
        turn[:, 1:] = side * np.deg2rad(rng.uniform(*config.reversal_deg, size=(n, k - 1)))
    elif suite == "speed-changes":
        slow, fast = quantile_speeds(config.slow_quantiles, (k,)), quantile_speeds(config.fast_quantiles, (k,))
        start_fast = rng.random((n, 1)) < 0.5
        fast_now = (np.arange(k)[None, :] % 2 == 0) == start_fast
        speed = np.where(fast_now, fast, slow)
    else:  # paper
        speed = rng.uniform(*config.paper_speed_range, size=(n, k))
        turn = rng.uniform(-math.pi, math.pi, size=(n, k))
        m = min(len(config.paper_switch), k)
        speed[:, :m] = config.paper_switch[:m]
        turn[:, :m] = 0.0
    angle = np.cumsum(turn, axis=1)
    # segment of each step: how many segments have ended by then
    ends = np.cumsum(hold, axis=1)  # (N, K)
    steps = np.arange(num_steps)
    segment = (ends[None, :, :] <= steps[:, None, None]).sum(-1)  # (T, N)
    cols = np.arange(n)[None, :]
    wrapped = np.remainder(angle[cols, segment] + math.pi, 2 * math.pi) - math.pi
    return CommandSchedule(suite=suite, angle=wrapped, speed=speed[cols, segment], interval=interval)
