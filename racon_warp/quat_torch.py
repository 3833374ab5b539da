"""Batched torch quaternion and heading helpers (xyzw, z up), the one torch math layer.

Every function works on tensors of any leading shape on any device: constants are created on
the input's device and dtype. The numpy twins for data preparation live in :mod:`racon_warp.quat`;
the Warp ``wp.func`` twins for kernels in :mod:`racon_warp.math_kernels`.
"""

from __future__ import annotations

import torch


def rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4) xyzw."""
    u, w = q[..., :3], q[..., 3:4]
    t = 2.0 * torch.cross(u, v, dim=-1)
    return v + w * t + torch.cross(u, t, dim=-1)


def conj(q: torch.Tensor) -> torch.Tensor:
    return torch.cat([-q[..., :3], q[..., 3:]], dim=-1)


def mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a * b of quaternions (..., 4) xyzw."""
    ax, ay, az, aw = a.unbind(-1)
    bx, by, bz, bw = b.unbind(-1)
    return torch.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        -1,
    )


def yaw(q: torch.Tensor) -> torch.Tensor:
    """Heading angle [rad] of quaternions (..., 4) xyzw: the yaw of the rotated +x axis."""
    x, y, z, w = q.unbind(-1)
    return torch.atan2(2 * (x * y + z * w), 1 - 2 * (y * y + z * z))


def from_yaw(angle: torch.Tensor) -> torch.Tensor:
    """Rotations (..., 4) xyzw about +z by ``angle`` (...) [rad]."""
    half = 0.5 * angle
    z = torch.zeros_like(half)
    return torch.stack([z, z, torch.sin(half), torch.cos(half)], -1)


def heading_inverse(q: torch.Tensor) -> torch.Tensor:
    """Rotation (..., 4) that removes the heading of q: heading_inverse(q) * q has zero yaw."""
    return from_yaw(-yaw(q))


def rotate_xy(v: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """The x, y components of v (..., 2) rotated by ``angle`` (...) [rad] about +z."""
    c, s = torch.cos(angle), torch.sin(angle)
    x, y = v[..., 0], v[..., 1]
    return torch.stack([c * x - s * y, s * x + c * y], -1)
