"""A recorded rollout: what the exporters (USD, video) and the play log consume.

All arrays are numpy, world frame (z up, metres), one row per control frame (30 Hz) and one
column per character; quaternions are xyzw (the project's convention).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Rollout:
    """Frames of ``num_envs`` characters and their retrieved references."""

    fps: float
    """Frame rate [Hz] (the control rate, 30)."""
    body_pos: np.ndarray
    """Simulated body origins [m], world, float32 (num_frames, num_envs, num_bodies, 3)."""
    body_rot: np.ndarray
    """Simulated body orientations, xyzw, float32 (num_frames, num_envs, num_bodies, 4)."""
    ref_body_pos: np.ndarray
    """Retrieved reference s_retr(t+1) body origins [m], world, float32 (num_frames, num_envs, num_bodies, 3)."""
    ref_body_rot: np.ndarray
    """Retrieved reference body orientations, xyzw, float32 (num_frames, num_envs, num_bodies, 4)."""
    clip: np.ndarray
    """Global clip id of the reference being followed, int32 (num_frames, num_envs)."""
    database: np.ndarray
    """Index into :attr:`database_names` of the database the character uses, int32 (num_frames, num_envs)."""
    retrieved: np.ndarray
    """Whether a retrieval happened in this frame's step, bool (num_frames, num_envs)."""
    command_direction: np.ndarray
    """Commanded unit direction, world frame, float32 (num_frames, num_envs, 2)."""
    command_speed: np.ndarray
    """Commanded speed [m/s], float32 (num_frames, num_envs)."""
    done: np.ndarray
    """Whether the episode ended (fall or time-out) at this frame, bool (num_frames, num_envs)."""
    database_names: tuple[str, ...]
    """Names of the databases, by index."""
    body_names: tuple[str, ...]
    """Names of the bodies, skeleton order."""

    def __post_init__(self):
        f, n, b = self.body_pos.shape[:3]
        expected = {
            "body_pos": (f, n, b, 3), "body_rot": (f, n, b, 4), "ref_body_pos": (f, n, b, 3), "ref_body_rot": (f, n, b, 4),
            "clip": (f, n), "database": (f, n), "retrieved": (f, n), "command_direction": (f, n, 2),
            "command_speed": (f, n), "done": (f, n),
        }  # fmt: skip
        for name, shape in expected.items():
            got = tuple(getattr(self, name).shape)
            if got != shape:
                raise ValueError(f"Rollout.{name} must have shape {shape}, got {got}")
        if len(self.body_names) != b:
            raise ValueError(f"Rollout.body_names has {len(self.body_names)} names for {b} bodies")
        if f and (self.database.min() < 0 or self.database.max() >= len(self.database_names)):
            raise ValueError(f"Rollout.database indices must lie in [0, {len(self.database_names)}), got {self.database.min()}..{self.database.max()}")
        if self.fps <= 0:
            raise ValueError(f"Rollout.fps must be > 0, got {self.fps}")

    @property
    def num_frames(self) -> int:
        return self.body_pos.shape[0]

    @property
    def num_envs(self) -> int:
        return self.body_pos.shape[1]

    @property
    def num_bodies(self) -> int:
        return self.body_pos.shape[2]

    def database_name(self, frame: int, env: int = 0) -> str:
        return self.database_names[int(self.database[frame, env])]

    @classmethod
    def from_database(cls, db, frames: int, start: int = 0, ghost_offset=(0.0, 1.0, 0.0), database_names: tuple[str, ...] | None = None) -> Rollout:
        """A one-character rollout replaying frames ``start .. start + frames`` of a
        :class:`~racon_warp.motion.database.MotionDatabase`, with the same frames shifted by
        ``ghost_offset`` [m] as the reference. For exporter tests and previews of a database."""
        from ..character import load_skeleton

        if frames <= 0 or start < 0 or start + frames > db.num_frames:
            raise ValueError(f"frames {start}..{start + frames} outside the database's {db.num_frames} frames")
        sl = slice(start, start + frames)
        pos = db.body_pos[sl, None].astype(np.float32)
        rot = db.body_rot[sl, None].astype(np.float32)
        # a retrieval every clip_frames - 1 frames (the play interval), of the clip starting there
        frame = np.arange(start, start + frames)
        retrieved = (frame - start) % (db.clip_frames - 1) == 0
        decision = start + (frame - start) // (db.clip_frames - 1) * (db.clip_frames - 1)
        clip = np.maximum(np.searchsorted(db.clip_start, decision, side="right") - 1, 0)
        vel = db.root_lin_vel[sl, :2]
        speed = np.linalg.norm(vel, axis=1)
        direction = np.where(speed[:, None] > 1e-6, vel / np.maximum(speed[:, None], 1e-6), [1.0, 0.0])
        return cls(
            fps=float(db.fps),
            body_pos=pos,
            body_rot=rot,
            ref_body_pos=pos + np.asarray(ghost_offset, np.float32),
            ref_body_rot=rot.copy(),
            clip=clip.astype(np.int32)[:, None],
            database=np.zeros((frames, 1), np.int32),
            retrieved=retrieved[:, None],
            command_direction=direction.astype(np.float32)[:, None],
            command_speed=speed.astype(np.float32)[:, None],
            done=np.zeros((frames, 1), bool),
            database_names=database_names or (db.name,),
            body_names=load_skeleton().body_names,
        )
