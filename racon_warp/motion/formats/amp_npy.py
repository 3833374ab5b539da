"""AMP / poselib ``.npy`` motions (IsaacGymEnvs ``assets/amp/motions``).

``np.save`` of a dict: ``rotation['arr']`` (T, 15, 4) xyzw, local to the parent if ``is_local``
else global; ``root_translation['arr']`` (T, 3) [m]; ``skeleton_tree`` with ``node_names``,
``parent_indices`` and ``local_translation``; ``fps``. z up, and the skeleton is ours in our
body order, which is checked (names and bone offsets to 1 cm).
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from ... import quat
from ...character import load_skeleton
from ...character.kinematics import local_rotations_to_dofs
from ..motion import Motion, MotionError, check_motion


def _arr(data: dict, key: str, path: Path) -> np.ndarray:
    value = data.get(key)
    if isinstance(value, dict):
        value = value.get("arr")
    if value is None:
        raise MotionError(f"{path}: field {key!r} is missing")
    return np.asarray(value, dtype=np.float64)


def load_amp_npy(path: str | Path, *, label: str = "") -> Motion:
    path = Path(path)
    try:
        data = np.load(path, allow_pickle=True)
        data = data.item() if data.dtype == object and data.shape == () else None
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
        raise MotionError(f"{path}: not a readable numpy file (truncated?): {e}") from None
    if not isinstance(data, dict):
        raise MotionError(f"{path}: expected a pickled dict (poselib SkeletonMotion), got another array")
    skel = load_skeleton()
    tree = data.get("skeleton_tree") or {}
    names = tuple(tree.get("node_names", ()))
    if names != skel.body_names:
        raise MotionError(f"{path}: wrong skeleton: bodies {names} differ from ours {skel.body_names}")
    offsets = _arr(tree, "local_translation", path)
    err = np.abs(offsets[1:] - skel.offsets[1:]).max()
    if err > 0.01:
        raise MotionError(f"{path}: wrong skeleton: bone offsets differ from ours by {err:.3f} m")
    rot = _arr(data, "rotation", path)
    pos = _arr(data, "root_translation", path)
    t = len(rot)
    if rot.shape != (t, skel.num_bodies, 4) or pos.shape != (t, 3):
        raise MotionError(f"{path}: field rotation must be (T, 15, 4) and root_translation (T, 3); got {rot.shape}, {pos.shape}")
    bad = ~np.isfinite(rot).all(axis=(1, 2))
    if bad.any():
        raise MotionError(f"{path}: frame {int(np.argmax(bad))}: field rotation is not finite")
    rot = quat.normalize(rot)
    if data.get("is_local", True):
        local = rot
    else:
        local = rot.copy()
        for b in range(1, skel.num_bodies):
            local[:, b] = quat.mul(quat.conj(rot[:, skel.parents[b]]), rot[:, b])
    motion = Motion(
        fps=float(data.get("fps", 0)),
        root_pos=pos,
        root_rot=local[:, 0],
        dofs=local_rotations_to_dofs(skel, local),
        label=label or path.stem.replace("amp_humanoid_", ""),
        source=str(path),
    )
    check_motion(motion)
    return motion
