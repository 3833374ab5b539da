"""Warp kernels of clip stitching and stepping: align a clip to a character, read its frames.

The motion table (every frame of every loaded database, :class:`MotionFrames`) is read through
each environment's :class:`ClipAlignment`: world = yaw * (p - origin) + offset for positions,
yaw * r for rotations and velocities; joint angles are read as they are. The reference
(:class:`ReferenceFrames`) holds three frame offsets per environment: 0 is s_retr(t), 1 is
s_retr(t+1), 2 is s~(t+2).
"""

import warp as wp

from ..math_kernels import yaw_of


@wp.struct
class MotionFrames:
    """The motion table on the device (all databases, concatenated; database frame)."""

    clip_start: wp.array[wp.int32]  # (num_clips,) global frame index of each clip's first frame
    root_pos: wp.array[wp.vec3]  # (num_frames,) [m]
    root_rot: wp.array[wp.quat]  # (num_frames,) xyzw
    root_lin_vel: wp.array[wp.vec3]  # (num_frames,) [m/s], pelvis origin
    root_ang_vel: wp.array[wp.vec3]  # (num_frames,) [rad/s]
    dofs: wp.array2d[float]  # (num_frames, num_dofs) [rad]
    dof_vel: wp.array2d[float]  # (num_frames, num_dofs) [rad/s]
    body_pos: wp.array2d[wp.vec3]  # (num_frames, num_bodies) [m]
    body_rot: wp.array2d[wp.quat]  # (num_frames, num_bodies) xyzw


@wp.struct
class ClipAlignment:
    """Each environment's clip and how it is placed in the world."""

    clip: wp.array[wp.int32]  # (num_envs,) current clip (global clip index)
    phase: wp.array[wp.int32]  # (num_envs,) frame within the clip of s_retr(t)
    yaw: wp.array[wp.quat]  # (num_envs,) rotation about z, database -> world
    offset: wp.array[wp.vec3]  # (num_envs,) [m]: world = yaw * (p - origin) + offset
    origin: wp.array[wp.vec3]  # (num_envs,) [m]: the clip's first-frame root, z zeroed


@wp.struct
class ReferenceFrames:
    """The reference each environment follows, leading axis = frame offset 0, 1, 2; world frame."""

    root_pos: wp.array2d[wp.vec3]  # (3, num_envs) [m]
    root_rot: wp.array2d[wp.quat]  # (3, num_envs) xyzw
    root_lin_vel: wp.array2d[wp.vec3]  # (3, num_envs) [m/s]
    root_ang_vel: wp.array2d[wp.vec3]  # (3, num_envs) [rad/s]
    dofs: wp.array3d[float]  # (3, num_envs, num_dofs) [rad]
    dof_vel: wp.array3d[float]  # (3, num_envs, num_dofs) [rad/s]
    body_pos: wp.array3d[wp.vec3]  # (3, num_envs, num_bodies) [m]
    body_rot: wp.array3d[wp.quat]  # (3, num_envs, num_bodies) xyzw


@wp.kernel
def stitch_kernel(
    active: wp.array[wp.int32],  # (num_envs,) 1 = start clip ``clip[i]`` now
    clip: wp.array[wp.int32],  # (num_envs,) global clip index (a search result or a chosen clip)
    char_root_pos: wp.array[wp.vec3],  # (num_envs,) [m], world
    char_root_rot: wp.array[wp.quat],  # (num_envs,) xyzw
    table: MotionFrames,
    align: ClipAlignment,  # out, where active
):
    """Start the clip at its first frame, rotated about z and shifted horizontally so that its
    first-frame root has the character's yaw and horizontal position (its height is kept)."""
    i = wp.tid()
    if active[i] == 0:
        return
    k = clip[i]
    f0 = table.clip_start[k]
    align.clip[i] = k
    align.phase[i] = 0
    dyaw = yaw_of(char_root_rot[i]) - yaw_of(table.root_rot[f0])
    align.yaw[i] = wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), dyaw)
    p0 = table.root_pos[f0]
    c = char_root_pos[i]
    align.origin[i] = wp.vec3(p0[0], p0[1], 0.0)
    align.offset[i] = wp.vec3(c[0], c[1], 0.0)


@wp.kernel
def reference_frames_kernel(table: MotionFrames, align: ClipAlignment, ref: ReferenceFrames):
    """Read frame ``phase + o`` of each environment's clip into ``ref[o]`` (o = 0, 1, 2), placed by
    the alignment."""
    o, i = wp.tid()
    f = table.clip_start[align.clip[i]] + align.phase[i] + o
    q = align.yaw[i]
    origin = align.origin[i]
    offset = align.offset[i]
    ref.root_pos[o, i] = wp.quat_rotate(q, table.root_pos[f] - origin) + offset
    ref.root_rot[o, i] = q * table.root_rot[f]
    ref.root_lin_vel[o, i] = wp.quat_rotate(q, table.root_lin_vel[f])
    ref.root_ang_vel[o, i] = wp.quat_rotate(q, table.root_ang_vel[f])
    for d in range(table.dofs.shape[1]):
        ref.dofs[o, i, d] = table.dofs[f, d]
        ref.dof_vel[o, i, d] = table.dof_vel[f, d]
    for b in range(table.body_pos.shape[1]):
        ref.body_pos[o, i, b] = wp.quat_rotate(q, table.body_pos[f, b] - origin) + offset
        ref.body_rot[o, i, b] = q * table.body_rot[f, b]


@wp.kernel
def advance_kernel(
    last_phase: int,  # clip_frames - 2: s~(t+2) = phase + 2 must stay inside the clip
    phase: wp.array[wp.int32],  # (num_envs,) in/out
):
    """One control step along the clip; a consumed clip holds its last frame until the next
    retrieval."""
    i = wp.tid()
    phase[i] = wp.min(phase[i] + 1, last_phase)


@wp.kernel
def apply_pending_database_kernel(
    active: wp.array[wp.int32],  # (num_envs,)
    pending_db: wp.array[wp.int32],  # (num_envs,)
    env_db: wp.array[wp.int32],  # (num_envs,) out, where active
):
    i = wp.tid()
    if active[i] != 0:
        env_db[i] = pending_db[i]
