"""Warp kernels of batched exact nearest-neighbour retrieval over motion-database keys.

Exactness: the *exact* distance of a key forms q_d - k_d in float32 and squares and sums in
float64. A float32 difference squares exactly in float64, so that distance is bit-identical to a
numpy float64 reference summing in the same order, on every device and whether or not the
compiler fuses multiply-adds; ties go to the lowest key index. METRIC_WEIGHTED multiplies by
w_d first, a product that rounds: :func:`product_rounded` rounds it before the sum on every
device (a fused w_d * diff^2 + acc, which CUDA builds make of a plain product, rounds once instead
of twice and differed from numpy in the last float64 bit on CUDA), so it is bit-identical too.

Speed: both search kernels scan in float32 and compute the exact distance only for keys whose
float32 value lies within a rigorous rounding bound of the best seen so far, so the result
equals the all-float64 search. :func:`nearest_clip_kernel` (one thread per query, direct
differences: the float32 sum of D terms is within (D + 3) 2^-24 of the exact one) is the simple
reference; :func:`nearest_clip_tiled_kernel` (blocked, expanded distances; bound derived below)
is the fast one. The CPU torch path of ``knn.NearestClip`` uses the tiled kernel's bound.
"""

from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})  # never differentiated: no adjoint code to compile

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


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return __dmul_rn(a, b);
#else
return a * b;
#endif
""")
def product_rounded(a: wp.float64, b: wp.float64) -> wp.float64:
    """a * b rounded to float64 before any sum it enters: CUDA's compiler would otherwise fuse
    ``e + w * t`` into one fused multiply-add, whose single rounding differs from numpy's (and the
    reference's) in the last bit. __dmul_rn is never contracted."""
    ...


@wp.func_native("return a * b;")
def product_rounded(a: float, b: float) -> float:  # noqa: F811 (a Warp overload)
    """float32: the scan's plain product (contraction only tightens its bound)."""
    ...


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
            acc += product_rounded(type(zero)(weights[i, d]), diff * diff)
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


