"""The motion table: the frames of every loaded database back to back on one device.

One upload serves retrieval (Warp arrays in :class:`~racon_warp.retrieval.ReferenceClips`),
reference-state resets and the discriminator's demonstrations: :class:`FrameTable` holds zero-copy
torch views of the retrieval table's arrays (``ReferenceClips.table``), or, for standalone use
and tests, copies of databases (:meth:`FrameTable.build`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import warp as wp

FRAME_FIELDS = ("root_pos", "root_rot", "root_lin_vel", "root_ang_vel", "dofs", "dof_vel", "body_pos")
"""The per-frame fields a table holds (named as :class:`~racon_warp.motion.MotionDatabase` fields)."""


def database_frames(db, device) -> dict[str, torch.Tensor]:
    """A motion database's frame arrays as float32 torch tensors on ``device``."""
    dev = wp.device_to_torch(wp.get_device(device))
    return {
        n: torch.as_tensor(np.ascontiguousarray(getattr(db, n)), dtype=torch.float32, device=dev) for n in FRAME_FIELDS
    }


def table_layout(databases) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where each clip and database sits in a table of ``databases`` back to back (int64 host
    arrays): the global first frame of every clip (num_clips,), the first global clip of each
    database and its clip count (num_databases,)."""
    dbs = list(databases)
    counts = np.array([db.num_clips for db in dbs], np.int64)
    frame_offsets = np.concatenate([[0], np.cumsum([db.num_frames for db in dbs])[:-1]]).astype(np.int64)
    clip_start = np.concatenate([db.clip_start + o for db, o in zip(dbs, frame_offsets)]).astype(np.int64)
    return clip_start, np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64), counts


def clip_travel(databases, device) -> tuple[torch.Tensor, torch.Tensor]:
    """Speed [m/s] and direction of travel [rad] (heading frame of the first frame) of every clip
    of ``databases`` back to back, each float32 (num_clips,) on ``device`` (a torch device): the
    polar form of ``MotionDatabase.clip_velocity``, computed on the host once per upload so that
    every device draws the same commands."""
    v = np.concatenate([db.clip_velocity for db in databases])
    return (
        torch.as_tensor(np.linalg.norm(v, axis=1), dtype=torch.float32, device=device),
        torch.as_tensor(np.arctan2(v[:, 1], v[:, 0]), dtype=torch.float32, device=device),
    )


@dataclass
class FrameTable:
    """Frames of several databases back to back, on one device.

    Database d owns the global clips ``[db_clip_offset[d], db_clip_offset[d] + db_clip_count[d])``.
    """

    frames: dict[str, torch.Tensor]
    """Per-frame fields (:data:`FRAME_FIELDS`), float32 (num_frames, ...), as the
    :class:`~racon_warp.motion.MotionDatabase` fields of the same names (world frame, xyzw)."""
    clip_start: torch.Tensor
    """Global first frame of every clip, long (num_clips,)."""
    db_clip_offset: torch.Tensor
    """First global clip of each database, long (num_databases,)."""
    db_clip_count: torch.Tensor
    """Clips of each database, long (num_databases,)."""
    clip_speed: torch.Tensor
    """Clip-mean horizontal speed of every clip [m/s], float32 (num_clips,) (:func:`clip_travel`)."""
    clip_angle: torch.Tensor
    """Direction of the clip-mean horizontal velocity [rad] in the heading frame of the clip's
    first frame, float32 (num_clips,): what training commands imitate (``sim.commands``)."""

    @classmethod
    def build(cls, databases, device) -> FrameTable:
        """A table of copies of ``databases`` (standalone use; environments use ``ReferenceClips.table``)."""
        dbs = list(databases)
        parts = [database_frames(db, device) for db in dbs]
        frames = {k: torch.cat([p[k] for p in parts]) for k in FRAME_FIELDS}
        clip_start, db_clip_offset, counts = table_layout(dbs)
        dev = frames["dofs"].device
        speed, angle = clip_travel(dbs, dev)
        return cls(
            frames=frames,
            clip_start=torch.as_tensor(clip_start, dtype=torch.long, device=dev),
            db_clip_offset=torch.as_tensor(db_clip_offset, dtype=torch.long, device=dev),
            db_clip_count=torch.as_tensor(counts, dtype=torch.long, device=dev),
            clip_speed=speed,
            clip_angle=angle,
        )

    def at(self, frame: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every field at global frame indices (B,)."""
        return {k: v[frame] for k, v in self.frames.items()}

    def random_clips(self, database: torch.Tensor, uniform: torch.Tensor) -> torch.Tensor:
        """(B,) clip index within its database, uniform, for database indices ``database`` (B,)
        from draws ``uniform`` (B,) in [0, 1)."""
        count = self.db_clip_count[database]
        return (uniform * count).long().clamp_max(count - 1)
