import numpy as np
import pytest
import warp as wp

from racon_warp.retrieval import NearestClip, nearest_clip, nearest_clip_numpy

from ..conftest import CUDA, DEVICES

# Every search path must return the float64 argmin of the contract, ties to the lowest index.
BACKENDS = ["tiled", "torch", "scan"]


def float32_scan(q, w, keys, metric="literal"):
    """What a float32-only scan picks (to show that a case defeats it)."""
    Q = (w * q).astype(np.float32) if metric == "literal" else q
    acc = np.zeros((len(q), len(keys)), np.float32)
    for d in range(q.shape[1]):
        diff = (Q[:, d, None] - keys[None, :, d]).astype(np.float32)
        sq = diff * diff if metric == "literal" else w[:, d, None] * diff * diff
        acc = (acc + sq).astype(np.float32)
    return acc.argmin(1)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("metric", ["literal", "weighted"])
@pytest.mark.parametrize(
    "n,m,d", [(1, 1, 1), (37, 500, 21), (256, 3000, 32), (64, 200, 128), (300, 2100, 32), (64, 200, 70)]
)
def test_nearest_equals_numpy(device, backend, metric, n, m, d):
    rng = np.random.default_rng(n * 1000 + m + d)
    q = rng.normal(size=(n, d)).astype(np.float32)
    w = rng.uniform(0.05, 3.0, size=(n, d)).astype(np.float32)
    k = rng.normal(size=(m, d)).astype(np.float32)
    ref, _ = nearest_clip_numpy(q, w, k, metric=metric)
    np.testing.assert_array_equal(nearest_clip(q, w, k, metric=metric, device=device, backend=backend), ref)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize(
    "tile,threads", [((1, 1), (16, 16)), ((2, 8), (8, 16)), ((4, 4), (16, 8)), ((8, 2), (16, 16)), ((8, 8), (8, 16))]
)
def test_every_tile_shape_is_exact(device, tile, threads):
    # register blocks packed by 1, 2 and 4 items, on each block of threads the benchmark may
    # pick; the literal metric's 24 features keep the query tile resident, the weighted metric's
    # 48 columns reload it per chunk. 150 queries span several query blocks but for (8, x) on 16
    # query threads; three blocks share each query block's keys (a slot per split and key
    # thread). Two databases, the second starting at key 301, which no packed vector begins at:
    # the key tiles of a query block searching it alone (the last queries) start at the vector
    # holding key 301.
    rng = np.random.default_rng(sum(tile) + threads[0])
    n, m, d = 150, 700, 24
    q = rng.normal(size=(n, d)).astype(np.float32)
    w = rng.uniform(0.5, 2.0, size=(n, d)).astype(np.float32)
    k = rng.normal(size=(m, d)).astype(np.float32)
    db, starts, counts = (
        (np.arange(n) >= 20).astype(np.int32),
        np.array([0, 301], np.int32),
        np.array([301, m - 301], np.int32),
    )
    dev = wp.get_device(device)
    for metric in ("literal", "weighted"):
        nn = NearestClip(n, d, dev, metric, backend="tiled", tile=tile, threads=threads, num_splits=3)
        arr = lambda x, t=float: wp.array(x, dtype=t, device=dev)  # noqa: E731
        best = nn.search(arr(q), arr(w), arr(k), arr(db, wp.int32), arr(starts, wp.int32), arr(counts, wp.int32))
        ref, dist = nearest_clip_numpy(q, w, k, db, starts, counts, metric=metric)
        np.testing.assert_array_equal(best.numpy(), ref)
        np.testing.assert_array_equal(nn.best_dist.numpy(), dist)  # the exact distance, bit for bit


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("metric", ["literal", "weighted"])
def test_per_env_databases(device, backend, metric):
    rng = np.random.default_rng(7)
    sizes = [300, 1, 2000, 57]
    starts = np.cumsum([0] + sizes[:-1]).astype(np.int32)
    counts = np.array(sizes, np.int32)
    d = 24
    k = rng.normal(size=(sum(sizes), d)).astype(np.float32)
    q = rng.normal(size=(500, d)).astype(np.float32)
    w = rng.uniform(0.1, 2.0, size=(500, d)).astype(np.float32)
    db = rng.integers(0, 4, size=500).astype(np.int32)
    got = nearest_clip(q, w, k, db, starts, counts, metric=metric, device=device, backend=backend)
    ref, _ = nearest_clip_numpy(q, w, k, db, starts, counts, metric=metric)
    np.testing.assert_array_equal(got, ref)
    assert np.all((got >= starts[db]) & (got < starts[db] + counts[db]))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("backend", BACKENDS)
