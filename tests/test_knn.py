import numpy as np
import pytest

from racon_warp.retrieval import nearest_clip, nearest_clip_numpy, topk_clips

from .conftest import DEVICES


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("metric", ["literal", "weighted"])
@pytest.mark.parametrize("n,m,d", [(1, 1, 1), (37, 500, 21), (256, 3000, 32), (64, 200, 128)])
def test_nearest_equals_numpy(device, metric, n, m, d):
    rng = np.random.default_rng(n * 1000 + m + d)
    q = rng.normal(size=(n, d)).astype(np.float32)
    w = rng.uniform(0.05, 3.0, size=(n, d)).astype(np.float32)
    k = rng.normal(size=(m, d)).astype(np.float32)
    ref, _ = nearest_clip_numpy(q, w, k, metric=metric)
    np.testing.assert_array_equal(nearest_clip(q, w, k, metric=metric, device=device), ref)


@pytest.mark.parametrize("device", DEVICES)
def test_per_env_databases(device):
    rng = np.random.default_rng(7)
    sizes = [300, 1, 2000, 57]
    starts = np.cumsum([0] + sizes[:-1]).astype(np.int32)
    counts = np.array(sizes, np.int32)
    d = 24
    k = rng.normal(size=(sum(sizes), d)).astype(np.float32)
    q = rng.normal(size=(500, d)).astype(np.float32)
    w = rng.uniform(0.1, 2.0, size=(500, d)).astype(np.float32)
    db = rng.integers(0, 4, size=500).astype(np.int32)
    got = nearest_clip(q, w, k, db, starts, counts, device=device)
    ref, _ = nearest_clip_numpy(q, w, k, db, starts, counts)
    np.testing.assert_array_equal(got, ref)
    assert np.all((got >= starts[db]) & (got < starts[db] + counts[db]))


@pytest.mark.parametrize("device", DEVICES)
def test_ties_go_to_the_lowest_index(device):
    k = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [0.0, 1.0]], np.float32)
    q = np.array([[1.0, 0.0], [0.0, 1.0]], np.float32)
    w = np.ones_like(q)
    np.testing.assert_array_equal(nearest_clip(q, w, k, device=device), [0, 1])


@pytest.mark.parametrize("device", DEVICES)
def test_topk_sorted_and_matching_numpy(device):
    rng = np.random.default_rng(9)
    q = rng.normal(size=(50, 16)).astype(np.float32)
    w = rng.uniform(0.5, 1.5, size=(50, 16)).astype(np.float32)
    k = rng.normal(size=(400, 16)).astype(np.float32)
    top, dist = topk_clips(q, w, k, 8, device=device)
    Q = (w * q).astype(np.float32).astype(np.float64)
    full = ((Q[:, None, :] - k[None].astype(np.float64)) ** 2).sum(-1)
    np.testing.assert_array_equal(top, np.argsort(full, axis=1, kind="stable")[:, :8])
    assert np.all(np.diff(dist, axis=1) >= 0)
    np.testing.assert_array_equal(top[:, 0], nearest_clip(q, w, k, device=device))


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
        nearest_clip(q, w, np.zeros((3, 8), np.float32), np.zeros(4, np.int32), np.array([0, 3], np.int32), np.array([3, 0], np.int32))
    with pytest.raises(ValueError, match="k must be in 1..8"):
        topk_clips(q, w, np.zeros((3, 8), np.float32), 9)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("noise", [0.0, 1e-7, 1e-6])
def test_near_ties_are_resolved_exactly(device, noise):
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
    acc = np.zeros((64, len(keys)), np.float32)
    for k in range(d):
        diff = (q[:, k, None] - keys[None, :, k]).astype(np.float32)
        acc = (acc + diff * diff).astype(np.float32)
    assert (acc.argmin(1) != ref).any(), "the case must defeat a float32-only scan"
    np.testing.assert_array_equal(nearest_clip(q, w, keys, device=device), ref)
