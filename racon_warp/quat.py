"""Numpy quaternion and rotation helpers, batched over leading dimensions.

Quaternions are xyzw (Warp's order), unit, shape (..., 4). These are the host-side references
that the Warp kernels are tested against, and the tools of the motion loaders.
"""

from __future__ import annotations

import numpy as np

AXIS_INDEX = {"x": 0, "y": 1, "z": 2}


def normalize(q: np.ndarray) -> np.ndarray:
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b (apply b, then a)."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([-1.0, -1.0, -1.0, 1.0], dtype=q.dtype)


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by q (..., 4)."""
    u, w = q[..., :3], q[..., 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def from_axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """axis (..., 3) unit, angle (...) [rad] -> quaternion (..., 4)."""
    half = 0.5 * np.asarray(angle)[..., None]
    return np.concatenate([np.asarray(axis) * np.sin(half), np.cos(half)], axis=-1)


def to_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def from_matrix(m: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) with w >= 0."""
    m = np.asarray(m, dtype=np.float64)
    t = np.stack(
        [
            1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
            1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
            1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
            1 + m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2],
        ],
        axis=-1,
    )
    # Shepperd's method: build from the largest diagonal term for stability.
    k = np.argmax(t, axis=-1)
    q = np.empty(m.shape[:-2] + (4,))
    s = 0.5 / np.sqrt(np.take_along_axis(t, k[..., None], -1)[..., 0])
    c = [
        (m[..., 2, 1] - m[..., 1, 2]),
        (m[..., 0, 2] - m[..., 2, 0]),
        (m[..., 1, 0] - m[..., 0, 1]),
    ]
    p = [(m[..., 0, 1] + m[..., 1, 0]), (m[..., 0, 2] + m[..., 2, 0]), (m[..., 1, 2] + m[..., 2, 1])]
    cand = {
        0: [0.25 / s, p[0] * s, p[1] * s, c[0] * s],
        1: [p[0] * s, 0.25 / s, p[2] * s, c[1] * s],
        2: [p[1] * s, p[2] * s, 0.25 / s, c[2] * s],
        3: [c[0] * s, c[1] * s, c[2] * s, 0.25 / s],
    }
    for i in range(4):
        sel = k == i
        q[sel] = np.stack([v[sel] if np.ndim(v) else v for v in cand[i]], -1)
    return canonical(normalize(q))


def canonical(q: np.ndarray) -> np.ndarray:
    """The representative with w >= 0 (q and -q are the same rotation)."""
    return np.where(q[..., 3:4] < 0, -q, q)


def continuous(q: np.ndarray) -> np.ndarray:
    """Flip signs along axis 0 (time) so consecutive quaternions lie in the same hemisphere."""
    q = q.copy()
    for t in range(1, len(q)):
        flip = np.sum(q[t] * q[t - 1], axis=-1) < 0
        q[t][flip] *= -1
    return q


def slerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical interpolation from a to b by fraction t (broadcast over (...,))."""
    t = np.asarray(t)[..., None]
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0, -b, b)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(theta)
    small = sin < 1e-6
    wa = np.where(small, 1 - t, np.sin((1 - t) * theta) / np.where(small, 1, sin))
    wb = np.where(small, t, np.sin(t * theta) / np.where(small, 1, sin))
    return normalize(wa * a + wb * b)


def to_rotvec(q: np.ndarray) -> np.ndarray:
    """Axis-angle vector (..., 3) [rad] of the shortest rotation."""
    q = canonical(q)
    s = np.linalg.norm(q[..., :3], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., 3:4])
    scale = np.where(s < 1e-8, 2.0, angle / np.where(s < 1e-8, 1.0, s))
    return q[..., :3] * scale


def from_rotvec(v: np.ndarray) -> np.ndarray:
    angle = np.linalg.norm(v, axis=-1)
    axis = v / np.where(angle < 1e-12, 1.0, angle)[..., None]
    return from_axis_angle(axis, angle)


def yaw(q: np.ndarray) -> np.ndarray:
    """Heading angle [rad] about +z of the rotated +x axis."""
    fwd = rotate(q, np.broadcast_to(np.array([1.0, 0.0, 0.0]), q.shape[:-1] + (3,)))
    return np.arctan2(fwd[..., 1], fwd[..., 0])


def from_yaw(angle: np.ndarray) -> np.ndarray:
    angle = np.asarray(angle, dtype=np.float64)
    return from_axis_angle(np.broadcast_to(np.array([0.0, 0.0, 1.0]), angle.shape + (3,)), angle)


def euler_decompose(q: np.ndarray, order: str) -> np.ndarray:
    """Angles (..., 3) with R(q) = R_{order[0]}(a0) R_{order[1]}(a1) R_{order[2]}(a2), intrinsic.

    ``order`` is a permutation of "xyz". Exact away from the middle angle's +-90 deg singularity.
    """
    i, j, k = (AXIS_INDEX[c] for c in order)
    e = 1.0 if (j - i) % 3 == 1 else -1.0
    m = to_matrix(q)
    b = np.arcsin(np.clip(e * m[..., i, k], -1.0, 1.0))
    a = np.arctan2(-e * m[..., j, k], m[..., k, k])
    c = np.arctan2(-e * m[..., i, j], m[..., i, i])
    return np.stack([a, b, c], axis=-1)


def hinge_angle(q: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Angle [rad] of the rotation q projected onto the hinge ``axis`` (swing-twist twist)."""
    return 2.0 * np.arctan2(np.sum(q[..., :3] * axis, axis=-1), q[..., 3])


def angular_velocity(q: np.ndarray, dt: float) -> np.ndarray:
    """World-frame angular velocity [rad/s] of a rotation track q (T, ..., 4) by central differences."""
    q = continuous(q)
    if len(q) < 2:
        return np.zeros(q.shape[:-1] + (3,))
    d = np.empty(q.shape[:-1] + (3,))
    d[1:-1] = to_rotvec(mul(q[2:], conj(q[:-2]))) / (2 * dt)
    d[0] = to_rotvec(mul(q[1], conj(q[0]))) / dt
    d[-1] = to_rotvec(mul(q[-1], conj(q[-2]))) / dt
    return d