# -- tiled nearest-clip search -----------------------------------------------------------------
#
# The scan uses the expansion ||x - k||^2 = ||x||^2 + ||k||^2 - 2 x.k as a biased inner product
#     acc_ij = h_i + g_j + sum_e X_ie Y_je              (float32, one FMA chain per pair)
#     L_ij   = -2 acc_ij                                (exact scaling)
# with, for METRIC_LITERAL (D features):   X = Q, Y = K, h_i = -rho/2 ||Q_i||^2, g_j = -rho/2 ||K_j||^2;
# and for METRIC_WEIGHTED (E = 2D columns): X = [-rho/2 w, w*q], Y = [k*k, k], h_i = -rho/2 sum w q^2,
# g_j = 0.  Every value on the right is rounded to float32 once; rho = RHO_LO(D) < 1.
#
# Rounding bound (u = 2^-24, gamma_n = n u / (1 - n u); S = ||Q||^2 + ||K||^2, resp.
# sum_d w_d (q_d^2 + k_d^2), the real-arithmetic scale of the pair; R = the real distance of the
# float32 inputs).  A dot product of n terms evaluated in *any* order, fused or not, is within
# gamma_n * sum |terms| of the real one; here the terms plus the bias sum to at most S (1 + 2u)
# in magnitude (|ab| <= (a^2 + b^2) / 2), and rounding X, Y, h, g adds 3u S / 2 at most. Hence
#     |L_ij - (rho S - 2 x.k)| <= 2 gamma_{2D+1} S (1 + 2u) + 3u S <= ((4D + 5) u + O(D^2 u^2)) S,
# and since R = S - 2 x.k:
#     L_ij <= R_ij                      when rho <= 1 - (4D + 16) u       (RHO_LO)
#     R_ij <= L_ij + (8D + 32) u S_ij                                     (C_UPPER)
# The exact distance E of the contract (float32 differences, float64 squares and sums) is within
# eta = 3u of R (each difference rounds once, the float64 sum is 2^29 times finer). So for the
# nearest key j* and any key j0 of the database:
#     L_{j*} <= R_{j*} <= E_{j*} / (1 - eta) <= E_{j0} / (1 - eta) <= (L_{j0} + C_UPPER S_{j0}) (1 + eta) / (1 - eta)
# i.e. L_{j*} <= T := U_{j0} (1 + 8u) with U = L + C_UPPER S + 1e-30 (the 1e-30 covers underflow
# to denormals), evaluated in float64 and rounded up into float32. Every key with L <= T (the
# keys tied with j* included) is compared exactly; the others cannot be nearest. The O(D^2 u^2)
# terms (< 2^-28 S) are far below the 11u of slack left in RHO_LO and C_UPPER for
# D <= MAX_FEAT_DIM; T carries 12u instead of 8u to survive its own rounding into float32.
#
# T is per query, shared by all blocks through an atomic min in global memory, so it tightens as
# the first candidates are compared and on random data only O(log M) keys per query are compared
# exactly. A key passing the test is compared exactly in float64 in place (a rare, divergent
# branch); the per-thread result (distance, index) goes to one of S * TKT slots per query, and
# merge_slots_kernel takes the lexicographic minimum.
#
# Layout: a block of TQT x TKT threads (THREAD_GRIDS) owns a tile of BQ = TQ * TQT queries and
# walks over key tiles of BK = TK * TKT keys (split s of S takes tiles s, s + S, ...). Each
# thread keeps a TQ x TK register block of accumulators. The features are stored transposed
# (feature, item) and packed in vectors of V = min(T, 4) consecutive items (queries or keys), so
# one shared-memory load of a (CHUNK, B / V) tile of vectors fetches V of a thread's items at
# once (a 128-bit load for V = 4: TQ / 4 + TK / 4 loads per feature for TQ x TK FMAs, instead of
# TQ + TK scalar ones). Thread (tq, tk) owns the vectors tq + TQT g of the query tile and
# tk + TKT g of the key tile: register i is query V (tq + TQT (i // V)) + i % V of the tile,
# register j key V (tk + TKT (j // V)) + j % V. The TKT consecutive lanes of one tq read TKT
# consecutive vectors of one feature row (no bank conflict), the other lanes of the warp the
# same ones (a broadcast). A query block's key
# range starts at a multiple of V (keys below the range take a bias of -inf: they can pass the
# float32 test only while T is still +inf, and the exact comparison then skips them).
# Features are consumed in chunks of CHUNK rows.
#
# CPU: a CPU launch runs each thread as its own block (unless wp.config.enable_cpu_blocks), so
# nothing here relies on threads of a block seeing each other's registers: tile_load is the only
# cooperative call, and every thread's result depends on its own block and lane only.

UNIT_ROUNDOFF = 2.0**-24
MAX_FEAT_DIM = 1024
CHUNK = 32
CHUNK_GROUP = 8  # feature columns per unrolled group of the tiled scan (divides CHUNK)


def rho_lo(feat_dim: int) -> float:
    """Scale of the float32 lower bound (see above)."""
    return 1.0 - (4 * feat_dim + 16) * UNIT_ROUNDOFF


def c_upper(feat_dim: int) -> float:
    """R <= L + c_upper * S (see above)."""
    return (8 * feat_dim + 32) * UNIT_ROUNDOFF


@wp.func
def compare_exactly(
    query: wp.array2d[float], weights: wp.array2d[float], keys: wp.array2d[float], i: int, j: int, metric: int,
    acc: float,  # the scan's biased inner product of (i, j): L = -2 acc
    c_up: wp.float64,
    tau: float,
):  # fmt: skip
    """Exact distance of (i, j) and the threshold T it proves (rounded up into float32).

    One pass over the features: the distance term by term as in :func:`squared_distance`
    (same operations, same order), and the scale S = sum_d w_d (q_d^2 + k_d^2) of the bound in
    float64 (w = 1 for METRIC_LITERAL)."""
    e = wp.float64(0.0)
    s = wp.float64(0.0)
    for d in range(keys.shape[1]):
        qd = query[i, d]
        kd = keys[j, d]
        diff = wp.float64(qd - kd)
        q64 = wp.float64(qd)
        k64 = wp.float64(kd)
        t = q64 * q64 + k64 * k64
        if metric == METRIC_WEIGHTED:
            w = wp.float64(weights[i, d])
            e += product_rounded(w, diff * diff)  # rounded as the reference rounds it (no FMA)
            s += w * t
        else:
            e += diff * diff
            s += t
    upper = wp.float64(-2.0 * acc) + c_up * s + wp.float64(1.0e-30)
    return e, float(upper * wp.float64(tau))


