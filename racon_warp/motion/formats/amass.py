"""AMASS SMPL-H ``.npz`` motions, retargeted onto our skeleton.

Fields used: ``poses`` (T, 156) axis-angle [rad] of the 52 SMPL-H joints (the first 22 body
joints are read, hands ignored), ``trans`` (T, 3) [m] in AMASS's z-up world, and
``mocap_framerate``. Optional BABEL-style filtering keeps only the segments whose action
categories match (``load_amass_segments``).

No AMASS data is available to this project's developers: the loader is tested on small files
generated in the AMASS layout from real DeepMimic motion capture (``tests/motion/test_formats.py``),
not on AMASS itself. ``betas`` are ignored: rest bone directions come from the SMPL mean shape
(values below, rounded), which sets directions only; our own bone lengths are kept.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ... import quat
from ...character import load_skeleton
from ...fileio.files import read_json, read_npz
from ..motion import MAX_FPS, MAX_MOTION_FRAMES, MIN_FPS, Motion, MotionError, check_frame_count, check_motion
from ..retarget import Z_UP_FROM_Y_UP_FACING_Z, transfer

SMPL_BODY_JOINTS = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle",
    "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar", "right_collar", "head",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
)  # fmt: skip
SMPL_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19)

# our body -> SMPL joint driving it
SMPL_MAP = {
    "pelvis": 0, "torso": 9, "head": 15,
    "right_upper_arm": 17, "right_lower_arm": 19, "right_hand": 21,
    "left_upper_arm": 16, "left_lower_arm": 18, "left_hand": 20,
    "right_thigh": 2, "right_shin": 5, "right_foot": 8,
    "left_thigh": 1, "left_shin": 4, "left_foot": 7,
}  # fmt: skip

# Rest bone direction per our body, SMPL mean shape, SMPL body frame (y up, facing +z, left +x).
SMPL_REST_DIRS = {
    "torso": (0.0, 0.21, -0.03),
    "head": (0.0, 0.21, -0.03),
    "right_upper_arm": (-0.26, -0.01, -0.02), "right_lower_arm": (-0.25, 0.01, 0.0), "right_hand": (-0.25, 0.01, 0.0),
    "left_upper_arm": (0.26, -0.01, -0.02), "left_lower_arm": (0.25, 0.01, 0.0), "left_hand": (0.25, 0.01, 0.0),
    "right_thigh": (-0.01, -0.38, 0.0), "right_shin": (0.0, -0.40, -0.04), "right_foot": (0.02, -0.05, 0.12),
    "left_thigh": (0.01, -0.38, 0.0), "left_shin": (0.0, -0.40, -0.04), "left_foot": (-0.02, -0.05, 0.12),
}  # fmt: skip

SMPL_PELVIS_OFFSET = np.array([0.0, -0.22, 0.03])
"""Pelvis joint relative to the SMPL origin that ``trans`` moves [m], SMPL body frame."""


MAX_AMASS_BYTES = MAX_MOTION_FRAMES * 2048
"""Most bytes an AMASS file's arrays may expand to (1 GiB): :data:`MAX_MOTION_FRAMES` frames of
``poses`` (156 float64), ``trans`` and ``dmpls`` take under 1.4 kB each; budgeted on what the
arrays expand to, so a file that compresses well (zeros, a still pose) is not refused for it."""


def _read(path: Path) -> dict:
    """The arrays of an AMASS ``.npz``, sizes bounded and pickles refused (:func:`racon_warp.fileio.files.read_npz`)."""
    return read_npz(path, "AMASS motion", MAX_AMASS_BYTES, "MAX_AMASS_BYTES")


def _numeric(data: dict, key: str, path: Path, ndim: int) -> np.ndarray:
    if key not in data:
        raise MotionError(f"{path}: field {key!r} is missing (not an AMASS SMPL-H file?)")
    value = data[key]
    if value.dtype.kind not in "fiu" or value.ndim != ndim:
        raise MotionError(
            f"{path}: field {key!r} must be a numeric array of {ndim} dimensions, got {value.dtype} {value.shape}"
        )
    return value.astype(np.float64)


def _framerate(data: dict, path: Path) -> float:
    fps = float(_numeric(data, "mocap_framerate", path, 0))
    if not MIN_FPS <= fps <= MAX_FPS:
        raise MotionError(f"{path}: field 'mocap_framerate' must be in [{MIN_FPS:g}, {MAX_FPS:g}], got {fps}")
    return fps


def smpl_global_rotations(poses: np.ndarray) -> np.ndarray:
    """(T, >=66) axis-angle -> global rotations (T, 22, 4) xyzw of the SMPL body joints."""
    t = len(poses)
    local = quat.from_rotvec(poses[:, : 3 * len(SMPL_BODY_JOINTS)].reshape(t, -1, 3))
    glob = np.zeros_like(local)
    for j, p in enumerate(SMPL_PARENTS):
        glob[:, j] = local[:, j] if p < 0 else quat.mul(glob[:, p], local[:, j])
    return glob


def load_amass(path: str | Path, *, label: str = "", start: int = 0, stop: int | None = None) -> Motion:
    path = Path(path)
    data = _read(path)
    poses = _numeric(data, "poses", path, 2)[start:stop]
    trans = _numeric(data, "trans", path, 2)[start:stop]
    fps = _framerate(data, path)
    t = len(poses)
    check_frame_count(t, str(path))
    if poses.ndim != 2 or poses.shape[1] < 66 or trans.shape != (t, 3):
        raise MotionError(f"{path}: poses must be (T, >=66) and trans (T, 3); got {poses.shape}, {trans.shape}")
    if t == 0:
        raise MotionError(f"{path}: no frames in [{start}, {stop})")
    bad = ~np.isfinite(poses).all(axis=1)
    if bad.any():
        raise MotionError(f"{path}: frame {start + int(np.argmax(bad))}: field poses is not finite")
    glob = smpl_global_rotations(poses)
    skel = load_skeleton()
    c = Z_UP_FROM_Y_UP_FACING_Z
    identity = np.array([0.0, 0.0, 0.0, 1.0])
    root_rot, dofs = transfer(skel, glob, {k: np.array(v) for k, v in SMPL_REST_DIRS.items()}, SMPL_MAP, identity, c)
    root_pos = trans + quat.rotate(glob[:, 0], np.broadcast_to(SMPL_PELVIS_OFFSET, (t, 3)))
    motion = Motion(
        fps=fps,
        root_pos=root_pos,
        root_rot=root_rot,
        dofs=dofs,
        label=label or path.stem,
        source=str(path) if start == 0 and stop is None else f"{path}[{start}:{stop}]",
    )
    check_motion(motion, limit_margin=np.pi)
    return motion


def load_amass_segments(path: str | Path, labels_json: str | Path, categories: set[str]) -> list[Motion]:
    """The segments of an AMASS take whose BABEL action categories meet ``categories``.

    ``labels_json`` maps a take's file stem to its segments:
    ``{"<stem>": [{"start_t": 0.0, "end_t": 2.4, "act_cat": ["walk", "turn"]}, ...]}`` [s].
    Each kept segment is labelled with its first matching category.
    """
    path, labels_json = Path(path), Path(labels_json)
    labels = read_json(labels_json, "BABEL labels", MotionError)
    fps = _framerate(_read(path), path)
    segments = labels.get(path.stem, []) if isinstance(labels, dict) else None
    if not isinstance(segments, list):
        raise MotionError(
            f'{labels_json}: expected {{"<take>": [segments]}}, got {type(labels if segments is None else segments).__name__}'
        )
    out = []
    for i, seg in enumerate(segments):
        try:
            cats = [c for c in seg["act_cat"] if c in categories]
            a, b = int(round(seg["start_t"] * fps)), int(round(seg["end_t"] * fps)) + 1
        except (KeyError, TypeError, ValueError, OverflowError):
            raise MotionError(f"{labels_json}: {path.stem} segment {i}: needs start_t, end_t and act_cat") from None
        if cats:
            out.append(load_amass(path, label=cats[0], start=a, stop=b))
    return out