def test_masked_queries_keep_their_result(device, backend):
    rng = np.random.default_rng(5)
    n, m, d = 200, 900, 16
    dev = wp.get_device(device)
    q = rng.normal(size=(n, d)).astype(np.float32)
    w = rng.uniform(0.5, 2.0, size=(n, d)).astype(np.float32)
    k = rng.normal(size=(m, d)).astype(np.float32)
    starts, counts = np.array([0, 400], np.int32), np.array([400, 500], np.int32)
    db = rng.integers(0, 2, size=n).astype(np.int32)
    active = (rng.uniform(size=n) < 0.3).astype(np.int32)
    arr = lambda x, t=float: wp.array(x, dtype=t, device=dev)  # noqa: E731
    nn = NearestClip(n, d, dev, backend=backend)
    nn.best.fill_(-7)
    nn.search(
        arr(q), arr(w), arr(k), arr(db, wp.int32), arr(starts, wp.int32), arr(counts, wp.int32), arr(active, wp.int32)
    )
    ref, _ = nearest_clip_numpy(q, w, k, db, starts, counts)
    got = nn.best.numpy()
    np.testing.assert_array_equal(got[active == 1], ref[active == 1])
    assert np.all(got[active == 0] == -7)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("backend", BACKENDS)
def test_ties_go_to_the_lowest_index(device, backend):
    k = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [0.0, 1.0]], np.float32)
    q = np.array([[1.0, 0.0], [0.0, 1.0]], np.float32)
    w = np.ones_like(q)
    np.testing.assert_array_equal(nearest_clip(q, w, k, device=device, backend=backend), [0, 1])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("metric", ["literal", "weighted"])
def test_ties_across_tiles_and_splits(device, backend, metric):
    # 60 distinct keys, each repeated 40 times in shuffled order: the copies of a query's nearest
    # key fall in different key tiles, threads and splits, and the lowest index must win.
    rng = np.random.default_rng(3)
    d = 12
    distinct = rng.normal(size=(60, d)).astype(np.float32)
    k = distinct[rng.permutation(np.repeat(np.arange(60), 40))]
    q = (distinct[rng.integers(0, 60, 100)] + rng.normal(0, 0.3, (100, d))).astype(np.float32)
    w = rng.uniform(0.5, 2.0, size=(100, d)).astype(np.float32)
    ref, _ = nearest_clip_numpy(q, w, k, metric=metric)
    np.testing.assert_array_equal(nearest_clip(q, w, k, metric=metric, device=device, backend=backend), ref)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("splits", [1, 3, 40])
def test_key_splits_merge_exactly(device, splits):
    # several blocks share a query block's keys (split s takes key tiles s, s + S, ...); 40 splits
    # leave most blocks without a tile. Duplicated keys make the merge decide ties.
    rng = np.random.default_rng(23)
    n, d = 90, 10
    distinct = rng.normal(size=(50, d)).astype(np.float32)
    k = distinct[rng.permutation(np.repeat(np.arange(50), 30))]
    q = rng.normal(size=(n, d)).astype(np.float32)
    w = rng.uniform(0.5, 2.0, size=(n, d)).astype(np.float32)
    dev = wp.get_device(device)
    arr = lambda x, t=float: wp.array(x, dtype=t, device=dev)  # noqa: E731
    for metric in ("literal", "weighted"):
        nn = NearestClip(n, d, dev, metric, backend="tiled", tile=(4, 4), num_splits=splits)
        nn.search(
            arr(q),
            arr(w),
            arr(k),
            arr(np.zeros(n, np.int32), wp.int32),
            arr(np.zeros(1, np.int32), wp.int32),
            arr(np.array([len(k)], np.int32), wp.int32),
        )
        ref, _ = nearest_clip_numpy(q, w, k, metric=metric)
        np.testing.assert_array_equal(nn.best.numpy(), ref)