@wp.func
def consider_key(
    query: wp.array2d[float], weights: wp.array2d[float], keys: wp.array2d[float], metric: int,
    query_db: wp.array[wp.int32], db_start: wp.array[wp.int32], db_count: wp.array[wp.int32],
    i: int,
    j: int,
    acc: float,
    c_up: wp.float64,
    tau: float,
    thresh: wp.array[float],
    slot_dist: wp.array2d[wp.float64],
    slot_key: wp.array2d[wp.int32],
    slot: int,
):  # fmt: skip
    """A key that passed the float32 test: if it is in query i's database, compare it exactly,
    tighten T (returned; +inf if out of range) and keep the thread's best (distance, index) in
    its own slot (read and written by this thread only: no race, few registers)."""
    db = query_db[i]
    start = db_start[db]
    if j < start or j >= start + db_count[db]:
        return wp.inf
    e, tr = compare_exactly(query, weights, keys, i, j, metric, acc, c_up, tau)
    wp.atomic_min(thresh, i, tr)
    be = slot_dist[i, slot]
    bj = slot_key[i, slot]
    if bj < 0 or e < be or (e == be and j < bj):
        slot_dist[i, slot] = e
        slot_key[i, slot] = j
    return tr


@wp.kernel
def tile_query_features_kernel(
    # in
    query: wp.array2d[float],  # (num_queries, feat_dim): Q for METRIC_LITERAL, q for METRIC_WEIGHTED
    weights: wp.array2d[float],  # (num_queries, feat_dim)
    metric: int,
    rho: wp.float64,  # rho_lo(feat_dim)
    # out
    x: wp.array3d[float],  # (width, ceil(num_queries / V), V) transposed, packed by V queries:
    #                        Q (METRIC_LITERAL, width D) or [-rho/2 w, w q] (METRIC_WEIGHTED, 2D)
    h: wp.array[float],  # (num_queries,) query bias
    thresh: wp.array[float],  # (num_queries,) reset to +inf
):
    i = wp.tid()
    dim = query.shape[1]
    v = x.shape[2]
    col = i // v
    c = i - col * v
    s = wp.float64(0.0)
    for d in range(dim):
        q = query[i, d]
        if metric == METRIC_WEIGHTED:
            w = weights[i, d]
            s += wp.float64(w) * (wp.float64(q) * wp.float64(q))
            x[d, col, c] = float(wp.float64(-0.5) * rho * wp.float64(w))
            x[dim + d, col, c] = w * q
        else:
            s += wp.float64(q) * wp.float64(q)
            x[d, col, c] = q
    h[i] = float(wp.float64(-0.5) * rho * s)
    thresh[i] = wp.inf


@wp.kernel
def tile_key_features_kernel(
    # in
    keys: wp.array2d[float],  # (num_keys, feat_dim)
    metric: int,
    rho: wp.float64,
    # out
    y: wp.array3d[float],  # (width, ceil(num_keys / V), V) transposed, packed by V keys:
    #                        K (METRIC_LITERAL, width D) or [k * k, k] (METRIC_WEIGHTED, 2D)
    g: wp.array[float],  # (num_keys,) key bias (0 for METRIC_WEIGHTED)
):
    j = wp.tid()
    dim = keys.shape[1]
    v = y.shape[2]
    col = j // v
    c = j - col * v
    s = wp.float64(0.0)
    for d in range(dim):
        k = keys[j, d]
        s += wp.float64(k) * wp.float64(k)
        if metric == METRIC_WEIGHTED:
            y[d, col, c] = k * k
            y[dim + d, col, c] = k
        else:
            y[d, col, c] = k
    if metric == METRIC_WEIGHTED:
        g[j] = 0.0
    else:
        g[j] = float(wp.float64(-0.5) * rho * s)


