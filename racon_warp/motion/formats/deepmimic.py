"""DeepMimic motion files (``humanoid3d_*.txt``, or gzip-compressed ``.txt.gz``): JSON ``{"Loop": ..., "Frames": [[...44 numbers]]}``.

Each frame: dt [s], root position xyz [m] (y up), root rotation wxyz, then per joint in the
order chest, neck, right hip, right knee, right ankle, right shoulder, right elbow, left hip,
left knee, left ankle, left shoulder, left elbow: a wxyz quaternion for spherical joints and an
angle [rad] for knees and elbows. The skeleton is ours (``humanoid3d``) in a y-up frame, so the
conversion is the change of basis C = R_x(+90 deg): positions C p, rotations C q C^-1.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ... import quat
from ...character import load_skeleton
from ...character.kinematics import local_rotations_to_dofs
from ...fileio.files import read_json
from ...limits import brief_value, check_memory
from ..motion import MAX_MOTION_FRAMES, Motion, MotionError, check_frame_count, check_motion, check_unit_quaternions
from ..retarget import Z_UP_FROM_Y_UP
from .text import motion_stem, read_text

# (our body, number of values) in file order after the root.
JOINTS = (
    ("torso", 4), ("head", 4),
    ("right_thigh", 4), ("right_shin", 1), ("right_foot", 4), ("right_upper_arm", 4), ("right_lower_arm", 1),
    ("left_thigh", 4), ("left_shin", 1), ("left_foot", 4), ("left_upper_arm", 4), ("left_lower_arm", 1),
)  # fmt: skip
FRAME_SIZE = 1 + 3 + 4 + sum(n for _, n in JOINTS)


def _wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


JSON_BYTES_PER_VALUE = 40
"""What the JSON parser builds per value [bytes]: a Python float (24) and its list slot (8),
with the lists' slack; the parse is checked against memory before it starts."""


def _counted_text(path: Path) -> str:
    """The file's text, refused before it is parsed when it holds more lists than
    :data:`MAX_MOTION_FRAMES` frames or more values than that many frames of
    :data:`FRAME_SIZE` numbers: a 233 KB gzip of empty frames ``[],[],...`` parsed into
    millions of lists (6 GB). Counting brackets and commas bounds what the parse builds."""
    text = read_text(path)
    lists, commas = text.count("["), text.count(",")
    check_frame_count(lists - 1, str(path))  # the outer 'Frames' list holds them
    most = (MAX_MOTION_FRAMES + 1) * (
        FRAME_SIZE + 1
    ) + 64  # the commas of that many full frames, and of the top-level object
    if commas > most:
        raise MotionError(
            f"{path}: {commas} values or more, beyond {MAX_MOTION_FRAMES} frames of {FRAME_SIZE} numbers (MAX_MOTION_FRAMES)"
        )
    check_memory(JSON_BYTES_PER_VALUE * (commas + lists), str(path), "parsing its JSON", MotionError)
    return text


def load_deepmimic(path: str | Path, *, label: str = "") -> Motion:
    path = Path(path)
    data = read_json(path, "DeepMimic", MotionError, read=_counted_text)
    frames = data.get("Frames") if isinstance(data, dict) else None
    if not isinstance(frames, list) or not frames:
        raise MotionError(f"{path}: field 'Frames' is missing or empty")
    check_frame_count(len(frames), str(path))
    for i, f in enumerate(frames):
        if not isinstance(f, list) or len(f) != FRAME_SIZE:
            n = len(f) if isinstance(f, list) else type(f).__name__
            raise MotionError(f"{path}: frame {i}: expected {FRAME_SIZE} numbers, got {n}")
        if not all(type(v) is float or type(v) is int for v in f):  # numpy would take true and "1" for 1.0
            j = next(j for j, v in enumerate(f) if not (type(v) is float or type(v) is int))
            raise MotionError(f"{path}: frame {i}: value {j} must be a number, got {brief_value(f[j])}")
    try:
        arr = np.asarray(frames, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise MotionError(f"{path}: 'Frames' holds non-numeric values") from None
    dt = arr[:-1, 0] if len(arr) > 1 else arr[:, 0]
    if not (dt > 0).all():
        i = int(np.argmax(~(dt > 0)))
        raise MotionError(f"{path}: frame {i}: field dt must be > 0, got {dt[i]}")
    if np.abs(dt - dt[0]).max() > 1e-3 * dt[0]:
        raise MotionError(f"{path}: frames have unequal dt ({dt.min():.5f} to {dt.max():.5f} s); resample it first")

    skel = load_skeleton()
    c = Z_UP_FROM_Y_UP
    c_inv = quat.conj(c)
    t = len(arr)

    def convert_rot(q_wxyz: np.ndarray, field: str) -> np.ndarray:
        check_unit_quaternions(q_wxyz, str(path), field)
        q = quat.normalize(_wxyz_to_xyzw(q_wxyz))
        return quat.mul(quat.mul(np.broadcast_to(c, q.shape), q), np.broadcast_to(c_inv, q.shape))

    root_pos = quat.rotate(np.broadcast_to(c, (t, 4)), arr[:, 1:4])
    root_rot = convert_rot(arr[:, 4:8], "root rotation")
    local = np.zeros((t, skel.num_bodies, 4))
    local[..., 3] = 1.0
    col = 8
    for body, n in JOINTS:
        b = skel.body_index(body)
        if n == 4:
            local[:, b] = convert_rot(arr[:, col : col + 4], f"{body} rotation")
        else:
            axis = skel.dof_axis[skel.body_dof_start[b]]
            local[:, b] = quat.from_axis_angle(np.broadcast_to(axis, (t, 3)), arr[:, col])
        col += n
    motion = Motion(
        fps=float(1.0 / dt[0]),
        root_pos=root_pos,
        root_rot=root_rot,
        dofs=local_rotations_to_dofs(skel, local),
        label=label or motion_stem(path).replace("humanoid3d_", ""),
        source=str(path),
    )
    check_motion(motion)
    return motion
