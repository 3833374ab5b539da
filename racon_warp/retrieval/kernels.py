"""Warp kernels of batched exact nearest-neighbour retrieval over motion-database keys.

Exactness: the *exact* distance of a key forms q_d - k_d in float32 and squares and sums in
float64. A float32 difference squares exactly in float64, so that distance is bit-identical to a
numpy float64 reference summing in the same order, on every device and whether or not the
compiler fuses multiply-adds; ties go to the lowest key index.

Speed: :func:`nearest_clip_kernel` scans in float32 and computes the exact distance only for
keys whose float32 distance lies within the float32 rounding bound of the best seen so far.
The float32 sum of D terms is within a relative delta = (D + 3) * 2^-24 of the exact one, so
the true nearest key always passes the test d32 <= best32 * (1 + delta) / (1 - delta) and is then
compared exactly: the result equals the all-float64 search, at float32 cost (on random data only
O(log M) keys per query are checked exactly).
"""

from typing import Any

import warp as wp

METRIC_LITERAL = wp.constant(0)
"""argmin_j || w * q - K_j ||^2 (the paper's Q = w (.) q)."""
METRIC_WEIGHTED = wp.constant(1)
"""argmin_j sum_d w_d (q_d - K_jd)^2."""

FAULT_EMPTY_DATABASE = wp.constant(1)
"""Flag bit: a query's database range was empty (its result is -1)."""


WEIGHT_MIN = wp.constant(1.0e-3)
WEIGHT_MAX = wp.constant(1.0e3)


@wp.func
def clamp_weight(w: float):
    """Policy weights are clamped to [1e-3, 1e3]; NaN becomes 1e-3 (never a silent wrong index)."""
    if wp.isnan(w):
        return WEIGHT_MIN
    return wp.clamp(w, WEIGHT_MIN, WEIGHT_MAX)


@wp.kernel
def weight_query_kernel(
    # in
    query: wp.array2d[float],  # (num_queries, feat_dim) raw query q
    weights: wp.array2d[float],  # (num_queries, feat_dim) retriever weights w > 0
    # out
    weighted: wp.array2d[float],  # (num_queries, feat_dim) Q = w * q
):
    i, d = wp.tid()
    weighted[i, d] = weights[i, d] * query[i, d]


@wp.kernel
def normalize_query_kernel(
    # in
    query: wp.array2d[float],  # (num_queries, feat_dim) raw features
    weights: wp.array2d[float],  # (num_queries, feat_dim) policy weights, clamped here
    mean: wp.array[float],  # (feat_dim,)
    inv_std: wp.array[float],  # (feat_dim,)
    metric: int,
    # out
    normalized: wp.array2d[float],  # (num_queries, feat_dim) (q - mean) / std, times w for METRIC_LITERAL
    clamped: wp.array2d[float],  # (num_queries, feat_dim) clamped weights
):
    i, d = wp.tid()
    w = clamp_weight(weights[i, d])
    clamped[i, d] = w
    x = (query[i, d] - mean[d]) * inv_std[d]
    if metric == METRIC_LITERAL:
        x = w * x
    normalized[i, d] = x


@wp.func
def squared_distance(
    query: wp.array2d[float],
    weights: wp.array2d[float],
    keys: wp.array2d[float],
    i: int,
    j: int,
    metric: int,
    zero: Any,
):
    """Distance of query i to key j: float32 differences, squared and summed in order in the
    precision of ``zero`` (float64: exact, see the module docstring; float32: the fast scan)."""
    acc = zero
    for d in range(keys.shape[1]):
        diff = type(zero)(query[i, d] - keys[j, d])
        if metric == METRIC_WEIGHTED:
            acc += type(zero)(weights[i, d]) * (diff * diff)
        else:
            acc += diff * diff
    return acc


