"""Motion databases: 0.5 s clips with retrieval keys K and values V, saved as one versioned file.

A :class:`MotionDatabase` holds every frame of its motions (resampled to 30 fps) and a clip
table: clip k covers frames ``clip_start[k] ... clip_start[k] + clip_frames`` (the extra frame is
the look-ahead s~(t+2) needs). Keys are :func:`~racon_warp.motion.features.retrieval_features`
of each clip's first frame with the clip's mean velocity.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch

from ..character import KEY_BODIES, load_skeleton, skeleton_fingerprint
from ..constants import CONTROL_HZ, DATABASE_SCHEMA_VERSION
from ..errors import RaconError
from ..fileio.files import atomic_write, read_npy, read_npz
from ..limits import reading
from ..options import ContactRule, choices
from .features import FEATURE_NAMES, retrieval_features
from .motion import Motion, MotionError, check_unit_quaternions

SCHEMA_VERSION = DATABASE_SCHEMA_VERSION
DATABASE_FPS = CONTROL_HZ
CLIP_FRAMES = 15
"""Frames per clip: 0.5 s at 30 fps."""
CONTACT_RULES = choices(ContactRule)
MAX_DATABASE_FRAMES = 20_000_000
"""Most frames a database may hold over all its motions (185 hours at 30 fps, several times
AMASS; a database frame takes about 700 bytes, so 14 GB): a build beyond it is refused, naming
the motion that crossed it, before that motion's arrays are added. Below it, a build is also
checked against the machine's memory as its motions load (:data:`BUILD_BYTES_PER_FRAME`)."""
BUILD_BYTES_PER_FRAME = 2 * 700
"""Memory a database build takes per frame at 30 fps beyond its loaded motions [bytes]: the
database's own arrays (about 700 bytes a frame) and the copy concatenating them."""
"""Ground-contact rules of a database: which bodies may touch the ground (see ``contacts``)."""
MAX_ABS_VALUE = 1e6
"""Largest magnitude a key or frame value may have; beyond it a file is corrupt, not motion."""
KEY_STD_FLOOR = 1e-3
"""Floor of the per-feature key standard deviation used for normalisation (a feature that is
constant over the database, such as a height on flat ground, would otherwise divide by 0)."""

# field -> (dtype it is stored as, shape after the leading count; "F" frames, "M" clips, "N" motions)
_ARRAYS = {
    "root_pos": (np.float32, "F", (3,)),
    "root_rot": (np.float32, "F", (4,)),
    "dofs": (np.float32, "F", ("dofs",)),
    "root_lin_vel": (np.float32, "F", (3,)),
    "root_ang_vel": (np.float32, "F", (3,)),
    "dof_vel": (np.float32, "F", ("dofs",)),
    "body_pos": (np.float32, "F", ("bodies", 3)),
    "body_rot": (np.float32, "F", ("bodies", 4)),
    "frame_motion": (np.int32, "F", ()),
    "clip_start": (np.int32, "M", ()),
    "keys": (np.float32, "M", (len(FEATURE_NAMES),)),
    "motion_sources": (np.str_, "N", ()),
    "motion_labels": (np.str_, "N", ()),
}


DATABASE_MARK = "racon_warp motion database"
"""The value of the member ``racon_warp_database`` that every database racon writes holds, and
no other file: what :func:`is_database_file` recognises (member names such as ``keys`` are
common to many ``.npz`` files, so they prove nothing)."""


