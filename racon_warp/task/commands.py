"""Gamepad-style locomotion commands: a direction on the ground plane and a speed.

Training commands follow the motion data, so that the policies are asked for what the data can
show: a new command takes the speed of a random clip of the environment's database, and either
that clip's direction of travel relative to its heading (so cartwheels go sideways) or a turn of
up to ``max_turn_deg`` from the character's heading; a configurable share of commands is drawn
out of range (any speed in ``speed_range``, any direction). A command is held for
``hold_decisions`` retriever decisions, and redrawn at every reset.

Evaluation and play set commands explicitly with :meth:`Commands.hold`. All state lives in
device tensors; draws come from a seeded generator with no host sync.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import warp as wp

from ..constants import CONTROL_HZ
from ..errors import RaconError
from ..snapshot import check_tensors_state, first_out_of_range
from . import kernels as env_kernels

if TYPE_CHECKING:
    from ..retrieval.table import FrameTable


@dataclass(frozen=True, kw_only=True)
class CommandConfig:
    hold_decisions: tuple[int, int] = (4, 12)
    """A command holds for k retriever decisions (k uniform in this range, inclusive; 14 steps each)."""
    out_of_range_share: float = 0.1
    """Share of commands with any speed in ``speed_range`` and any direction."""
    turn_share: float = 0.35
    """Share of commands with a clip's speed and a turn uniform in +-``max_turn_deg`` from the heading."""
    max_turn_deg: float = 120.0
    """Largest turn of a ``turn_share`` command [deg]."""
    speed_range: tuple[float, float] = (0.0, 3.5)
    """Speed range of out-of-range commands [m/s] (and of every command without a clip table)."""
    speed_jitter: float = 0.1
    """Relative jitter of clip speeds: speed * (1 + U(-j, j))."""
    direction_jitter_deg: float = 10.0
    """Jitter of clip directions [deg]: U(-j, j)."""

    def __post_init__(self):
        lo, hi = self.speed_range
        if not 0 <= lo <= hi:
            raise RaconError(f"CommandConfig.speed_range must satisfy 0 <= low <= high, got {self.speed_range}")
        a, b = self.hold_decisions
        if not 1 <= a <= b:
            raise RaconError(f"CommandConfig.hold_decisions must satisfy 1 <= low <= high, got {self.hold_decisions}")
        if not (
            0 <= self.out_of_range_share <= 1
            and 0 <= self.turn_share <= 1
            and self.out_of_range_share + self.turn_share <= 1
        ):
            raise RaconError(
                f"CommandConfig: out_of_range_share and turn_share must be in [0, 1] with a sum <= 1, got {self.out_of_range_share}, {self.turn_share}"
            )


