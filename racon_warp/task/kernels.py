"""Warp kernels of the environment: state features, the goal and reference observations, the
command draw, goal and reference rewards (the learned rewards' kernels are in
:mod:`racon_warp.learning.rewards`).

Every kernel works per environment and has a torch reference in
``tests/reference.py`` that the tests compare it with.
"""

import warp as wp

from ..math_kernels import heading_inverse, yaw_of

wp.set_module_options({"enable_backward": False})  # never differentiated: no adjoint code to compile

NUM_KEY_BODIES = wp.constant(5)


@wp.kernel
def state_features_kernel(
    # in
    root_pos: wp.array[wp.vec3],  # (N,) [m], world
    root_rot: wp.array[wp.quat],  # (N,) xyzw
    root_lin_vel: wp.array[wp.vec3],  # (N,) [m/s], world; the velocity of the pelvis origin
    root_ang_vel: wp.array[wp.vec3],  # (N,) [rad/s], world
    dofs: wp.array2d[float],  # (N, num_dofs) [rad]
    dof_vel: wp.array2d[float],  # (N, num_dofs) [rad/s]
    body_pos: wp.array2d[wp.vec3],  # (N, num_bodies) [m], world
    key_bodies: wp.array[wp.int32],  # (5,)
    # out
    features: wp.array2d[float],  # (N, 13 + 2 num_dofs + 15), layout of features.FeatureLayout
):
    i = wp.tid()
    q = root_rot[i]
    h = heading_inverse(q)
    local = h * q
    w = root_ang_vel[i]
    tangent = wp.quat_rotate(local, wp.vec3(1.0, 0.0, 0.0))
    normal = wp.quat_rotate(local, wp.vec3(0.0, 0.0, 1.0))
    vh = wp.quat_rotate(h, root_lin_vel[i])
    wh = wp.quat_rotate(h, w)
    features[i, 0] = root_pos[i][2]
    for k in range(3):
        features[i, 1 + k] = tangent[k]
        features[i, 4 + k] = normal[k]
        features[i, 7 + k] = vh[k]
        features[i, 10 + k] = wh[k]
    nd = dofs.shape[1]
    for d in range(nd):
        features[i, 13 + d] = dofs[i, d]
        features[i, 13 + nd + d] = dof_vel[i, d]
    base = 13 + 2 * nd
    for k in range(NUM_KEY_BODIES):
        p = wp.quat_rotate(h, body_pos[i, key_bodies[k]] - root_pos[i])
        for c in range(3):
            features[i, base + 3 * k + c] = p[c]


@wp.kernel
def goal_reference_obs_kernel(
    # in
    root_pos: wp.array[wp.vec3],  # (N,) [m], world
    root_rot: wp.array[wp.quat],  # (N,) xyzw
    direction: wp.array[wp.vec2],  # (N,) commanded direction, unit, world
    speed: wp.array[float],  # (N,) commanded speed [m/s]
    ref_root_pos: wp.array[wp.vec3],  # (N,) [m], world: s_retr(t+1)
    ref_root_rot: wp.array[wp.quat],  # (N,) xyzw
    phase: wp.array[wp.int32],  # (N,) frame of s_retr(t) in its clip
    interval: float,  # control steps between retrievals
    # out
    goal: wp.array2d[float],  # (N, 3): direction in the heading frame, speed [m/s]
    reference: wp.array2d[float],  # (N, 6): reference root in the heading frame [m], cos and sin of
    # the heading difference, phase / interval
):
    """The goal and reference-relative parts of the observations (the module docstring of
    :mod:`racon_warp.task.env` lists the layouts): one launch instead of a few dozen torch ops."""
    i = wp.tid()
    q = root_rot[i]
    h = heading_inverse(q)
    d = wp.quat_rotate(h, wp.vec3(direction[i][0], direction[i][1], 0.0))
    goal[i, 0] = d[0]
    goal[i, 1] = d[1]
    goal[i, 2] = speed[i]
    rel = wp.quat_rotate(h, ref_root_pos[i] - root_pos[i])
    for k in range(3):
        reference[i, k] = rel[k]
    dyaw = yaw_of(ref_root_rot[i]) - yaw_of(q)
    reference[i, 3] = wp.cos(dyaw)
    reference[i, 4] = wp.sin(dyaw)
    reference[i, 5] = float(phase[i]) / interval


@wp.kernel
def draw_commands_kernel(
    # in
    mask: wp.array[wp.bool],  # (N,) where to draw
    u: wp.array2d[float],  # (N, 8) uniforms in [0, 1): speed, angle, (clip: drawn by the caller), speed
    # jitter, direction jitter, turn, kind, hold count
    use_clips: int,  # 1: in-range commands imitate the clip of clip_speed / clip_angle
    clip_speed: wp.array[float],  # (N,) [m/s] of the clip each environment drew
    clip_angle: wp.array[float],  # (N,) [rad] its direction of travel relative to its heading
    heading: wp.array[float],  # (N,) [rad] the character's yaw
    speed_lo: float,
    speed_hi: float,  # out-of-range speeds [m/s]
    speed_jitter: float,  # relative
    direction_jitter: float,
    max_turn: float,  # [rad]
    out_of_range_share: float,
    turn_share: float,
    hold_lo: int,
    hold_hi: int,  # decisions a command holds, inclusive
    # in/out, where mask
    direction: wp.array[wp.vec2],  # (N,) unit, world
    speed: wp.array[float],  # (N,) [m/s]
    countdown: wp.array[wp.int64],  # (N,) decisions left
    steps_since_change: wp.array[wp.int64],  # (N,)
):
    """New commands where ``mask`` (:meth:`racon_warp.task.commands.Commands.resample`)."""
    i = wp.tid()
    if not mask[i]:
        return
    s = speed_lo + (speed_hi - speed_lo) * u[i, 0]
    a = u[i, 1] * (2.0 * wp.pi)
    if use_clips != 0:
        kind = u[i, 6]
        if kind >= out_of_range_share:
            s = clip_speed[i] * (1.0 + speed_jitter * (2.0 * u[i, 3] - 1.0))
            if kind < out_of_range_share + turn_share:
                a = heading[i] + max_turn * (2.0 * u[i, 5] - 1.0)
            else:
                a = heading[i] + (clip_angle[i] + direction_jitter * (2.0 * u[i, 4] - 1.0))
    direction[i] = wp.vec2(wp.cos(a), wp.sin(a))
    speed[i] = s
    countdown[i] = wp.int64(wp.min(hold_lo + int(u[i, 7] * float(hold_hi - hold_lo + 1)), hold_hi))
    steps_since_change[i] = wp.int64(0)


