"""The motion table: the frames of every loaded database back to back on one device.

One upload serves retrieval (Warp arrays in :class:`~racon_warp.retrieval.RetrievalEnv`),
reference-state resets and the discriminator's demonstrations: :class:`FrameTable` holds zero-copy
torch views of the retrieval table's arrays (``RetrievalEnv.table``), or, for standalone use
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
    return {n: torch.as_tensor(np.ascontiguousarray(getattr(db, n)), dtype=torch.float32, device=dev) for n in FRAME_FIELDS}


def clip_velocities(databases, device) -> torch.Tensor:
    """``MotionDatabase.clip_velocity`` of ``databases`` back to back, float32 (num_clips, 2) [m/s]
    on ``device`` (a torch device)."""
    return torch.as_tensor(np.concatenate([db.clip_velocity for db in databases]), dtype=torch.float32, device=device)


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
    clip_velocity: torch.Tensor
    """Clip-mean horizontal velocity [m/s] in the heading frame of each clip's first frame,
    float32 (num_clips, 2) (``MotionDatabase.clip_velocity``; what commands imitate)."""

    @classmethod
    def build(cls, databases, device) -> FrameTable:
        """A table of copies of ``databases`` (standalone use; environments use ``RetrievalEnv.table``)."""
        dbs = list(databases)
        parts = [database_frames(db, device) for db in dbs]
        frames = {k: torch.cat([p[k] for p in parts]) for k in FRAME_FIELDS}
        frame_offsets = np.cumsum([0] + [db.num_frames for db in dbs[:-1]])
        counts = np.array([db.num_clips for db in dbs])
        dev = frames["dofs"].device
        return cls(
            frames=frames,
            clip_start=torch.as_tensor(np.concatenate([db.clip_start + o for db, o in zip(dbs, frame_offsets)]), dtype=torch.long, device=dev),
            db_clip_offset=torch.as_tensor(np.cumsum(np.concatenate([[0], counts[:-1]])), dtype=torch.long, device=dev),
            db_clip_count=torch.as_tensor(counts, dtype=torch.long, device=dev),
            clip_velocity=clip_velocities(dbs, dev),
        )

    def at(self, frame: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every field at global frame indices (B,)."""
        return {k: v[frame] for k, v in self.frames.items()}

    def random_clips(self, database: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """(B,) clip index within its database, uniform, for database indices ``database`` (B,)."""
        count = self.db_clip_count[database]
        u = torch.rand(database.shape, device=count.device, generator=generator)
        return (u * count).long().clamp_max(count - 1)