@wp.kernel
def nearest_clip_kernel(
    # in
    query: wp.array2d[float],  # (num_queries, feat_dim): Q for METRIC_LITERAL, q for METRIC_WEIGHTED
    weights: wp.array2d[float],  # (num_queries, feat_dim), read by METRIC_WEIGHTED only
    keys: wp.array2d[float],  # (num_keys, feat_dim), all databases back to back
    query_db: wp.array[wp.int32],  # (num_queries,) database of each query
    db_start: wp.array[wp.int32],  # (num_databases,) first key of each database
    db_count: wp.array[wp.int32],  # (num_databases,) keys in each database
    metric: int,
    active: wp.array[wp.int32],  # (num_queries,) 0 = skip this query (its outputs stay), or empty = all
    # out
    best: wp.array[wp.int32],  # (num_queries,) global key index of the nearest key, -1 if none
    best_dist: wp.array[wp.float64],  # (num_queries,) its squared distance
    faults: wp.array[wp.int32],  # (1,) FAULT_* bits
):
    i = wp.tid()
    if active.shape[0] > 0:
        if active[i] == 0:
            return
    db = query_db[i]
    start = db_start[db]
    count = db_count[db]
    best_j = int(-1)
    best_d = wp.float64(1.0e300)
    best32 = float(3.0e38)
    delta = float(keys.shape[1] + 3) * 5.9604645e-08 * 1.01
    tau = (1.0 + delta) / (1.0 - delta)
    for j in range(start, start + count):
        d32 = squared_distance(query, weights, keys, i, j, metric, float(0.0))
        if d32 <= tau * best32 + 1.0e-30:
            acc = squared_distance(query, weights, keys, i, j, metric, wp.float64(0.0))
            if acc < best_d:
                best_d = acc
                best_j = j
        best32 = wp.min(best32, d32)
    if count <= 0:
        wp.atomic_or(faults, 0, FAULT_EMPTY_DATABASE)
    best[i] = best_j
    best_dist[i] = best_d


TOPK_MAX = 8


@wp.kernel
def topk_clips_kernel(
    # in
    query: wp.array2d[float],  # (num_queries, feat_dim)
    weights: wp.array2d[float],  # (num_queries, feat_dim)
    keys: wp.array2d[float],  # (num_keys, feat_dim)
    query_db: wp.array[wp.int32],  # (num_queries,)
    db_start: wp.array[wp.int32],  # (num_databases,)
    db_count: wp.array[wp.int32],  # (num_databases,)
    metric: int,
    k: int,  # 1 <= k <= TOPK_MAX
    # out
    top: wp.array2d[wp.int32],  # (num_queries, k) nearest first, -1 where fewer keys
    top_dist: wp.array2d[wp.float64],  # (num_queries, k)
):
    i = wp.tid()
    db = query_db[i]
    start = db_start[db]
    for s in range(k):
        top[i, s] = -1
        top_dist[i, s] = wp.float64(1.0e300)
    for j in range(start, start + db_count[db]):
        acc = squared_distance(query, weights, keys, i, j, metric, wp.float64(0.0))
        if acc < top_dist[i, k - 1]:
            # insertion from the back keeps the list sorted; equal distances stay in index order
            s = k - 1
            while s > 0 and top_dist[i, s - 1] > acc:
                top[i, s] = top[i, s - 1]
                top_dist[i, s] = top_dist[i, s - 1]
                s -= 1
            top[i, s] = j
            top_dist[i, s] = acc


@wp.func
def yaw_of(q: wp.quat):
    """Heading angle [rad] about +z of the rotated +x axis."""
    f = wp.quat_rotate(q, wp.vec3(1.0, 0.0, 0.0))
    return wp.atan2(f[1], f[0])


@wp.kernel
def stitch_kernel(
    # in
    retrieve: wp.array[wp.int32],  # (num_envs,) 1 = a retrieval happened this step
    best_key: wp.array[wp.int32],  # (num_envs,) global key index found
    char_root_pos: wp.array[wp.vec3],  # (num_envs,) [m], world
    char_root_rot: wp.array[wp.quat],  # (num_envs,) xyzw
    clip_start: wp.array[wp.int32],  # (num_keys,) first frame of each clip (global frame index)
    frame_root_pos: wp.array[wp.vec3],  # (num_frames,) [m], database frame
    frame_root_rot: wp.array[wp.quat],  # (num_frames,)
    # in/out
    env_clip: wp.array[wp.int32],  # (num_envs,) current clip (global key index)
    env_phase: wp.array[wp.int32],  # (num_envs,) frame within the clip
    align_yaw: wp.array[wp.quat],  # (num_envs,) rotation about z, database -> world
    align_offset: wp.array[wp.vec3],  # (num_envs,) [m]: world = yaw * (p - origin) + offset
    align_origin: wp.array[wp.vec3],  # (num_envs,) [m]: clip's first-frame root, z zeroed
):
    i = wp.tid()
    if retrieve[i] == 0:
        return
    k = best_key[i]
    f0 = clip_start[k]
    env_clip[i] = k
    env_phase[i] = 0
    dyaw = yaw_of(char_root_rot[i]) - yaw_of(frame_root_rot[f0])
    align_yaw[i] = wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), dyaw)
    p0 = frame_root_pos[f0]
    c = char_root_pos[i]
    align_origin[i] = wp.vec3(p0[0], p0[1], 0.0)
    align_offset[i] = wp.vec3(c[0], c[1], 0.0)


