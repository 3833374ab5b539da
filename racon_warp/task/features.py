"""State features shared by the policies' observations and the discriminator.

One layout, one kernel (:func:`~racon_warp.task.kernels.state_features_kernel`), three
sources: the simulated character (:meth:`StateFeatures.from_world`), the retrieved reference
(:meth:`StateFeatures.from_reference`) and demonstration frames of a motion database
(:meth:`StateFeatures.from_frames`), so the three can never drift apart.

Layout (heading frame = world frame rotated by minus the pelvis yaw):

====================  =====  ======================================================
name                  size   meaning
====================  =====  ======================================================
root_height           1      pelvis height [m]
root_tangent          3      pelvis +x axis, heading frame (with normal: 6-D rotation)
root_normal           3      pelvis +z axis, heading frame
root_lin_vel          3      pelvis origin velocity [m/s], heading frame
root_ang_vel          3      pelvis angular velocity [rad/s], heading frame
dof_pos               28     hinge angles [rad]
dof_vel               28     hinge velocities [rad/s]
key_body_pos          15     hands, feet, head relative to the pelvis [m], heading frame
====================  =====  ======================================================
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import warp as wp

from ..character import KEY_BODIES, load_skeleton
from ..errors import RaconError
from . import kernels


@dataclass(frozen=True)
class FeatureLayout:
    """Names of the state features, in order; compared at start-up between data and character."""

    names: tuple[str, ...]
    skeleton: str

    @property
    def dim(self) -> int:
        return len(self.names)

    @classmethod
    def for_skeleton(cls, skeleton=None) -> FeatureLayout:
        from ..character import skeleton_fingerprint

        skel = skeleton or load_skeleton()
        names = ["root_height"] + [f"root_tangent_{c}" for c in "xyz"] + [f"root_normal_{c}" for c in "xyz"]
        names += [f"root_lin_vel_{c}" for c in "xyz"] + [f"root_ang_vel_{c}" for c in "xyz"]
        names += [f"pos_{d}" for d in skel.dof_names] + [f"vel_{d}" for d in skel.dof_names]
        names += [f"{b}_{c}" for b in KEY_BODIES for c in "xyz"]
        return cls(tuple(names), skeleton_fingerprint(skel))

    def check_compatible(self, other: FeatureLayout, what: str = "database") -> None:
        """``ValueError`` naming both layouts when ``other`` (e.g. a database's) differs."""
        if other != self:
            raise RaconError(
                f"feature layout mismatch: the {what} has {other.dim} features {other.names[:4]}... on skeleton "
                f"{other.skeleton}, the character config has {self.dim} features {self.names[:4]}... on skeleton {self.skeleton}"
            )


class StateFeatures:
    """Computes (N, dim) state features on one device into a reusable output buffer."""

    def __init__(self, num: int, device=None):
        skel = load_skeleton()
        self.layout = FeatureLayout.for_skeleton(skel)
        self.device = wp.get_device(device)
        self.key_bodies = wp.array(skel.key_body_ids, dtype=wp.int32, device=self.device)
        self.out = wp.zeros((num, self.layout.dim), dtype=float, device=self.device)
        self.features = wp.to_torch(self.out)
        """(num, dim) torch view of the last result."""

    def _launch(self, root_pos, root_rot, root_lin_vel, root_ang_vel, dofs, dof_vel, body_pos) -> torch.Tensor:
        f = lambda t, dtype: wp.from_torch(t, dtype=dtype)  # noqa: E731
        wp.launch(
            kernels.state_features_kernel,
            dim=self.out.shape[0],
            inputs=[
                f(root_pos, wp.vec3),
                f(root_rot, wp.quat),
                f(root_lin_vel, wp.vec3),
                f(root_ang_vel, wp.vec3),
                f(dofs, wp.float32),
                f(dof_vel, wp.float32),
                f(body_pos, wp.vec3),
                self.key_bodies,
            ],  # fmt: skip
            outputs=[self.out],
            device=self.device,
        )
        return self.features

    def from_world(self, world) -> torch.Tensor:
        """Features of the simulated characters of a :class:`~racon_warp.sim.world.CharacterWorld`."""
        return self._launch(
            world.root_pos, world.root_rot, world.root_lin_vel, world.root_ang_vel, world.dof_pos, world.dof_vel,
            world.body_pos,
        )  # fmt: skip

    def from_reference(self, env, offset: int) -> torch.Tensor:
        """Features of a :class:`~racon_warp.retrieval.ReferenceClips` reference frame
        (offset 1: s_retr(t+1), 2: s~(t+2))."""
        return self._launch(
            env.ref_root_pos[offset], env.ref_root_rot[offset], env.ref_root_lin_vel[offset], env.ref_root_ang_vel[offset],
            env.ref_dofs[offset], env.ref_dof_vel[offset], env.ref_body_pos[offset],
        )  # fmt: skip

    def from_frames(self, frames: dict[str, torch.Tensor]) -> torch.Tensor:
        """Features of database frames: a dict of (num, ...) tensors named as MotionDatabase fields."""
        return self._launch(
            frames["root_pos"], frames["root_rot"], frames["root_lin_vel"], frames["root_ang_vel"], frames["dofs"],
            frames["dof_vel"], frames["body_pos"],
        )  # fmt: skip