class Commands:
    """Per-environment command state: ``direction`` (N, 2) unit, world; ``speed`` (N,) [m/s];
    ``steps_since_change`` (N,) control steps since the command last changed."""

    def __init__(self, num_envs: int, config: CommandConfig, device, seed: int = 0, table: FrameTable | None = None):
        self.config = config
        self.table = table
        """The motion table whose clips in-range commands imitate (``FrameTable.clip_speed``,
        ``clip_angle``); None: every command is drawn from ``speed_range`` in any direction."""
        self.direction = torch.zeros(num_envs, 2, device=device)
        self.direction[:, 0] = 1.0
        self.speed = torch.zeros(num_envs, device=device)
        self.countdown = torch.zeros(num_envs, dtype=torch.long, device=device)
        self.steps_since_change = torch.zeros(num_envs, dtype=torch.long, device=device)
        self.held = False
        """True after :meth:`hold`: commands change only when set again."""
        self.generator = torch.Generator(device=device).manual_seed(seed)

    NUM_UNIFORMS = 8
    """Uniform draws one command takes (see :meth:`resample`)."""

    def resample(
        self, mask: torch.Tensor, database: torch.Tensor | None = None, heading: torch.Tensor | None = None, uniform: torch.Tensor | None = None,
    ) -> None:  # fmt: skip
        """Draw new commands where ``mask`` (N,) bool is set; ``database`` (N,) is each
        environment's database index into the motion table and ``heading`` (N,) [rad] its yaw.
        ``uniform`` (N, :attr:`NUM_UNIFORMS`) in [0, 1) supplies the randomness (None: drawn from
        :attr:`generator`), so that a caller can draw it outside a captured CUDA graph. State is
        updated in place (a captured graph keeps reading the same tensors)."""
        if self.held:
            return
        c, dev = self.config, self.speed.device
        n = self.speed.shape[0]
        u = torch.rand((n, self.NUM_UNIFORMS), generator=self.generator, device=dev) if uniform is None else uniform
        use_clips = self.table is not None and database is not None and heading is not None
        if use_clips:
            t, db = self.table, database.long()
            clip = t.db_clip_offset[db] + t.random_clips(db, u[:, 2])
            clip_speed, clip_angle, heading = (
                t.clip_speed[clip],
                t.clip_angle[clip],
                heading.to(torch.float32).contiguous(),
            )
        else:
            clip_speed = clip_angle = heading = self.speed  # not read
        f = wp.from_torch
        lo, hi = c.speed_range
        wp.launch(
            env_kernels.draw_commands_kernel,
            dim=n,
            inputs=[
                f(mask.contiguous(), dtype=wp.bool),
                f(u.contiguous()),
                int(use_clips),
                f(clip_speed),
                f(clip_angle),
                f(heading),
                float(lo),
                float(hi),
                float(c.speed_jitter),
                math.radians(c.direction_jitter_deg),
                math.radians(c.max_turn_deg),
                float(c.out_of_range_share),
                float(c.turn_share),
                *c.hold_decisions,
            ],  # fmt: skip
            outputs=[
                f(self.direction, dtype=wp.vec2),
                f(self.speed),
                f(self.countdown, dtype=wp.int64),
                f(self.steps_since_change, dtype=wp.int64),
            ],
            device=wp.device_from_torch(dev),
        )

    def on_decision(self, database: torch.Tensor | None = None, heading: torch.Tensor | None = None) -> None:
        """Called at every retriever decision, before the retriever observes: counts down and
        redraws expired commands (arguments as :meth:`resample`)."""
        self.countdown -= 1
        self.resample(self.countdown <= 0, database, heading)

    def tick(self) -> None:
        """Called once per control step."""
        self.steps_since_change += 1

    def hold(self, direction: torch.Tensor, speed: torch.Tensor) -> None:
        """Set commands explicitly (evaluation, play): ``direction`` (N, 2) world, normalised
        here; ``speed`` (N,) [m/s]. No random draws happen afterwards."""
        d = direction.to(self.direction)
        norm = d.norm(dim=1, keepdim=True)
        if not bool(torch.all(norm > 1e-6)) or not bool(torch.all(torch.isfinite(speed))) or bool(torch.any(speed < 0)):
            raise RaconError("commands need a non-zero direction and a finite speed >= 0 for every character")
        d = d / norm
        s = speed.to(self.speed)
        changed = (d - self.direction).abs().amax(dim=1).gt(1e-6) | (s - self.speed).abs().gt(1e-6)
        self.held = True
        self.direction.copy_(d)
        self.speed.copy_(s)
        self.steps_since_change.masked_fill_(changed, 0)

    def state_dict(self) -> dict:
        return {"direction": self.direction.clone(), "speed": self.speed.clone(), "countdown": self.countdown.clone(),
                "steps_since_change": self.steps_since_change.clone(), "held": self.held}  # fmt: skip

    def check_state_dict(self, state, what: str = "commands") -> None:
        """``ValueError`` naming the key unless ``state`` (of a file) fits: every tensor in this
        state's shape and dtype, the counters >= 0, ``held`` a bool."""
        names = ("direction", "speed", "countdown", "steps_since_change")
        check_tensors_state({name: getattr(self, name) for name in names}, state, what)
        for name in ("countdown", "steps_since_change"):
            i = first_out_of_range(state[name], 0, None)
            if i is not None:
                raise RaconError(
                    f"key '{what}.{name}': environment {i} holds {int(state[name][i])}, a count of steps must be >= 0"
                )
        if not isinstance(state.get("held"), bool):
            raise RaconError(f"key '{what}.held' must be True or False, got {state.get('held')!r:.40}")

    def load_state_dict(self, state: dict) -> None:
        self.check_state_dict(state)
        for name in ("direction", "speed", "countdown", "steps_since_change"):
            getattr(self, name).copy_(state[name])
        self.held = state["held"]

    def seconds_since_change(self) -> torch.Tensor:
        """(N,) time since the command last changed [s]."""
        return self.steps_since_change.float() / CONTROL_HZ