def is_database_file(path: str | Path) -> bool:
    """Whether ``path`` is a motion database racon wrote (its member ``racon_warp_database``
    holds :data:`DATABASE_MARK`), so that ``racon db build --out`` may replace it without
    ``--overwrite``. A database written before the mark existed is not recognised: it still
    loads, and is replaced only with ``--overwrite``."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as z:
            info = z.getinfo("racon_warp_database.npy")
            if info.file_size > 4096:
                return False
            with z.open(info) as f:
                mark = read_npy(f, info.file_size, str(path))
    except (OSError, KeyError, zipfile.BadZipFile, RaconError, zlib.error, EOFError):
        return False
    return mark.shape == () and mark.dtype.kind == "U" and str(mark) == DATABASE_MARK


def _check_values(name: str, v: np.ndarray, where: str) -> None:
    """The values of array field ``name`` (of :data:`_ARRAYS`): finite and of sane magnitude,
    rotations unit quaternions. Checked on every build and load, on a file as each field is
    read (before its larger fields are inflated), and again by :meth:`MotionDatabase.validate`."""
    if (
        name not in _ARRAYS or v.dtype.kind != "f" or v.ndim == 0
    ):  # a scalar where an array belongs: the shape checks name it
        return
    with np.errstate(
        over="ignore"
    ):  # a float16 field (refused by dtype later) cannot hold the bound, and never exceeds it
        bad = ~(np.abs(v) <= MAX_ABS_VALUE)  # NaN and inf count as bad
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        what = {"F": "frame", "M": "clip", "N": "motion"}[_ARRAYS[name][1]]
        raise MotionError(
            f"{where}: field {name!r}, {what} {index[0]}: value {v[index]} is not finite or beyond {MAX_ABS_VALUE:g}"
        )
    if name in ("root_rot", "body_rot") and v.ndim >= 1 and v.shape[-1] == 4:
        check_unit_quaternions(v, where, repr(name))


@dataclass(eq=False)
class MotionDatabase:
    """Frames, clips, keys and provenance of one database (numpy arrays, float32 unless said).

    F is the total number of frames of all motions (back to back), M the number of clips, D the
    key dimension (``len(feature_names)``). Positions and velocities are in the world frame of
    the motion capture (z up); quaternions are xyzw; bodies and hinges in skeleton order.
    """

    name: str
    """Database name (``locomotion``, or a plug-in's file stem)."""
    fps: float
    """Frame rate [Hz], always :data:`DATABASE_FPS` (the control rate)."""
    clip_frames: int
    """Frames per clip (:data:`CLIP_FRAMES`); clip k also reads the look-ahead frame after them."""
    root_pos: np.ndarray
    """Pelvis origin [m], world frame, float32 (F, 3)."""
    root_rot: np.ndarray
    """Pelvis orientation, xyzw, world frame, float32 (F, 4)."""
    dofs: np.ndarray
    """Hinge angles [rad], skeleton order, float32 (F, 28)."""
    root_lin_vel: np.ndarray
    """Pelvis origin linear velocity [m/s], world frame, float32 (F, 3) (central differences)."""
    root_ang_vel: np.ndarray
    """Pelvis angular velocity [rad/s], world frame, float32 (F, 3)."""
    dof_vel: np.ndarray
    """Hinge velocities [rad/s], float32 (F, 28)."""
    body_pos: np.ndarray
    """Body origins [m], world frame, float32 (F, 15, 3) (forward kinematics)."""
    body_rot: np.ndarray
    """Body orientations, xyzw, world frame, float32 (F, 15, 4)."""
    frame_motion: np.ndarray
    """Index of the motion (into :attr:`motion_sources`) each frame comes from, int32 (F,)."""
    clip_start: np.ndarray
    """First frame of each clip (into the F frames), int32 (M,); clip k covers
    ``clip_start[k] .. clip_start[k] + clip_frames`` inside one motion."""
    keys: np.ndarray
    """Raw (not normalised) retrieval features of each clip, float32 (M, D), in the layout of
    :data:`~racon_warp.motion.features.FEATURE_NAMES` (units and frames there), from each clip's
    first frame and its mean velocity."""
    motion_sources: np.ndarray
    """File each motion came from, str (num_motions,)."""
    motion_labels: np.ndarray
    """Label of each motion (``walk``, ``cartwheel``, ...), str (num_motions,)."""
    feature_names: tuple[str, ...] = FEATURE_NAMES
    """Names of the D key columns (checked against this version's on load)."""
    skeleton: str = ""
    """Fingerprint of the skeleton the database was built for (``skeleton_fingerprint``)."""
    contacts: str = "feet"
    """Which bodies may touch the ground without ending an episode: ``feet``, or ``hands`` (feet
    and hands, e.g. cartwheels). A property of the motions, applied per environment."""

    @property
    def num_clips(self) -> int:
        """M, the number of clips."""
        return len(self.clip_start)

    @property
    def num_frames(self) -> int:
        """F, the number of frames."""
        return len(self.dofs)

    @property
    def clip_velocity(self) -> np.ndarray:
        """Clip-mean horizontal pelvis velocity [m/s] in the heading frame of the clip's first
        frame, float32 (M, 2): the keys' ``mean_vel_x``, ``mean_vel_y`` columns."""
        i = FEATURE_NAMES.index("mean_vel_x")
        return self.keys[:, i : i + 2]

    @property
    def key_dim(self) -> int:
        """D, the number of key features."""
        return self.keys.shape[1]

    @property
    def clip_motion(self) -> np.ndarray:
        """Index of the motion each clip comes from, int32 (M,)."""
        return self.frame_motion[self.clip_start]

    @property
    def clip_labels(self) -> np.ndarray:
        """Label of each clip (its motion's), str (M,)."""
        return self.motion_labels[self.clip_motion]

    @property
    def key_mean(self) -> np.ndarray:
        """Per-feature mean of the keys, float64 (D,)."""
        return self.keys.mean(axis=0, dtype=np.float64)

    @property
    def key_std(self) -> np.ndarray:
        """Per-feature standard deviation of the keys, float64 (D,), floored at
        :data:`KEY_STD_FLOOR` so that constant features normalise to 0 instead of NaN."""
        return np.maximum(self.keys.std(axis=0, dtype=np.float64), KEY_STD_FLOOR)

    def validate(self, where: str) -> None:
        """Raise :class:`MotionError` naming ``where`` and the field if the database is not
        consistent: shapes and dtypes, finite values of sane magnitude, clips inside one motion,
        indices in range. Run on every build and every load, before anything reaches a device."""
        skel = load_skeleton()
        dims = {"dofs": skel.num_dofs, "bodies": skel.num_bodies}
        count = lambda v: len(v) if isinstance(v, np.ndarray) and v.ndim >= 1 else -1  # noqa: E731  (-1 never matches a shape)
        counts = {"F": count(self.dofs), "M": count(self.clip_start), "N": count(self.motion_sources)}
        for name, (dtype, lead, rest) in _ARRAYS.items():
            v = getattr(self, name)
            shape = (counts[lead], *(dims.get(d, d) for d in rest))
            if not isinstance(v, np.ndarray) or v.shape != shape or v.dtype.type is not dtype:
                got = f"{v.dtype} {v.shape}" if isinstance(v, np.ndarray) else type(v).__name__
                want = f"{np.dtype(dtype).name} ({', '.join(map(str, (lead, *rest)))})"
                raise MotionError(
                    f"{where}: field {name!r} must be {want} with F={counts['F']}, M={counts['M']}, N={counts['N']}; got {got}"
                )
            _check_values(name, v, where)
        if self.contacts not in CONTACT_RULES:
            raise MotionError(
                f"{where}: field 'contacts' must be one of {', '.join(CONTACT_RULES)}, got {self.contacts!r}"
            )
        if counts["M"] == 0 or counts["N"] == 0:
            raise MotionError(f"{where}: holds no clips (field 'keys' is empty)")
        if self.fps != DATABASE_FPS:
            raise MotionError(f"{where}: field 'fps' must be {DATABASE_FPS:g}, got {self.fps}")
        if not 1 <= self.clip_frames < self.num_frames:
            raise MotionError(
                f"{where}: field 'clip_frames' must be in [1, {self.num_frames - 1}], got {self.clip_frames}"
            )
        if not ((self.frame_motion >= 0) & (self.frame_motion < counts["N"])).all():
            raise MotionError(f"{where}: field 'frame_motion' holds motion indices outside [0, {counts['N']})")
        last = self.clip_start.astype(np.int64) + self.clip_frames
        out = (self.clip_start < 0) | (last >= self.num_frames)
        if out.any():
            k = int(np.argmax(out))
            raise MotionError(
                f"{where}: field 'clip_start', clip {k}: frames {self.clip_start[k]}..{last[k]} are outside the {self.num_frames} frames"
            )
        split = self.frame_motion[self.clip_start] != self.frame_motion[last]
        if split.any():
            k = int(np.argmax(split))
            raise MotionError(
                f"{where}: field 'clip_start', clip {k}: frames {self.clip_start[k]}..{last[k]} span two motions"
            )

    def summary(self) -> dict:
        speed = np.linalg.norm(self.clip_velocity, axis=1)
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
    def build(
        cls,
        name: str,
        motions: list[Motion],
        *,
        stride: int = 1,
        clip_frames: int = CLIP_FRAMES,
        contacts: str = "feet",
    ) -> MotionDatabase:
        """Cut ``motions`` (any fps; resampled to 30) into clips every ``stride`` frames;
        ``contacts`` is the database's ground-contact rule (:data:`CONTACT_RULES`)."""
        if stride <= 0:
            raise RaconError(f"stride must be > 0, got {stride}")
        if not motions:
            raise RaconError(f"database {name!r}: no motions given")
        skel = load_skeleton()
        key_ids = skel.body_indices(KEY_BODIES)
        parts: dict[str, list] = {
            k: []
            for k in (
                "root_pos",
                "root_rot",
                "dofs",
                "root_lin_vel",
                "root_ang_vel",
                "dof_vel",
                "body_pos",
                "body_rot",
                "frame_motion",
            )
        }
        clip_start, keys = [], []
        offset = 0
        for i, m in enumerate(motions):
            m = m.resampled(DATABASE_FPS)
            n = m.num_frames
            if offset + n > MAX_DATABASE_FRAMES:
                raise MotionError(
                    f"database {name!r}: {m.source} brings it to {offset + n} frames at 30 fps, more than the {MAX_DATABASE_FRAMES} "
                    "accepted (MAX_DATABASE_FRAMES); build several databases instead"
                )  # fmt: skip
            starts = np.arange(0, n - clip_frames, stride)  # the last frame is look-ahead only
            if len(starts) == 0:
                raise MotionError(
                    f"{m.source}: {n} frames at 30 fps is shorter than one clip ({clip_frames + 1} frames)"
                )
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
        db = cls(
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
        db.validate(f"database {name!r}")
        return db

    # -- files ----------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write atomically (temporary file, then rename): no partial file on failure."""
        arrays = {f.name: getattr(self, f.name) for f in fields(self)}
        arrays["feature_names"] = np.array(self.feature_names)
        arrays["schema_version"] = np.array(SCHEMA_VERSION)
        arrays["racon_warp_database"] = np.array(DATABASE_MARK)
        return atomic_write(path, lambda f: np.savez(f, **arrays))

    @classmethod
    def load(cls, path: str | Path) -> MotionDatabase:
        """Read and :meth:`validate` a database file; errors name the file and the field."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"motion database not found: {path}")
        with reading(path):
            z = read_npz(path, "motion database", check=lambda name, v: _check_values(name, v, str(path)))
            return cls._from_arrays(path, z)

    @classmethod
    def _from_arrays(cls, path: Path, z: dict) -> MotionDatabase:

        def field(name: str, kind: str, *, scalar: bool = False) -> np.ndarray:
            if name not in z:
                raise MotionError(f"{path}: field {name!r} is missing (not a racon motion database?)")
            v = z[name]
            if v.dtype.kind not in kind or (scalar and v.shape != ()):
                raise MotionError(
                    f"{path}: field {name!r} must be {'a scalar' if scalar else 'an array'} of kind {kind!r}, got {v.dtype} {v.shape}"
                )
            return v

        version = int(field("schema_version", "iu", scalar=True))
        if version != SCHEMA_VERSION:
            raise MotionError(
                f"{path}: database schema version {version}, this racon_warp reads {SCHEMA_VERSION}; rebuild it with `racon db build`"
            )
        skel = skeleton_fingerprint(load_skeleton())
        theirs = str(field("skeleton", "U", scalar=True))
        if theirs != skel:
            raise MotionError(
                f"{path}: built for another skeleton ({theirs:.40}), ours is {skel}; rebuild it with `racon db build`"
            )
        names = tuple(str(n) for n in field("feature_names", "U").reshape(-1))
        if names != FEATURE_NAMES:
            raise MotionError(
                f"{path}: feature layout {list(names)} differs from this version's {list(FEATURE_NAMES)}; rebuild it"
            )
        kwargs = {
            "name": str(field("name", "U", scalar=True)),
            "fps": float(field("fps", "fiu", scalar=True)),
            "clip_frames": int(field("clip_frames", "iu", scalar=True)),
            "feature_names": names,
            "skeleton": theirs,
            # files written before contact rules were stored follow the default rule
            "contacts": str(field("contacts", "U", scalar=True)) if "contacts" in z else "feet",
        }
        if kwargs["contacts"] not in CONTACT_RULES:
            raise MotionError(
                f"{path}: field 'contacts' must be one of {', '.join(CONTACT_RULES)}, got {kwargs['contacts']!r:.40}"
            )
        for name, (dtype, _, _) in _ARRAYS.items():
            kinds = "U" if dtype is np.str_ else "iu" if dtype is np.int32 else "f"
            v = field(name, kinds)
            if (
                kinds == "iu"
                and v.size
                and not (np.iinfo(np.int32).min <= v.min() and v.max() <= np.iinfo(np.int32).max)
            ):
                raise MotionError(f"{path}: field {name!r} holds values outside the int32 range")
            kwargs[name] = v if kinds == "U" else v.astype(dtype, copy=False)  # no second copy of a database in memory
        db = cls(**kwargs)
        db.validate(str(path))
        return db