def test_bad_input_is_refused():
    q = np.zeros((4, 8), np.float32)
    w = np.ones((4, 8), np.float32)
    with pytest.raises(ValueError, match=r"keys must have shape \(num_keys, 8\)"):
        nearest_clip(q, w, np.zeros((10, 7), np.float32))
    with pytest.raises(ValueError, match="empty"):
        nearest_clip(q, w, np.zeros((0, 8), np.float32))
    with pytest.raises(ValueError, match="NaN"):
        nearest_clip(q, np.full((4, 8), np.nan, np.float32), np.zeros((3, 8), np.float32))
    with pytest.raises(ValueError, match="> 0"):
        nearest_clip(q, np.zeros((4, 8), np.float32), np.zeros((3, 8), np.float32))
    with pytest.raises(ValueError, match="database 1 is empty"):
        nearest_clip(
            q,
            w,
            np.zeros((3, 8), np.float32),
            np.zeros(4, np.int32),
            np.array([0, 3], np.int32),
            np.array([3, 0], np.int32),
        )
    with pytest.raises(ValueError, match="backend must be one of auto, tiled, torch, scan, got 'gpu'"):
        NearestClip(4, 8, "cpu", backend="gpu")
    with pytest.raises(ValueError, match="feat_dim must be in 1..1024"):
        NearestClip(4, 2000, "cpu")
    nn = NearestClip(4, 8, "cpu")
    with pytest.raises(
        ValueError, match=r"queries must have shape \(4, 8\) \(this NearestClip's batch\), got \(5, 8\)"
    ):
        five = wp.zeros((5, 8), dtype=float)
        nn.search(
            five,
            five,
            wp.zeros((3, 8), dtype=float),
            wp.zeros(5, dtype=wp.int32),
            wp.zeros(1, dtype=wp.int32),
            wp.full(1, 3, dtype=wp.int32),
        )
    with pytest.raises(ValueError, match=r"tile must be \(rows, keys\) per thread from 1, 2, 4, 8, got \(3, 8\)"):
        NearestClip(4, 8, "cpu", tile=(3, 8))
    with pytest.raises(
        ValueError, match=r"threads must be \(queries, keys\) threads per block from .*\(16, 16\).*, got \(32, 8\)"
    ):
        NearestClip(4, 8, "cpu", threads=(32, 8))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("noise", [0.0, 1e-7, 1e-6])
def test_near_ties_are_resolved_exactly(device, backend, noise):
    # Keys on a sphere around the queries: their distances differ by less than float32 rounding,
    # so a float32-only scan picks the wrong key for most queries (64, 53 and 11 of 64 here).
    rng = np.random.default_rng(11)
    d = 32
    u = rng.normal(size=(5000, d))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    c = rng.normal(size=d)
    keys = (c + 2.0 * u).astype(np.float32)
    q = (np.repeat(c[None], 64, 0) + rng.normal(0, noise, (64, d))).astype(np.float32)
    w = np.ones((64, d), np.float32)
    ref, _ = nearest_clip_numpy(q, w, keys)
    assert (float32_scan(q, w, keys) != ref).any(), "the case must defeat a float32-only scan"
    np.testing.assert_array_equal(nearest_clip(q, w, keys, device=device, backend=backend), ref)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("backend", ["tiled", "torch"])
@pytest.mark.parametrize("metric", ["literal", "weighted"])
def test_cancellation_in_the_expansion_is_bounded(device, backend, metric):
    # Everything sits near a far-away centre: ||x||^2 + ||k||^2 - 2 x.k cancels ~9 digits, so the
    # float32 expansion alone cannot order the keys; the bound must widen and the exact check decide.
    rng = np.random.default_rng(13)
    d = 16
    centre = rng.normal(size=d) * 300.0
    keys = (centre + rng.normal(0, 1e-2, (1500, d))).astype(np.float32)
    q = (centre + rng.normal(0, 1e-2, (40, d))).astype(np.float32)
    w = rng.uniform(0.5, 2.0, size=(40, d)).astype(np.float32) if metric == "weighted" else np.ones((40, d), np.float32)
    ref, _ = nearest_clip_numpy(q, w, keys, metric=metric)
    np.testing.assert_array_equal(nearest_clip(q, w, keys, metric=metric, device=device, backend=backend), ref)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("backend", BACKENDS)
def test_policy_weight_range(device, backend):
    # weighted metric with weights across the policy clamp range [1e-3, 1e3]
    rng = np.random.default_rng(17)
    n, m, d = 80, 1200, 21
    q = rng.normal(size=(n, d)).astype(np.float32)
    w = (10.0 ** rng.uniform(-3, 3, size=(n, d))).astype(np.float32)
    k = rng.normal(size=(m, d)).astype(np.float32)
    ref, _ = nearest_clip_numpy(q, w, k, metric="weighted")
    np.testing.assert_array_equal(nearest_clip(q, w, k, metric="weighted", device=device, backend=backend), ref)


