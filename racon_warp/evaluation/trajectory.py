"""Recorded evaluation rollouts: the arrays every metric reads, and the one-episode protocol.

A :class:`Trajectory` holds T control steps (30 Hz) of N characters, torch tensors on any device,
time first. Each entry is the *pre-reset* state after that step's physics (the state that ended
an episode is the episode's last entry).

The evaluation protocol is **one episode per character**: character i is scored on the steps from
the start of the recording up to and including its first ``done`` (fall or time-out), or up to
the end of the recording (the horizon H = T). Steps after that first episode are ignored by every
metric (:func:`first_episode_mask`), so a hand-made trajectory that falls at step 50 of 100 scores
an episode of 50 steps, whatever the recording holds afterwards.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from ..sim.commands import CONTROL_HZ


@dataclass(kw_only=True)
class Trajectory:
    """T recorded control steps of N characters (torch, one device, time first)."""

    command_direction: torch.Tensor
    """Commanded direction, unit, world frame, float (T, N, 2)."""
    command_speed: torch.Tensor
    """Commanded speed [m/s], float (T, N)."""
    root_pos: torch.Tensor
    """Pelvis position [m], world frame, float (T, N, 3)."""
    root_rot: torch.Tensor
    """Pelvis orientation, xyzw, float (T, N, 4)."""
    root_lin_vel: torch.Tensor
    """Pelvis linear velocity [m/s], world frame, float (T, N, 3)."""
    key_body_pos: torch.Tensor
    """Key-body positions (hands, feet, head: ``character.KEY_BODIES``) [m], world, float (T, N, 5, 3)."""
    dones: torch.Tensor
    """Episode ended at this step (fall or time-out), bool (T, N)."""
    terminated: torch.Tensor
    """Episode ended in a fall at this step, bool (T, N); implies ``dones``."""
    ref_root_lin_vel: torch.Tensor | None = None
    """Root velocity of the retrieved reference s_retr(t+1) [m/s], world, float (T, N, 3); None
    for policies without retrieval (AMP)."""
    database: torch.Tensor | None = None
    """Database index the reference came from, long (T, N); None when not recorded."""
    fps: float = CONTROL_HZ
    """Recording rate [Hz]."""

    def __post_init__(self):
        if self.command_direction.dim() != 3 or self.command_direction.shape[-1] != 2:
            raise ValueError(f"Trajectory.command_direction must have shape (T, N, 2), got {tuple(self.command_direction.shape)}")
        t, n = self.command_direction.shape[:2]
        expected = {
            "command_speed": (t, n), "root_pos": (t, n, 3), "root_rot": (t, n, 4), "root_lin_vel": (t, n, 3),
            "key_body_pos": (t, n, 5, 3), "dones": (t, n), "terminated": (t, n), "ref_root_lin_vel": (t, n, 3),
            "database": (t, n),
        }  # fmt: skip
        for name, shape in expected.items():
            value = getattr(self, name)
            if value is not None and tuple(value.shape) != shape:
                raise ValueError(f"Trajectory.{name} must have shape {shape} (T={t}, N={n}), got {tuple(value.shape)}")
        if self.dones.dtype != torch.bool or self.terminated.dtype != torch.bool:
            raise TypeError(f"Trajectory.dones and .terminated must be bool tensors, got {self.dones.dtype} and {self.terminated.dtype}")
        if self.fps <= 0:
            raise ValueError(f"Trajectory.fps must be > 0, got {self.fps}")

    @property
    def num_steps(self) -> int:
        return self.command_direction.shape[0]

    @property
    def num_envs(self) -> int:
        return self.command_direction.shape[1]

    def select(self, envs: torch.Tensor) -> Trajectory:
        """The trajectory of a subset of characters; ``envs`` is a long index or bool mask (N,)."""
        kwargs = {}
        for f in fields(self):
            v = getattr(self, f.name)
            kwargs[f.name] = v[:, envs] if isinstance(v, torch.Tensor) else v
        return Trajectory(**kwargs)

    @classmethod
    def allocate(cls, num_steps: int, num_envs: int, device, with_reference: bool = True, fps: float = CONTROL_HZ) -> Trajectory:
        """Zeroed buffers to be filled step by step (see :meth:`write`)."""
        z = lambda *shape, dtype=torch.float32: torch.zeros(num_steps, num_envs, *shape, dtype=dtype, device=device)  # noqa: E731
        return cls(
            command_direction=z(2), command_speed=z(), root_pos=z(3), root_rot=z(4), root_lin_vel=z(3),
            key_body_pos=z(5, 3), dones=z(dtype=torch.bool), terminated=z(dtype=torch.bool),
            ref_root_lin_vel=z(3) if with_reference else None, database=z(dtype=torch.long), fps=fps,
        )  # fmt: skip

    def write(self, step: int, **values: torch.Tensor) -> None:
        """Copy per-step tensors (N, ...) into row ``step``, on the device (no host sync)."""
        for name, value in values.items():
            target = getattr(self, name)
            if target is None:
                continue
            target[step].copy_(value)


def first_episode_mask(dones: torch.Tensor) -> torch.Tensor:
    """Steps that belong to each character's first episode, bool (T, N): every step up to and
    including the first ``done`` (all steps where there is none). ``dones`` bool (T, N)."""
    ended_before = torch.cumsum(dones.long(), dim=0) - dones.long()
    return ended_before == 0


def first_episode_length(dones: torch.Tensor) -> torch.Tensor:
    """Length [steps] of each character's first episode, long (N,); T where it never ended."""
    return first_episode_mask(dones).sum(dim=0)


def first_episode_fell(dones: torch.Tensor, terminated: torch.Tensor) -> torch.Tensor:
    """Whether each character's first episode ended in a fall, bool (N,)."""
    return (terminated & first_episode_mask(dones)).any(dim=0)