@wp.kernel
def query_block_range_kernel(
    # in
    query_db: wp.array[wp.int32],  # (num_queries,)
    db_start: wp.array[wp.int32],  # (num_databases,)
    db_count: wp.array[wp.int32],  # (num_databases,)
    active: wp.array[wp.int32],  # (num_queries,) or empty = all
    block_queries: int,  # queries per block
    # out
    block_lo: wp.array[wp.int32],  # (num_blocks,) first key any active query of the block searches
    block_hi: wp.array[wp.int32],  # (num_blocks,) one past the last
):
    b = wp.tid()
    lo = int(2147483647)
    hi = int(0)
    n = query_db.shape[0]
    for i in range(b * block_queries, wp.min(n, (b + 1) * block_queries)):
        on = True
        if active.shape[0] > 0:
            on = active[i] != 0
        db = query_db[i]
        if on and db_count[db] > 0:
            lo = wp.min(lo, db_start[db])
            hi = wp.max(hi, db_start[db] + db_count[db])
    if hi == 0:
        lo = 0
    block_lo[b] = lo
    block_hi[b] = hi


_tiled_kernels: dict = {}


def pack_width(per_thread: int) -> int:
    """Items (queries or keys) per packed feature vector for a register block of ``per_thread``."""
    return min(per_thread, 4)


THREAD_GRIDS = ((16, 16), (8, 16), (16, 8))
"""Threads of a block, (along queries, along keys): 256, or 128, so that a register block too
large for two blocks of 256 on one multiprocessor (65,536 registers) still shares it with
others (the register counts per shape: docs/benchmarks.md, "Registers and spills")."""


