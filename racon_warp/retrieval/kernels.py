"""Warp kernels of batched exact nearest-neighbour retrieval over motion-database keys.

Exactness: the difference q_d - k_d is formed in float32 and squared and summed in float64. A
float32 difference squares exactly in float64, so the paper-literal distance is bit-identical to
a numpy float64 reference that sums in the same order, on every device and whether or not the
compiler fuses multiply-adds; ties go to the lowest key index.
"""

import warp as wp

METRIC_LITERAL = wp.constant(0)
"""argmin_j || w * q - K_j ||^2 (the paper's Q = w (.) q)."""
METRIC_WEIGHTED = wp.constant(1)
"""argmin_j sum_d w_d (q_d - K_jd)^2."""

FAULT_EMPTY_DATABASE = wp.constant(1)
"""Flag bit: a query's database range was empty (its result is -1)."""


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
def nearest_clip_kernel(
    # in
    query: wp.array2d[float],  # (num_queries, feat_dim): Q for METRIC_LITERAL, q for METRIC_WEIGHTED
    weights: wp.array2d[float],  # (num_queries, feat_dim), read by METRIC_WEIGHTED only
    keys: wp.array2d[float],  # (num_keys, feat_dim), all databases back to back
    query_db: wp.array[wp.int32],  # (num_queries,) database of each query
    db_start: wp.array[wp.int32],  # (num_databases,) first key of each database
    db_count: wp.array[wp.int32],  # (num_databases,) keys in each database
    metric: int,
    # out
    best: wp.array[wp.int32],  # (num_queries,) global key index of the nearest key, -1 if none
    best_dist: wp.array[wp.float64],  # (num_queries,) its squared distance
    faults: wp.array[wp.int32],  # (1,) FAULT_* bits
):
    i = wp.tid()
    db = query_db[i]
    start = db_start[db]
    count = db_count[db]
    feat_dim = keys.shape[1]
    best_j = int(-1)
    best_d = wp.float64(1.0e300)
    for j in range(start, start + count):
        acc = wp.float64(0.0)
        for d in range(feat_dim):
            diff = wp.float64(query[i, d] - keys[j, d])
            if metric == METRIC_WEIGHTED:
                acc += wp.float64(weights[i, d]) * (diff * diff)
            else:
                acc += diff * diff
        if acc < best_d:
            best_d = acc
            best_j = j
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
    feat_dim = keys.shape[1]
    for s in range(k):
        top[i, s] = -1
        top_dist[i, s] = wp.float64(1.0e300)
    for j in range(start, start + db_count[db]):
        acc = wp.float64(0.0)
        for d in range(feat_dim):
            diff = wp.float64(query[i, d] - keys[j, d])
            if metric == METRIC_WEIGHTED:
                acc += wp.float64(weights[i, d]) * (diff * diff)
            else:
                acc += diff * diff
        if acc < top_dist[i, k - 1]:
            # insertion from the back keeps the list sorted; equal distances stay in index order
            s = k - 1
            while s > 0 and top_dist[i, s - 1] > acc:
                top[i, s] = top[i, s - 1]
                top_dist[i, s] = top_dist[i, s - 1]
                s -= 1
            top[i, s] = j
            top_dist[i, s] = acc