def test_cooperative_cpu_blocks():
    # With wp.config.enable_cpu_blocks a CPU block runs all 256 threads (as fibers) and tile_load
    # is shared among them, as on a GPU: the same kernel must give the same exact answer.
    rng = np.random.default_rng(19)
    n, m, d = 140, 900, 20
    q = rng.normal(size=(n, d)).astype(np.float32)
    w = rng.uniform(0.5, 2.0, size=(n, d)).astype(np.float32)
    k = rng.normal(size=(m, d)).astype(np.float32)
    old = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = True
    try:
        for metric in ("literal", "weighted"):
            ref, _ = nearest_clip_numpy(q, w, k, metric=metric)
            np.testing.assert_array_equal(nearest_clip(q, w, k, metric=metric, device="cpu", backend="tiled"), ref)
    finally:
        wp.config.enable_cpu_blocks = old


@CUDA
@pytest.mark.parametrize("metric", ["literal", "weighted"])
def test_tiled_search_is_capturable(metric):
    # Only CUDA rejects host syncs and allocations during graph capture: the whole search (query
    # features, block ranges, scan, merge) must replay from a graph, with new queries each time.
    rng = np.random.default_rng(29)
    n, m, d = 300, 5000, 21
    dev = wp.get_device("cuda:0")
    k = rng.normal(size=(m, d)).astype(np.float32)
    starts, counts = np.array([0, 1000], np.int32), np.array([1000, 4000], np.int32)
    db = rng.integers(0, 2, size=n).astype(np.int32)
    arr = lambda x, t=float: wp.array(x, dtype=t, device=dev)  # noqa: E731
    q, w = arr(np.zeros((n, d), np.float32)), arr(np.ones((n, d), np.float32))
    keys, qdb, st, ct = arr(k), arr(db, wp.int32), arr(starts, wp.int32), arr(counts, wp.int32)
    nn = NearestClip(n, d, dev, metric, backend="tiled")
    nn.search(q, w, keys, qdb, st, ct)
    with wp.ScopedCapture(device=dev) as capture:
        nn.search(q, w, keys, qdb, st, ct)
    for _ in range(2):
        qn = rng.normal(size=(n, d)).astype(np.float32)
        wn = rng.uniform(0.5, 2.0, size=(n, d)).astype(np.float32)
        q.assign(qn)
        w.assign(wn)
        wp.capture_launch(capture.graph)
        ref, _ = nearest_clip_numpy(qn, wn, k, db, starts, counts, metric=metric)
        np.testing.assert_array_equal(nn.best.numpy(), ref)


def test_bench_knn_reports_an_exact_search_on_cpu():
    """`racon bench knn`'s record on CPU: the torch path, exact on every query, timed, with the
    torch baseline beside it (the per-kernel GPU times exist on CUDA only)."""
    from racon_warp.retrieval.bench import bench_knn

    r = bench_knn(64, 500, 8, device="cpu", repeats=1)
    assert r["backend"] == "torch" and r["agree"] == 1.0 and r["warp_ms"] > 0 and r["torch_ms"] > 0
    assert "kernels_ms" not in r


def test_kernel_names_lose_warp_hash_and_suffix():
    from racon_warp.retrieval.bench import kernel_name

    assert kernel_name("merge_slots_kernel_1a2b3c4d_cuda_kernel_forward") == "merge_slots_kernel"
    assert (
        kernel_name("nearest_clip_tiled_kernel__locals__nearest_clip_tiled_543fa75_cuda_kernel_forward")
        == "nearest_clip_tiled_kernel__locals__nearest_clip_tiled"
    )
    assert kernel_name("tile_query_features_kernel") == "tile_query_features_kernel"


def test_kernel_shapes_parse_and_print_alike():
    # `bench_knn.py --tiles` and `profile_knn.py --tile` read shapes as the records print them
    from racon_warp.retrieval.bench import TILES_CUDA, parse_shape, shape_name

    assert parse_shape("8x8") == ((8, 8), (16, 16))
    assert parse_shape("4x8/8x16") == ((4, 8), (8, 16))
    assert all(parse_shape(shape_name(*shape)) == shape for shape in TILES_CUDA)
    for bad in ("8x8/8", "8x8/8x16/2", "axb", "8"):
        with pytest.raises(ValueError, match=r"a kernel shape is QxK or QxK/TQxTK"):
            parse_shape(bad)
