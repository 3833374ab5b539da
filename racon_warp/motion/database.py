"""Motion databases: 0.5 s clips with retrieval keys K and values V, saved as one versioned file.

A :class:`MotionDatabase` holds every frame of its motions (resampled to 30 fps) and a clip
table: clip k covers frames ``clip_start[k] ... clip_start[k] + clip_frames`` (the extra frame is
the look-ahead s~(t+2) needs). Keys are :func:`~racon_warp.motion.features.retrieval_features`
of each clip's first frame with the clip's mean velocity.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch

from ..character import KEY_BODIES, Skeleton, load_skeleton
from .features import FEATURE_NAMES, retrieval_features
from .motion import Motion, MotionError

SCHEMA_VERSION = 1
DATABASE_FPS = 30.0
CLIP_FRAMES = 15
"""Frames per clip: 0.5 s at 30 fps."""
CONTACT_RULES = ("feet", "hands")
"""Ground-contact rules of a database: which bodies may touch the ground (see ``contacts``)."""


def skeleton_fingerprint(skeleton: Skeleton) -> str:
    h = hashlib.sha256()
    h.update("|".join(skeleton.body_names + skeleton.dof_names).encode())
    h.update(skeleton.parents.tobytes())
    h.update(np.round(skeleton.offsets, 4).astype(np.float32).tobytes())
    h.update(np.round(skeleton.dof_axis, 4).astype(np.float32).tobytes())
    return h.hexdigest()[:16]


@dataclass(eq=False)
class MotionDatabase:
    """Frames, clips, keys and provenance of one database (numpy arrays, float32)."""

    name: str
    fps: float
    clip_frames: int
    # frames (F = total frames of all motions)
    root_pos: np.ndarray  # (F, 3) [m], world
    root_rot: np.ndarray  # (F, 4) xyzw
    dofs: np.ndarray  # (F, 28) [rad]
    root_lin_vel: np.ndarray  # (F, 3) [m/s], world
    root_ang_vel: np.ndarray  # (F, 3) [rad/s], world
    dof_vel: np.ndarray  # (F, 28) [rad/s]
    body_pos: np.ndarray  # (F, 15, 3) [m], world
    body_rot: np.ndarray  # (F, 15, 4) xyzw
    frame_motion: np.ndarray  # (F,) int32 motion index of each frame
    # clips (M)
    clip_start: np.ndarray  # (M,) int32 first frame
    keys: np.ndarray  # (M, D) raw retrieval features
    # motions
    motion_sources: np.ndarray  # (num_motions,) str file
    motion_labels: np.ndarray  # (num_motions,) str label
    feature_names: tuple[str, ...] = FEATURE_NAMES
    skeleton: str = ""
    contacts: str = "feet"
    """Which bodies may touch the ground without ending an episode: ``feet``, or ``hands`` (feet
    and hands, e.g. cartwheels). A property of the motions, applied per environment."""

    def __post_init__(self):
        if self.contacts not in CONTACT_RULES:
            raise MotionError(f"database {self.name!r}: contacts must be one of {', '.join(CONTACT_RULES)}, got {self.contacts!r}")

    @property
    def num_clips(self) -> int:
        return len(self.clip_start)

    @property
    def num_frames(self) -> int:
        return len(self.dofs)

    @property
    def key_dim(self) -> int:
        return self.keys.shape[1]

    @property
    def clip_motion(self) -> np.ndarray:
        return self.frame_motion[self.clip_start]

    @property
    def clip_labels(self) -> np.ndarray:
        return self.motion_labels[self.clip_motion]

    @property
    def key_mean(self) -> np.ndarray:
        return self.keys.mean(axis=0)

    @property
    def key_std(self) -> np.ndarray:
        """Per-feature standard deviation of the keys, floored at 1e-3 for normalisation."""
        return np.maximum(self.keys.std(axis=0), 1e-3)

    def summary(self) -> dict:
        speed = np.linalg.norm(self.keys[:, 3:5], axis=1)
        labels, counts = np.unique(self.clip_labels, return_counts=True)
        return {
            "name": self.name,
            "clips": self.num_clips,
            "frames": self.num_frames,
            "duration_s": self.num_frames / self.fps,
            "motions": len(self.motion_sources),
            "fps": self.fps,
            "clip_frames": self.clip_frames,
            "key_dim": self.key_dim,
            "speed_range_m_s": [float(speed.min()), float(speed.max())],
            "labels": {str(k): int(v) for k, v in zip(labels, counts)},
            "schema_version": SCHEMA_VERSION,
            "skeleton": self.skeleton,
            "contacts": self.contacts,
        }

    # -- building -------------------------------------------------------------------------
    @classmethod
    def build(cls, name: str, motions: list[Motion], *, stride: int = 1, clip_frames: int = CLIP_FRAMES, contacts: str = "feet") -> MotionDatabase:
        """Cut ``motions`` (any fps; resampled to 30) into clips every ``stride`` frames;
        ``contacts`` is the database's ground-contact rule (:data:`CONTACT_RULES`)."""
        if stride <= 0:
            raise ValueError(f"stride must be > 0, got {stride}")
        if not motions:
            raise ValueError(f"database {name!r}: no motions given")
        skel = load_skeleton()
        key_ids = skel.body_indices(KEY_BODIES)
        parts: dict[str, list] = {k: [] for k in ("root_pos", "root_rot", "dofs", "root_lin_vel", "root_ang_vel", "dof_vel", "body_pos", "body_rot", "frame_motion")}
        clip_start, keys = [], []
        offset = 0
        for i, m in enumerate(motions):
            m = m.resampled(DATABASE_FPS)
            n = m.num_frames
            starts = np.arange(0, n - clip_frames, stride)  # the last frame is look-ahead only
            if len(starts) == 0:
                raise MotionError(f"{m.source}: {n} frames at 30 fps is shorter than one clip ({clip_frames + 1} frames)")
            arrays = dict(
                root_pos=m.root_pos, root_rot=m.root_rot, dofs=m.dofs, root_lin_vel=m.root_lin_vel,
                root_ang_vel=m.root_ang_vel, dof_vel=m.dof_vel, body_pos=m.body_pos, body_rot=m.body_rot,
                frame_motion=np.full(n, i),
            )  # fmt: skip
            for k, v in arrays.items():
                parts[k].append(v)
            mean_vel = np.stack([m.root_lin_vel[s : s + clip_frames].mean(axis=0) for s in starts])
            t = lambda x: torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float64)  # noqa: E731
            keys.append(
                retrieval_features(
                    t(m.root_pos[starts]), t(m.root_rot[starts]), t(m.root_lin_vel[starts]),
                    t(m.root_ang_vel[starts]), t(m.body_pos[starts][:, key_ids]), t(mean_vel),
                ).numpy()
            )  # fmt: skip
            clip_start.append(starts + offset)
            offset += n
        cat = {k: np.concatenate(v).astype(np.int32 if k == "frame_motion" else np.float32) for k, v in parts.items()}
        return cls(
            name=name,
            fps=DATABASE_FPS,
            clip_frames=clip_frames,
            clip_start=np.concatenate(clip_start).astype(np.int32),
            keys=np.concatenate(keys).astype(np.float32),
            motion_sources=np.array([m.source for m in motions]),
            motion_labels=np.array([m.label for m in motions]),
            skeleton=skeleton_fingerprint(skel),
            contacts=contacts,
            **cat,
        )

    # -- files ----------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write atomically (temporary file, then rename): no partial file on failure."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {f.name: getattr(self, f.name) for f in fields(self)}
        arrays["feature_names"] = np.array(self.feature_names)
        arrays["schema_version"] = np.array(SCHEMA_VERSION)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, **arrays)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    @classmethod
    def load(cls, path: str | Path) -> MotionDatabase:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"motion database not found: {path}")
        try:
            z = np.load(path, allow_pickle=False)
        except Exception as e:
            raise MotionError(f"{path}: not a motion database (.npz): {e}") from None
        with z:
            version = int(z["schema_version"]) if "schema_version" in z.files else -1
            if version != SCHEMA_VERSION:
                raise MotionError(f"{path}: database schema version {version}, this racon_warp reads {SCHEMA_VERSION}; rebuild it with `racon db build`")
            skel = skeleton_fingerprint(load_skeleton())
            if str(z["skeleton"]) != skel:
                raise MotionError(f"{path}: built for another skeleton ({z['skeleton']}), ours is {skel}; rebuild it with `racon db build`")
            names = tuple(str(n) for n in z["feature_names"])
            if names != FEATURE_NAMES:
                raise MotionError(
                    f"{path}: feature layout {list(names)} differs from this version's {list(FEATURE_NAMES)}; rebuild it"
                )
            kwargs = {}
            for f in fields(cls):
                if f.name == "contacts" and "contacts" not in z.files:
                    kwargs["contacts"] = "feet"  # written before contact rules were stored
                    continue
                v = z[f.name]
                if f.name in ("name", "skeleton", "contacts"):
                    v = str(v)
                elif f.name in ("fps",):
                    v = float(v)
                elif f.name == "clip_frames":
                    v = int(v)
                elif f.name == "feature_names":
                    v = names
                kwargs[f.name] = v
        return cls(**kwargs)
