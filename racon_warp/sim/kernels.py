"""Warp kernels of the batched character world."""

import warp as wp

wp.set_module_options({"enable_backward": False})  # never differentiated: no adjoint code to compile

CONTACT_ALLOWED = wp.constant(0)
"""Contact class of a support point whose body may always touch the ground (feet)."""
CONTACT_FORBIDDEN = wp.constant(1)
"""... whose body may never touch the ground."""
CONTACT_HAND = wp.constant(2)
"""... whose body may touch the ground where the world allows hands."""


@wp.struct
class SupportPoints:
    """Points whose swept spheres cover every collision shape of the character."""

    body: wp.array[wp.int32]  # (num_points,) body of each point
    local: wp.array[wp.vec3]  # (num_points,) [m], body frame
    radius: wp.array[float]  # (num_points,) [m] sphere radius around the point
    contact_class: wp.array[wp.int32]  # (num_points,) CONTACT_* class of its body


@wp.func
def origin_velocity(x: wp.transform, v: wp.spatial_vector, com: wp.vec3):
    """Linear velocity [m/s] of a body's origin from Newton's twist (linear velocity of the
    centre of mass ``com`` [m, body frame], angular velocity; both world frame)."""
    w = wp.spatial_bottom(v)
    return wp.spatial_top(v) - wp.cross(w, wp.transform_vector(x, com))


@wp.kernel
def observe_kernel(
    # in
    body_q: wp.array2d[wp.transform],  # (num_envs, num_bodies), world
    body_qd: wp.array2d[wp.spatial_vector],  # (num_envs, num_bodies) Newton twists, world
    body_com: wp.array2d[wp.vec3],  # (num_envs, num_bodies) [m] centre of mass, body frame
    points: SupportPoints,
    hands_allowed: wp.array[wp.int32],  # (num_envs,) 1 where hands may touch the ground
    ground_tolerance: float,  # [m]
    min_root_height: float,  # [m]
    # out
    terminated: wp.array[wp.int32],  # (num_envs,) 1 if fallen
    touch_mask: wp.array[wp.int32],  # (num_envs,) bit b set if body b touches the ground
    body_lin_vel: wp.array2d[wp.vec3],  # (num_envs, num_bodies) [m/s] body origin velocity, world
):
    """Everything the world reports after a step, in one launch: ground contacts, termination
    and the body-origin velocities of the views."""
    env = wp.tid()
    mask = int(0)
    fallen = int(0)
    for i in range(points.body.shape[0]):
        b = points.body[i]
        p = wp.transform_point(body_q[env, b], points.local[i])
        if p[2] - points.radius[i] < ground_tolerance:
            mask = mask | (1 << b)
            c = points.contact_class[i]
            if c == CONTACT_FORBIDDEN or (c == CONTACT_HAND and hands_allowed[env] == 0):
                fallen = 1
    if wp.transform_get_translation(body_q[env, 0])[2] < min_root_height:
        fallen = 1
    terminated[env] = fallen
    touch_mask[env] = mask
    for b in range(body_q.shape[1]):
        body_lin_vel[env, b] = origin_velocity(body_q[env, b], body_qd[env, b], body_com[env, b])


@wp.kernel
def collect_overflow_kernel(
    solver_overflow: wp.array[wp.int32],  # (num_envs,) MuJoCo-Warp's overflow bits of the substep just run
    overflow: wp.array[wp.int32],  # (num_envs,) in/out: the bits collected since the last read
):
    """A substep's capacity overflows, kept before the next substep clears MuJoCo-Warp's flags."""
    env = wp.tid()
    overflow[env] = overflow[env] | solver_overflow[env]


@wp.kernel
def origin_velocity_kernel(
    # in
    body_q: wp.array2d[wp.transform],  # (num_envs, num_bodies), world
    body_qd: wp.array2d[wp.spatial_vector],  # (num_envs, num_bodies) Newton twists, world
    body_com: wp.array2d[wp.vec3],  # (num_envs, num_bodies) [m] centre of mass, body frame
    # out
    body_lin_vel: wp.array2d[wp.vec3],  # (num_envs, num_bodies) [m/s] body origin velocity, world
):
    """The velocity part of :func:`observe_kernel` alone, for a state loaded from a checkpoint
    (whose termination flags are part of the state and must not be recomputed)."""
    env, b = wp.tid()
    body_lin_vel[env, b] = origin_velocity(body_q[env, b], body_qd[env, b], body_com[env, b])


@wp.kernel
def masked_reset_kernel(
    # in
    reset_mask: wp.array[wp.int32],  # (num_envs,) 1 = reset this world
    new_q: wp.array2d[float],  # (num_envs, coords_per_env) joint coordinates to write
    new_qd: wp.array2d[float],  # (num_envs, dofs_per_env) joint velocities; [0:3] of the pelvis origin
    pelvis_com: wp.vec3,  # [m] pelvis centre of mass, pelvis frame
    # out
    joint_q: wp.array2d[float],  # (num_envs, coords_per_env)
    joint_qd: wp.array2d[float],  # (num_envs, dofs_per_env); [0:3] of the pelvis centre of mass (Newton's)
    env_mask: wp.array[wp.bool],  # (num_envs,) reset_mask as bool, for eval_fk
):
    env, i = wp.tid()
    on = reset_mask[env] != 0
    if i == 0:
        env_mask[env] = on
    if on:
        if i < new_q.shape[1]:
            joint_q[env, i] = new_q[env, i]
        if i < 3:
            # the world's boundary takes the pelvis origin's velocity, Newton's free joint the
            # centre of mass's: v_com = v_origin + w x (R com)
            q = wp.quat(new_q[env, 3], new_q[env, 4], new_q[env, 5], new_q[env, 6])
            w = wp.vec3(new_qd[env, 3], new_qd[env, 4], new_qd[env, 5])
            lever = wp.cross(w, wp.quat_rotate(q, pelvis_com))
            joint_qd[env, i] = new_qd[env, i] + lever[i]
        elif i < new_qd.shape[1]:
            joint_qd[env, i] = new_qd[env, i]
