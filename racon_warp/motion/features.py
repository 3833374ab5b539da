"""Retrieval features: the one function that builds database keys and run-time queries.

A clip's key and a character's query are the same vector, so that retrieval compares like with
like (paper section 2.1):

======  =====================  ==========================================================
index   name                   meaning (heading frame: yaw of the pelvis removed)
======  =====================  ==========================================================
0-1     root_vel_{x,y}         pelvis horizontal velocity [m/s] (clip: at its first frame)
2       root_yaw_rate          pelvis yaw rate [rad/s]
3-4     mean_vel_{x,y}         clip-average horizontal velocity [m/s] (query: the goal)
5-19    <key body>_{x,y,z}     hands, feet, head relative to the pelvis [m]
20      root_height            pelvis height above the ground [m]
======  =====================  ==========================================================
"""

from __future__ import annotations

import torch

from .. import quat_torch
from ..character import KEY_BODIES

FEATURE_NAMES: tuple[str, ...] = (
    ("root_vel_x", "root_vel_y", "root_yaw_rate", "mean_vel_x", "mean_vel_y")
    + tuple(f"{b}_{c}" for b in KEY_BODIES for c in "xyz")
    + ("root_height",)
)
FEATURE_DIM = len(FEATURE_NAMES)


def retrieval_features(
    root_pos: torch.Tensor,
    root_rot: torch.Tensor,
    root_vel: torch.Tensor,
    root_ang_vel: torch.Tensor,
    key_body_pos: torch.Tensor,
    mean_vel: torch.Tensor,
) -> torch.Tensor:
    """Feature vectors (B, FEATURE_DIM) in the layout of :data:`FEATURE_NAMES`.

    root_pos (B, 3) [m], root_rot (B, 4) xyzw, root_vel (B, 3) [m/s], root_ang_vel (B, 3)
    [rad/s], key_body_pos (B, 5, 3) [m], all world frame; mean_vel (B, 2 or 3) [m/s] world.
    """
    to_heading = -quat_torch.yaw(root_rot)  # (B,) rotation that removes the pelvis heading
    vel = quat_torch.rotate_xy(root_vel[..., :2], to_heading)
    mean = quat_torch.rotate_xy(mean_vel[..., :2], to_heading)
    rel = key_body_pos - root_pos[:, None, :]
    rel_xy = quat_torch.rotate_xy(rel[..., :2], to_heading[:, None])
    rel = torch.cat([rel_xy, rel[..., 2:]], dim=-1).reshape(len(root_pos), -1)
    return torch.cat([vel, root_ang_vel[..., 2:3], mean, rel, root_pos[..., 2:3]], dim=-1)
