"""Forward kinematics of the humanoid: a batched Warp kernel and its numpy reference.

Also converts between per-body local rotations (what motion files store) and the 28 hinge
angles (what the simulation and the motion database store).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .. import quat
from .skeleton import Skeleton

wp.set_module_options({"enable_backward": False})  # never differentiated: no adjoint code to compile


def local_rotations_to_dofs(skeleton: Skeleton, local_rot: np.ndarray) -> np.ndarray:
    """Per-body local rotations (T, num_bodies, 4) xyzw -> hinge angles (T, num_dofs) [rad].

    Spherical joints are decomposed into their three hinges (exact, see
    :func:`racon_warp.quat.euler_decompose`); one-hinge joints keep the twist about their axis.
    The root's entry is ignored.
    """
    dofs = np.zeros(local_rot.shape[:-2] + (skeleton.num_dofs,))
    for b in range(1, skeleton.num_bodies):
        start, end = skeleton.body_dof_start[b], skeleton.body_dof_start[b + 1]
        axes = skeleton.dof_axis[start:end]
        if end - start == 3:
            order = "".join("xyz"[int(np.argmax(np.abs(a)))] for a in axes)
            sign = np.array([a[np.argmax(np.abs(a))] for a in axes])
            dofs[..., start:end] = quat.euler_decompose(local_rot[..., b, :], order) * sign
        elif end - start == 1:
            dofs[..., start] = quat.hinge_angle(local_rot[..., b, :], axes[0])
    return dofs


def dofs_to_local_rotations(skeleton: Skeleton, dofs: np.ndarray) -> np.ndarray:
    """Hinge angles (..., num_dofs) -> per-body local rotations (..., num_bodies, 4) xyzw."""
    out = np.zeros(dofs.shape[:-1] + (skeleton.num_bodies, 4))
    out[..., 3] = 1.0
    for d in range(skeleton.num_dofs):
        b = skeleton.dof_body[d]
        out[..., b, :] = quat.mul(out[..., b, :], quat.from_axis_angle(skeleton.dof_axis[d], dofs[..., d]))
    return out


def forward_kinematics_numpy(
    skeleton: Skeleton, root_pos: np.ndarray, root_rot: np.ndarray, dofs: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Reference FK. root_pos (T, 3) [m] world, root_rot (T, 4) xyzw, dofs (T, 28) [rad]
    -> body positions (T, 15, 3) [m] and rotations (T, 15, 4) xyzw, world frame."""
    local = dofs_to_local_rotations(skeleton, dofs)
    pos = np.zeros(dofs.shape[:-1] + (skeleton.num_bodies, 3))
    rot = np.zeros(dofs.shape[:-1] + (skeleton.num_bodies, 4))
    pos[..., 0, :] = root_pos
    rot[..., 0, :] = root_rot
    for b in range(1, skeleton.num_bodies):
        p = skeleton.parents[b]
        pos[..., b, :] = pos[..., p, :] + quat.rotate(
            rot[..., p, :], np.broadcast_to(skeleton.offsets[b], pos[..., p, :].shape)
        )
        rot[..., b, :] = quat.mul(rot[..., p, :], local[..., b, :])
    return pos, rot


@wp.kernel
def forward_kinematics_kernel(
    # in
    root_pos: wp.array[wp.vec3],  # (num_frames,) [m], world
    root_rot: wp.array[wp.quat],  # (num_frames,) xyzw
    dofs: wp.array2d[float],  # (num_frames, num_dofs) [rad]
    parents: wp.array[wp.int32],  # (num_bodies,)
    offsets: wp.array[wp.vec3],  # (num_bodies,) [m], parent frame
    body_dof_start: wp.array[wp.int32],  # (num_bodies + 1,)
    dof_axis: wp.array[wp.vec3],  # (num_dofs,)
    # out
    body_pos: wp.array2d[wp.vec3],  # (num_frames, num_bodies) [m], world
    body_rot: wp.array2d[wp.quat],  # (num_frames, num_bodies) xyzw, world
):
    f = wp.tid()
    body_pos[f, 0] = root_pos[f]
    body_rot[f, 0] = root_rot[f]
    for b in range(1, parents.shape[0]):
        p = parents[b]
        local = wp.quat_identity()
        for d in range(body_dof_start[b], body_dof_start[b + 1]):
            local = local * wp.quat_from_axis_angle(dof_axis[d], dofs[f, d])
        parent_rot = body_rot[f, p]
        body_pos[f, b] = body_pos[f, p] + wp.quat_rotate(parent_rot, offsets[b])
        body_rot[f, b] = parent_rot * local


class ForwardKinematics:
    """Batched FK on a Warp device; the skeleton tables are uploaded once."""

    def __init__(self, skeleton: Skeleton, device: str | None = None):
        self.skeleton = skeleton
        self.device = wp.get_device(device)
        self.parents = wp.array(skeleton.parents, dtype=wp.int32, device=self.device)
        self.offsets = wp.array(skeleton.offsets, dtype=wp.vec3, device=self.device)
        self.body_dof_start = wp.array(skeleton.body_dof_start, dtype=wp.int32, device=self.device)
        self.dof_axis = wp.array(skeleton.dof_axis, dtype=wp.vec3, device=self.device)

    def __call__(self, root_pos: np.ndarray, root_rot: np.ndarray, dofs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Same contract as :func:`forward_kinematics_numpy`, for (T, ...) numpy inputs."""
        n = len(dofs)
        if root_pos.shape != (n, 3) or root_rot.shape != (n, 4) or dofs.shape != (n, self.skeleton.num_dofs):
            raise ValueError(
                f"expected root_pos ({n}, 3), root_rot ({n}, 4), dofs ({n}, {self.skeleton.num_dofs}); got "
                f"{root_pos.shape}, {root_rot.shape}, {dofs.shape}"
            )
        nb = self.skeleton.num_bodies
        body_pos = wp.empty((n, nb), dtype=wp.vec3, device=self.device)
        body_rot = wp.empty((n, nb), dtype=wp.quat, device=self.device)
        wp.launch(
            forward_kinematics_kernel,
            dim=n,
            inputs=[
                wp.array(root_pos.astype(np.float32), dtype=wp.vec3, device=self.device),
                wp.array(root_rot.astype(np.float32), dtype=wp.quat, device=self.device),
                wp.array(dofs.astype(np.float32), dtype=float, device=self.device),
                self.parents,
                self.offsets,
                self.body_dof_start,
                self.dof_axis,
            ],
            outputs=[body_pos, body_rot],
            device=self.device,
        )
        return body_pos.numpy(), body_rot.numpy()