@wp.func
def goal_distance(v: wp.vec3, direction: wp.vec2, speed: float, w_cos: float, w_norm: float):
    """Cosine dissimilarity of the horizontal velocity to the commanded direction plus the
    difference of its norm to the commanded speed [m/s]; a near-zero command uses the norm alone."""
    vx = v[0]
    vy = v[1]
    n = wp.sqrt(vx * vx + vy * vy)
    cos_term = float(0.0)
    if speed > 1.0e-3:
        cos_term = 1.0 - (vx * direction[0] + vy * direction[1]) / wp.max(n, 1.0e-6)
        if n < 1.0e-6:
            cos_term = 1.0
    return w_cos * cos_term + w_norm * wp.abs(n - speed)


@wp.kernel
def goal_reward_kernel(
    # in
    velocity: wp.array[wp.vec3],  # (N,) [m/s], world: character (r_g) or reference (r~_g)
    command_dir: wp.array[wp.vec2],  # (N,) unit, world
    command_speed: wp.array[float],  # (N,) [m/s]
    w_cos: float,
    w_norm: float,
    # out
    reward: wp.array[float],  # (N,) exp(-d) in (0, 1]
):
    i = wp.tid()
    reward[i] = wp.exp(-goal_distance(velocity[i], command_dir[i], command_speed[i], w_cos, w_norm))


@wp.struct
class ReferenceRewardParams:
    w_h: float
    w_rrot: float
    w_ravel: float
    w_loc: float
    w_pose: float
    k_h: float
    k_rrot: float
    k_ravel: float
    k_loc: float
    k_pose: float


@wp.kernel
def reference_reward_kernel(
    # in
    root_pos: wp.array[wp.vec3],  # (N,) character [m], world
    root_rot: wp.array[wp.quat],  # (N,)
    root_ang_vel: wp.array[wp.vec3],  # (N,) [rad/s], world
    body_pos: wp.array2d[wp.vec3],  # (N, num_bodies) [m], world
    dofs: wp.array2d[float],  # (N, num_dofs) [rad]
    ref_root_pos: wp.array[wp.vec3],  # (N,) reference s_retr(t+1)
    ref_root_rot: wp.array[wp.quat],  # (N,)
    ref_root_ang_vel: wp.array[wp.vec3],  # (N,)
    ref_body_pos: wp.array2d[wp.vec3],  # (N, num_bodies)
    ref_dofs: wp.array2d[float],  # (N, num_dofs)
    key_bodies: wp.array[wp.int32],  # (5,)
    params: ReferenceRewardParams,
    # out
    r_h: wp.array[float],  # (N,) root height term
    r_rrot: wp.array[float],  # (N,) yaw-independent root rotation term
    r_ravel: wp.array[float],  # (N,) root angular velocity (root frame) term
    r_loc: wp.array[float],  # (N,) end effectors relative to the root (root frame) term
    r_pose: wp.array[float],  # (N,) full-pose (hinge angle) term, DReCon-style tracking
    r_ref: wp.array[float],  # (N,) weighted sum
):
    i = wp.tid()
    q = root_rot[i]
    qr = ref_root_rot[i]
    dh = root_pos[i][2] - ref_root_pos[i][2]
    # tilt without heading: compare heading-free rotations by their relative angle
    a = heading_inverse(q) * q
    b = heading_inverse(qr) * qr
    rel = a * wp.quat_inverse(b)
    ang = 2.0 * wp.atan2(wp.length(wp.vec3(rel[0], rel[1], rel[2])), wp.abs(rel[3]))
    wl = wp.quat_rotate_inv(q, root_ang_vel[i]) - wp.quat_rotate_inv(qr, ref_root_ang_vel[i])
    loc = float(0.0)
    for k in range(NUM_KEY_BODIES):
        b_id = key_bodies[k]
        e = wp.quat_rotate_inv(q, body_pos[i, b_id] - root_pos[i]) - wp.quat_rotate_inv(
            qr, ref_body_pos[i, b_id] - ref_root_pos[i]
        )
        loc += wp.dot(e, e)
    pose = float(0.0)
    for d in range(dofs.shape[1]):
        de = dofs[i, d] - ref_dofs[i, d]
        pose += de * de
    rp = wp.exp(-params.k_pose * pose)
    h = wp.exp(-params.k_h * dh * dh)
    rr = wp.exp(-params.k_rrot * ang * ang)
    rv = wp.exp(-params.k_ravel * wp.dot(wl, wl))
    rl = wp.exp(-params.k_loc * loc)
    r_h[i] = h
    r_rrot[i] = rr
    r_ravel[i] = rv
    r_loc[i] = rl
    r_pose[i] = rp
    r_ref[i] = params.w_h * h + params.w_rrot * rr + params.w_ravel * rv + params.w_loc * rl + params.w_pose * rp