@wp.kernel
def reference_frames_kernel(
    # in
    env_clip: wp.array[wp.int32],  # (num_envs,)
    env_phase: wp.array[wp.int32],  # (num_envs,)
    align_yaw: wp.array[wp.quat],  # (num_envs,)
    align_offset: wp.array[wp.vec3],  # (num_envs,)
    align_origin: wp.array[wp.vec3],  # (num_envs,)
    clip_start: wp.array[wp.int32],  # (num_keys,)
    frame_root_pos: wp.array[wp.vec3],  # (num_frames,)
    frame_root_rot: wp.array[wp.quat],  # (num_frames,)
    frame_root_lin_vel: wp.array[wp.vec3],  # (num_frames,)
    frame_root_ang_vel: wp.array[wp.vec3],  # (num_frames,)
    frame_dofs: wp.array2d[float],  # (num_frames, num_dofs)
    frame_dof_vel: wp.array2d[float],  # (num_frames, num_dofs)
    frame_body_pos: wp.array2d[wp.vec3],  # (num_frames, num_bodies)
    frame_body_rot: wp.array2d[wp.quat],  # (num_frames, num_bodies)
    # out: leading dim 3 = frame offsets 0 (s_retr(t)), 1 (s_retr(t+1)), 2 (s~(t+2))
    ref_root_pos: wp.array2d[wp.vec3],  # (3, num_envs) [m], world
    ref_root_rot: wp.array2d[wp.quat],  # (3, num_envs)
    ref_root_lin_vel: wp.array2d[wp.vec3],  # (3, num_envs) [m/s]
    ref_root_ang_vel: wp.array2d[wp.vec3],  # (3, num_envs) [rad/s]
    ref_dofs: wp.array3d[float],  # (3, num_envs, num_dofs)
    ref_dof_vel: wp.array3d[float],  # (3, num_envs, num_dofs) [rad/s]
    ref_body_pos: wp.array3d[wp.vec3],  # (3, num_envs, num_bodies)
    ref_body_rot: wp.array3d[wp.quat],  # (3, num_envs, num_bodies)
):
    o, i = wp.tid()
    f = clip_start[env_clip[i]] + env_phase[i] + o
    q = align_yaw[i]
    origin = align_origin[i]
    offset = align_offset[i]
    ref_root_pos[o, i] = wp.quat_rotate(q, frame_root_pos[f] - origin) + offset
    ref_root_rot[o, i] = q * frame_root_rot[f]
    ref_root_lin_vel[o, i] = wp.quat_rotate(q, frame_root_lin_vel[f])
    ref_root_ang_vel[o, i] = wp.quat_rotate(q, frame_root_ang_vel[f])
    for d in range(frame_dofs.shape[1]):
        ref_dofs[o, i, d] = frame_dofs[f, d]
        ref_dof_vel[o, i, d] = frame_dof_vel[f, d]
    for b in range(frame_body_pos.shape[1]):
        ref_body_pos[o, i, b] = wp.quat_rotate(q, frame_body_pos[f, b] - origin) + offset
        ref_body_rot[o, i, b] = q * frame_body_rot[f, b]


@wp.kernel
def advance_kernel(
    # in
    clip_frames: int,  # frames per clip (the pointer may reach clip_frames - 2)
    goal_changed: wp.array[wp.int32],  # (num_envs,)
    flag: wp.array[wp.int32],  # (num_envs,) learned or user retrieval flag
    # in/out
    env_phase: wp.array[wp.int32],  # (num_envs,)
    # out
    needs_retrieval: wp.array[wp.int32],  # (num_envs,) 1 where the next step must retrieve
):
    i = wp.tid()
    p = env_phase[i] + 1
    env_phase[i] = wp.min(p, clip_frames - 2)
    consumed = int(0)
    if p >= clip_frames - 1:
        consumed = 1
    needs_retrieval[i] = wp.max(consumed, wp.max(goal_changed[i], flag[i]))


@wp.kernel
def apply_pending_database_kernel(
    # in
    active: wp.array[wp.int32],  # (num_envs,)
    pending_db: wp.array[wp.int32],  # (num_envs,)
    # out
    env_db: wp.array[wp.int32],  # (num_envs,)
):
    i = wp.tid()
    if active[i] != 0:
        env_db[i] = pending_db[i]