def nearest_clip_tiled_kernel(
    rows_per_thread: int = 8, keys_per_thread: int = 8, threads: tuple[int, int] = (16, 16), resident: bool = False
):
    """The tiled scan with a register block of ``rows_per_thread`` queries x ``keys_per_thread``
    keys per thread, each 1, 2, 4 or 8, on a block of ``threads`` (one of THREAD_GRIDS).

    ``resident=False``: one compiled kernel for every feature width; feature rows come in chunks
    of CHUNK, the last one zero-padded, and the query tile is loaded with every key tile.
    ``resident=True``: for widths <= CHUNK only; the query tile is loaded once per block and
    stays in shared memory while the key tiles stream past it (half the loads per key tile)."""
    config = (rows_per_thread, keys_per_thread, tuple(threads), bool(resident))
    if config in _tiled_kernels:
        return _tiled_kernels[config]
    if tuple(threads) not in THREAD_GRIDS:
        raise ValueError(f"threads must be one of {THREAD_GRIDS}, got {threads}")
    TQ, TK = rows_per_thread, keys_per_thread
    TQT, TKT = threads
    RESIDENT = bool(resident)
    VQ, VK = pack_width(TQ), pack_width(TK)
    GQ, GK = TQ // VQ, TK // VK  # packed vectors per thread
    BQ, BK = TQ * TQT, TK * TKT
    BQV, BKV = BQ // VQ, BK // VK  # vectors per tile row
    DC = CHUNK
    DG = CHUNK_GROUP
    pack_q = wp.types.vector(VQ, float)
    pack_k = wp.types.vector(VK, float)
    vec_q = wp.types.vector(TQ, float)
    vec_qi = wp.types.vector(TQ, wp.int32)
    vec_k = wp.types.vector(TK, float)
    mat_qk = wp.types.matrix((TQ, TK), float)

    tau = 1.0 + 12.0 * UNIT_ROUNDOFF  # (1 + 8u) and the rounding up into float32

    @wp.func
    def tile_item(first: int, lane: int, index: int, pack: int, lanes: int):
        """Item (query or key) of register ``index`` of ``lane`` in a tile starting at ``first``."""
        group = index // pack
        return first + pack * (lane + lanes * group) + index - group * pack

    @wp.kernel(module="unique", enable_backward=False, launch_bounds=TQT * TKT)
    def nearest_clip_tiled(
        # in
        x: wp.array2d[pack_q],  # (width, ceil(num_queries / VQ)) query-side features, width = D or 2D
        h: wp.array[float],  # (num_queries,) query bias
        y: wp.array2d[pack_k],  # (width, ceil(num_keys / VK)) key-side features
        g: wp.array[float],  # (num_keys,) key bias
        query: wp.array2d[float],  # (num_queries, feat_dim) for the exact distance
        weights: wp.array2d[float],  # (num_queries, feat_dim)
        keys: wp.array2d[float],  # (num_keys, feat_dim)
        metric: int,
        query_db: wp.array[wp.int32],  # (num_queries,)
        db_start: wp.array[wp.int32],  # (num_databases,)
        db_count: wp.array[wp.int32],  # (num_databases,)
        active: wp.array[wp.int32],  # (num_queries,) or empty = all
        block_lo: wp.array[wp.int32],  # (num_query_blocks,)
        block_hi: wp.array[wp.int32],  # (num_query_blocks,)
        num_splits: int,
        c_up: wp.float64,  # c_upper(feat_dim)
        # in/out
        thresh: wp.array[float],  # (num_queries,) T, +inf before the search
        # out
        slot_dist: wp.array2d[wp.float64],  # (num_queries, num_splits * TKT)
        slot_key: wp.array2d[wp.int32],  # (num_queries, num_splits * TKT)
    ):
        blk, lane = wp.tid()
        qb = blk // num_splits
        split = blk - qb * num_splits
        tq = lane // TKT
        tk = lane - tq * TKT
        n = h.shape[0]
        q0 = qb * BQ
        lo = block_lo[qb]
        hi = block_hi[qb]
        first = lo - lo % VK  # tiles start on a packed vector

        slot = split * TKT + tk
        hq = vec_q()
        athr = vec_q()
        for i in range(TQ):
            r = tile_item(q0, tq, i, VQ, TQT)
            athr[i] = wp.inf  # acc >= +inf never holds: rows without a search take no branch
            if r < n:
                slot_dist[r, slot] = wp.float64(1.0e300)
                slot_key[r, slot] = -1
                on = True
                if active.shape[0] > 0:
                    on = active[r] != 0
                if on and db_count[query_db[r]] > 0:
                    hq[i] = h[r]
                    athr[i] = -wp.inf

        ntiles = (hi - first + BK - 1) // BK
        nchunk = (x.shape[0] + DC - 1) // DC
        if wp.static(RESIDENT):
            xt = wp.tile_load(x, shape=(DC, BQV), offset=(0, q0 // VQ), storage="shared")
        for t in range(split, ntiles, num_splits):
            k0 = first + t * BK
            # the key biases and the thresholds tightened by other threads since the last tile
            # (T only decreases) are read from global memory before the features and used after
            # them, so that their latency hides behind the tile's FMAs; the bias joins the sum
            # last (the bound holds for any order of its terms)
            kbias = vec_k()
            for j in range(TK):
                kj = tile_item(k0, tk, j, VK, TKT)
                kbias[j] = -wp.inf
                if kj >= lo and kj < hi:
                    kbias[j] = g[kj]
            fresh = vec_q()
            for i in range(TQ):
                r = tile_item(q0, tq, i, VQ, TQT)
                fresh[i] = wp.inf
                if athr[i] < wp.inf and r < n:
                    fresh[i] = thresh[r]
            acc = mat_qk()
            for i in range(TQ):
                for j in range(TK):
                    acc[i, j] = hq[i]
            for c in range(nchunk):
                # the last chunk's feature rows past the width are zero-filled by tile_load, and so
                # are the vectors past the last query or key
                # (a tile loaded before the loop and reloaded in it compiles into two copies of it
                # in shared memory: hence the resident variant for one chunk, which never reloads)
                if wp.static(not RESIDENT):
                    xt = wp.tile_load(x, shape=(DC, BQV), offset=(c * DC, q0 // VQ), storage="shared")
                yt = wp.tile_load(y, shape=(DC, BKV), offset=(c * DC, k0 // VK), storage="shared")
                # features in unrolled groups of DG: each shared-memory read is a constant offset
                # from the thread's column (a runtime row index costs integer work per read); a
                # group reaching past the width reads the zero fill, which adds exact zeros
                for dg in range((wp.min(DC, x.shape[0] - c * DC) + DG - 1) // DG):
                    for dd in range(DG):
                        d = dg * DG + dd
                        xv = vec_q()
                        yv = vec_k()
                        for gi in range(GQ):
                            xp = xt[d, tq + gi * TQT]
                            for e in range(VQ):
                                xv[gi * VQ + e] = xp[e]
                        for gk in range(GK):
                            yp = yt[d, tk + gk * TKT]
                            for e in range(VK):
                                yv[gk * VK + e] = yp[e]
                        acc += wp.outer(xv, yv)
            for i in range(TQ):
                athr[i] = wp.max(athr[i], -0.5 * fresh[i])  # rows without a search keep +inf
                for j in range(TK):
                    acc[i, j] = acc[i, j] + kbias[j]
            flags = int(0)
            jms = vec_qi()
            for i in range(TQ):
                m = acc[i, 0]
                jm = int(0)
                for j in range(1, TK):
                    if acc[i, j] > m:
                        m = acc[i, j]
                        jm = j
                jms[i] = jm
                if m >= athr[i]:
                    flags = flags | (1 << i)
            if flags != 0:
                # rare: a key of a row may be within the rounding bound of the nearest. Runtime
                # loops over copies of the register block (they go to local memory; the block
                # itself is only ever indexed by unrolled constants and stays in registers), so
                # that the exact comparison is compiled once, not once per (row, key) pair.
                # The row's best key of the tile goes first (it sets a tight T), then the others;
                # keys outside the row's database are skipped by consider_key. Register i holds
                # item >= first + i (see tile_item), so rows i >= n - q0 and keys j >= hi - k0
                # are past the end: the loops stop there (and run to a bound known only at run
                # time, which keeps them from being unrolled).
                acc_l = mat_qk(acc)
                athr_l = vec_q(athr)
                nk = wp.min(TK, hi - k0)  # the best key jm < nk: it is a valid key or, if none is, 0
                for i in range(wp.min(TQ, n - q0)):
                    if (flags >> i) & 1:
                        r = tile_item(q0, tq, i, VQ, TQT)
                        jm = jms[i]
                        for s in range(nk):
                            j = (jm + s) % nk
                            a = acc_l[i, j]
                            if a >= athr_l[i]:
                                kj = tile_item(k0, tk, j, VK, TKT)
                                tr = consider_key(
                                    query,
                                    weights,
                                    keys,
                                    metric,
                                    query_db,
                                    db_start,
                                    db_count,
                                    r,
                                    kj,
                                    a,
                                    c_up,
                                    tau,
                                    thresh,
                                    slot_dist,
                                    slot_key,
                                    slot,
                                )
                                athr_l[i] = wp.max(athr_l[i], -0.5 * tr)
                athr = vec_q(athr_l)

    _tiled_kernels[config] = nearest_clip_tiled
    return nearest_clip_tiled


@wp.kernel
def merge_slots_kernel(
    # in
    slot_dist: wp.array2d[wp.float64],  # (num_queries, num_slots)
    slot_key: wp.array2d[wp.int32],  # (num_queries, num_slots)
    num_slots: int,
    query_db: wp.array[wp.int32],  # (num_queries,)
    db_count: wp.array[wp.int32],  # (num_databases,)
    active: wp.array[wp.int32],  # (num_queries,) or empty = all
    # out
    best: wp.array[wp.int32],  # (num_queries,)
    best_dist: wp.array[wp.float64],  # (num_queries,)
    faults: wp.array[wp.int32],  # (1,)
):
    i = wp.tid()
    if active.shape[0] > 0:
        if active[i] == 0:
            return
    e = wp.float64(1.0e300)
    j = int(-1)
    for s in range(num_slots):
        es = slot_dist[i, s]
        js = slot_key[i, s]
        if js >= 0 and (j < 0 or es < e or (es == e and js < j)):
            e = es
            j = js
    if db_count[query_db[i]] <= 0:
        wp.atomic_or(faults, 0, FAULT_EMPTY_DATABASE)
    best[i] = j
    best_dist[i] = e
