"""Warp kernels of the batched character world."""

import warp as wp

CONTACT_ALLOWED = wp.constant(0)
"""Contact class of a support point whose body may always touch the ground (feet)."""
CONTACT_FORBIDDEN = wp.constant(1)
"""... whose body may never touch the ground."""
CONTACT_HAND = wp.constant(2)
"""... whose body may touch the ground where the world allows hands."""


@wp.kernel
def ground_touch_kernel(
    # in
    body_q: wp.array2d[wp.transform],  # (num_envs, num_bodies), world
    point_body: wp.array[wp.int32],  # (num_points,) body of each support point
    point_local: wp.array[wp.vec3],  # (num_points,) [m], body frame
    point_radius: wp.array[float],  # (num_points,) [m] sphere radius around the point
    point_class: wp.array[wp.int32],  # (num_points,) CONTACT_* class of its body
    hands_allowed: wp.array[wp.int32],  # (num_envs,) 1 where hands may touch the ground
    ground_tolerance: float,  # [m]
    min_root_height: float,  # [m]
    # out
    terminated: wp.array[wp.int32],  # (num_envs,) 1 if fallen
    touch_mask: wp.array[wp.int32],  # (num_envs,) bit b set if body b touches the ground
):
    env = wp.tid()
    mask = int(0)
    fallen = int(0)
    for i in range(point_body.shape[0]):
        b = point_body[i]
        p = wp.transform_point(body_q[env, b], point_local[i])
        if p[2] - point_radius[i] < ground_tolerance:
            mask = mask | (1 << b)
            c = point_class[i]
            if c == CONTACT_FORBIDDEN or (c == CONTACT_HAND and hands_allowed[env] == 0):
                fallen = 1
    if wp.transform_get_translation(body_q[env, 0])[2] < min_root_height:
        fallen = 1
    terminated[env] = fallen
    touch_mask[env] = mask


@wp.kernel
def masked_reset_kernel(
    # in
    reset_mask: wp.array[wp.int32],  # (num_envs,) 1 = reset this world
    new_q: wp.array2d[float],  # (num_envs, coords_per_env) joint coordinates to write
    new_qd: wp.array2d[float],  # (num_envs, dofs_per_env) joint velocities to write
    # out
    joint_q: wp.array2d[float],  # (num_envs, coords_per_env)
    joint_qd: wp.array2d[float],  # (num_envs, dofs_per_env)
    env_mask: wp.array[wp.bool],  # (num_envs,) reset_mask as bool, for eval_fk
):
    env, i = wp.tid()
    on = reset_mask[env] != 0
    if i == 0:
        env_mask[env] = on
    if on:
        if i < new_q.shape[1]:
            joint_q[env, i] = new_q[env, i]
        if i < new_qd.shape[1]:
            joint_qd[env, i] = new_qd[env, i]


@wp.kernel
def root_origin_to_com_velocity_kernel(
    # in
    root_rot: wp.array2d[float],  # (num_envs, coords) the root quaternion lives at [3:7]
    com_offset: wp.vec3,  # pelvis centre of mass in the pelvis frame [m]
    # in/out
    qd: wp.array2d[float],  # (num_envs, dofs): [0:3] origin linear velocity in, COM velocity out
):
    env = wp.tid()
    q = wp.quat(root_rot[env, 3], root_rot[env, 4], root_rot[env, 5], root_rot[env, 6])
    w = wp.vec3(qd[env, 3], qd[env, 4], qd[env, 5])
    v = wp.vec3(qd[env, 0], qd[env, 1], qd[env, 2]) + wp.cross(w, wp.quat_rotate(q, com_offset))
    qd[env, 0] = v[0]
    qd[env, 1] = v[1]
    qd[env, 2] = v[2]
