"""Gamepad-style locomotion commands: a direction on the ground plane and a speed.

Commands are resampled per environment at random intervals, counted in retriever decisions so
that a new goal always meets a retrieval event (``CommandConfig.interval_decisions``). All state
lives in device tensors; resampling draws from a seeded generator with no host sync.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass(frozen=True, kw_only=True)
class CommandConfig:
    speed_range: tuple[float, float] = (0.0, 3.5)
    """Commanded speed range [m/s]; the training databases' clip speed range by default."""
    interval_decisions: tuple[int, int] = (1, 6)
    """A new command every k retriever decisions, k uniform in this range (inclusive)."""
    stand_probability: float = 0.05
    """Probability that a new command is "stand still" (speed 0)."""

    def __post_init__(self):
        lo, hi = self.speed_range
        if not 0 <= lo <= hi:
            raise ValueError(f"CommandConfig.speed_range must satisfy 0 <= low <= high, got {self.speed_range}")
        a, b = self.interval_decisions
        if not 1 <= a <= b:
            raise ValueError(f"CommandConfig.interval_decisions must satisfy 1 <= low <= high, got {self.interval_decisions}")


class Commands:
    """Per-environment command state: ``direction`` (N, 2) unit, world; ``speed`` (N,) [m/s]."""

    def __init__(self, num_envs: int, config: CommandConfig, device, seed: int = 0):
        self.config = config
        self.direction = torch.zeros(num_envs, 2, device=device)
        self.direction[:, 0] = 1.0
        self.speed = torch.zeros(num_envs, device=device)
        self.countdown = torch.zeros(num_envs, dtype=torch.long, device=device)
        self.changed = torch.zeros(num_envs, dtype=torch.int32, device=device)
        self.generator = torch.Generator(device=device).manual_seed(seed)

    def resample(self, mask: torch.Tensor) -> None:
        """Draw new commands where ``mask`` (N,) bool is set."""
        n = self.speed.shape[0]
        g, dev = self.generator, self.speed.device
        lo, hi = self.config.speed_range
        angle = torch.rand(n, generator=g, device=dev) * (2 * math.pi)
        speed = lo + (hi - lo) * torch.rand(n, generator=g, device=dev)
        speed = torch.where(torch.rand(n, generator=g, device=dev) < self.config.stand_probability, torch.zeros_like(speed), speed)
        a, b = self.config.interval_decisions
        count = torch.randint(a, b + 1, (n,), generator=g, device=dev)
        self.direction = torch.where(mask[:, None], torch.stack([torch.cos(angle), torch.sin(angle)], 1), self.direction)
        self.speed = torch.where(mask, speed, self.speed)
        self.countdown = torch.where(mask, count, self.countdown)
        self.changed = mask.to(torch.int32)

    def on_decision(self) -> None:
        """Called at every retriever decision: counts down and resamples expired commands."""
        self.countdown -= 1
        self.resample(self.countdown <= 0)

    def heading_frame(self, root_rot: torch.Tensor) -> torch.Tensor:
        """Goal features (N, 3): command direction in the heading frame and speed [m/s]."""
        x, y, z, w = root_rot.unbind(-1)
        yaw = torch.atan2(2 * (x * y + z * w), 1 - 2 * (y * y + z * z))
        c, s = torch.cos(yaw), torch.sin(yaw)
        dx, dy = self.direction[:, 0], self.direction[:, 1]
        return torch.stack([c * dx + s * dy, -s * dx + c * dy, self.speed], dim=1)
