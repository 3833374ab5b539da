"""Rotation transfer from another skeleton onto ours, with rest-pose alignment.

A source skeleton (BVH, SMPL) gives global joint rotations G_j in its own world. For each of our
bodies b mapped to a source joint j, the transfer sets

    ours_b = W * G_j * C^-1 * A_b

where W turns the source world into ours (z up), C turns the source's body convention into ours
(e.g. y up and facing +z -> z up and facing +x), and A_b is the smallest rotation that takes our
rest bone direction d_b onto the source's rest bone direction C * s_j. Animated bone directions
then agree: ours_b * d_b = W * G_j * s_j. Local rotations follow as parent^-1 * child and are
decomposed into our hinges. Twist about a bone is inherited from the source joint.
"""

from __future__ import annotations

import numpy as np

from .. import quat
from ..character import Skeleton
from ..character.kinematics import local_rotations_to_dofs

Z_UP_FROM_Y_UP_FACING_Z = quat.mul(quat.from_yaw(np.pi / 2), quat.from_axis_angle(np.array([1.0, 0, 0]), np.pi / 2))
"""C for skeletons that are y up and face +z in their rest pose (CMU BVH, SMPL)."""

Z_UP_FROM_Y_UP = quat.from_axis_angle(np.array([1.0, 0, 0]), np.pi / 2)
"""W for a y-up world; the identity serves a z-up world."""


def rest_bone_directions(skeleton: Skeleton) -> np.ndarray:
    """Unit rest direction of each body's bone in its own frame, (num_bodies, 3).

    A bone points to its first child joint; bodies without a child continue their parent's
    bone, except the feet, which point forward (+x).
    """
    dirs = np.zeros((skeleton.num_bodies, 3))
    for b in range(skeleton.num_bodies):
        children = np.flatnonzero(skeleton.parents == b)
        if skeleton.body_names[b].endswith("_foot"):
            dirs[b] = (1.0, 0.0, 0.0)
        elif len(children):
            dirs[b] = skeleton.offsets[children[0]]
        else:
            dirs[b] = dirs[skeleton.parents[b]]
    return dirs / np.maximum(np.linalg.norm(dirs, axis=1, keepdims=True), 1e-9)


def align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking unit vector a onto unit vector b, xyzw."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-9:
        if c > 0:
            return np.array([0.0, 0.0, 0.0, 1.0])
        ortho = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        return quat.from_axis_angle(ortho / np.linalg.norm(ortho), np.pi)
    return quat.from_axis_angle(axis / s, np.arctan2(s, c))


def transfer(
    skeleton: Skeleton,
    source_global: np.ndarray,
    source_rest_dirs: dict[str, np.ndarray],
    body_to_joint: dict[str, int],
    world: np.ndarray,
    convention: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Our root rotation (T, 4) and hinge angles (T, 28) from source global rotations (T, J, 4).

    ``body_to_joint`` maps every one of our body names to a source joint index;
    ``source_rest_dirs`` gives, per our body name, the source bone direction in the source
    joint's rest frame (omitted for the pelvis, which is aligned by ``convention`` alone).
    """
    missing = [n for n in skeleton.body_names if n not in body_to_joint]
    if missing:
        raise ValueError(f"retarget map lacks bodies {missing}")
    t = len(source_global)
    ours_dirs = rest_bone_directions(skeleton)
    c_inv = quat.conj(convention)
    glob = np.zeros((t, skeleton.num_bodies, 4))
    for b, name in enumerate(skeleton.body_names):
        a = np.array([0.0, 0.0, 0.0, 1.0])
        if name in source_rest_dirs:
            a = align(ours_dirs[b], quat.rotate(convention, np.asarray(source_rest_dirs[name], dtype=np.float64)))
        g = source_global[:, body_to_joint[name]]
        glob[:, b] = quat.mul(
            quat.mul(quat.mul(np.broadcast_to(world, g.shape), g), np.broadcast_to(c_inv, g.shape)),
            np.broadcast_to(a, g.shape),
        )
    local = np.zeros_like(glob)
    local[:, 0] = glob[:, 0]
    for b in range(1, skeleton.num_bodies):
        local[:, b] = quat.mul(quat.conj(glob[:, skeleton.parents[b]]), glob[:, b])
    return quat.normalize(glob[:, 0]), local_rotations_to_dofs(skeleton, local)
