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


@dataclass
class FrameTable:
    """Frames of several databases back to back, on one device.

    ``frames[field]`` (num_frames, ...) float32 (root_pos (F, 3) [m] world, root_rot (F, 4) xyzw,
    velocities [m/s], [rad/s], dofs (F, 28) [rad], body_pos (F, 15, 3) [m]); ``clip_start``
    (num_clips,) long, global first frame of every clip; database d owns clips
    ``[db_clip_offset[d], db_clip_offset[d] + db_clip_count[d])``.
    """

    frames: dict[str, torch.Tensor]
    clip_start: torch.Tensor
    db_clip_offset: torch.Tensor
    db_clip_count: torch.Tensor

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
        )

    def at(self, frame: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every field at global frame indices (B,)."""
        return {k: v[frame] for k, v in self.frames.items()}

    def random_clips(self, database: torch.Tensor, uniform: torch.Tensor) -> torch.Tensor:
        """(B,) clip index within its database, uniform, for database indices ``database`` (B,)
        from draws ``uniform`` (B,) in [0, 1)."""
        count = self.db_clip_count[database]
        return (uniform * count).long().clamp_max(count - 1)
