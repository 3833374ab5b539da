"""Batched exact nearest-clip search: host validation, then the Warp kernels.

Shapes: queries and weights (num_queries, feat_dim); keys (num_keys, feat_dim), every database
back to back; ``db_start``/``db_count`` (num_databases,) give each database's key range; and
``query_db`` (num_queries,) the database each query searches. All float32/int32 Warp arrays on
one device. Indices returned are global key indices (subtract ``db_start`` for a clip id).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from . import kernels

METRICS = {"literal": 0, "weighted": 1}


class RetrievalFault(RuntimeError):
    """A kernel reported a fault flag (e.g. an empty database range)."""


def validate(queries, weights, keys, query_db, db_start, db_count) -> None:
    """Host-side checks before any launch; messages name the expected shapes."""
    n, d = queries.shape
    if keys.ndim != 2 or keys.shape[1] != d:
        raise ValueError(f"keys must have shape (num_keys, {d}) to match queries (num_queries, {d}), got {tuple(keys.shape)}")
    if weights.shape != (n, d):
        raise ValueError(f"weights must have shape ({n}, {d}), got {tuple(weights.shape)}")
    if query_db.shape != (n,):
        raise ValueError(f"query_db must have shape ({n},), got {tuple(query_db.shape)}")
    if db_start.shape != db_count.shape:
        raise ValueError(f"db_start {tuple(db_start.shape)} and db_count {tuple(db_count.shape)} must match")
    if keys.shape[0] == 0:
        raise ValueError("the key table is empty: a database needs at least one clip")


def check_weights(weights: np.ndarray) -> None:
    """User-given weights must be finite and > 0 (policy weights are clamped instead)."""
    w = np.asarray(weights)
    if not np.isfinite(w).all():
        raise ValueError("retrieval weights contain NaN or inf")
    if (w <= 0).any():
        raise ValueError(f"retrieval weights must be > 0, got a minimum of {w.min()}")


def check_ranges(db_start: np.ndarray, db_count: np.ndarray, num_keys: int) -> None:
    if (db_count <= 0).any():
        raise ValueError(f"database {int(np.argmax(db_count <= 0))} is empty")
    if (db_start < 0).any() or (db_start + db_count > num_keys).any():
        raise ValueError(f"database ranges exceed the key table of {num_keys} keys")


class NearestClip:
    """Reusable buffers for one batch size; call :meth:`search` every retrieval event.

    ``search`` launches two kernels and no host sync, so it can sit inside a captured graph.
    Call :meth:`check_faults` once per iteration (it syncs) to surface kernel fault flags.
    """

    def __init__(self, num_queries: int, feat_dim: int, device=None, metric: str = "literal"):
        if metric not in METRICS:
            raise ValueError(f"metric must be one of {', '.join(METRICS)}, got {metric!r}")
        self.metric = METRICS[metric]
        self.device = wp.get_device(device)
        self.weighted_query = wp.empty((num_queries, feat_dim), dtype=float, device=self.device)
        self.best = wp.empty(num_queries, dtype=wp.int32, device=self.device)
        self.best_dist = wp.empty(num_queries, dtype=wp.float64, device=self.device)
        self.faults = wp.zeros(1, dtype=wp.int32, device=self.device)
        self._all = wp.empty(0, dtype=wp.int32, device=self.device)

    def search(self, queries, weights, keys, query_db, db_start, db_count, active=None) -> wp.array:
        """Nearest key per query, int32 (num_queries,); only where ``active`` (int32) is non-zero."""
        validate(queries, weights, keys, query_db, db_start, db_count)
        if active is None:
            active = self._all
        query = queries
        if self.metric == METRICS["literal"]:
            wp.launch(kernels.weight_query_kernel, dim=queries.shape, inputs=[queries, weights], outputs=[self.weighted_query], device=self.device)
            query = self.weighted_query
        wp.launch(
            kernels.nearest_clip_kernel,
            dim=queries.shape[0],
            inputs=[query, weights, keys, query_db, db_start, db_count, self.metric, active],
            outputs=[self.best, self.best_dist, self.faults],
            device=self.device,
        )
        return self.best

    def check_faults(self) -> None:
        flags = int(self.faults.numpy()[0])
        if flags & int(kernels.FAULT_EMPTY_DATABASE):
            self.faults.zero_()
            raise RetrievalFault("a query searched an empty database range (result -1)")


def _host_inputs(queries, weights, keys, query_db, db_start, db_count):
    """numpy inputs -> validated float32/int32 arrays (defaults: one database of all keys)."""
    queries = np.asarray(queries, dtype=np.float32)
    weights = np.asarray(weights, dtype=np.float32)
    keys = np.asarray(keys, dtype=np.float32)
    if queries.ndim != 2:
        raise ValueError(f"queries must have shape (num_queries, feat_dim), got {queries.shape}")
    n = len(queries)
    query_db = np.zeros(n, np.int32) if query_db is None else np.asarray(query_db, np.int32)
    db_start = np.zeros(1, np.int32) if db_start is None else np.asarray(db_start, np.int32)
    db_count = np.array([len(keys)], np.int32) if db_count is None else np.asarray(db_count, np.int32)
    validate(queries, weights, keys, query_db, db_start, db_count)
    check_weights(weights)
    check_ranges(db_start, db_count, len(keys))
    if (query_db < 0).any() or (query_db >= len(db_start)).any():
        raise ValueError(f"query_db must index one of {len(db_start)} databases")
    return queries, weights, keys, query_db, db_start, db_count


def nearest_clip(queries, weights, keys, query_db=None, db_start=None, db_count=None, metric="literal", device=None) -> np.ndarray:
    """One-shot convenience on numpy inputs; returns global key indices (num_queries,)."""
    queries, weights, keys, query_db, db_start, db_count = _host_inputs(queries, weights, keys, query_db, db_start, db_count)
    dev = wp.get_device(device)
    arr = lambda x, t: wp.array(x, dtype=t, device=dev)  # noqa: E731
    nn = NearestClip(len(queries), queries.shape[1], dev, metric)
    out = nn.search(arr(queries, float), arr(weights, float), arr(keys, float), arr(query_db, wp.int32), arr(db_start, wp.int32), arr(db_count, wp.int32))
    return out.numpy()


def topk_clips(queries, weights, keys, k: int, query_db=None, db_start=None, db_count=None, metric="literal", device=None):
    """The k <= 8 nearest keys per query with squared distances, nearest first."""
    if not 1 <= k <= kernels.TOPK_MAX:
        raise ValueError(f"k must be in 1..{kernels.TOPK_MAX}, got {k}")
    queries, weights, keys, query_db, db_start, db_count = _host_inputs(queries, weights, keys, query_db, db_start, db_count)
    n = len(queries)
    dev = wp.get_device(device)
    m = METRICS[metric]
    q = (weights * queries).astype(np.float32) if m == 0 else queries
    top = wp.empty((n, k), dtype=wp.int32, device=dev)
    dist = wp.empty((n, k), dtype=wp.float64, device=dev)
    arr = lambda x, t: wp.array(x, dtype=t, device=dev)  # noqa: E731
    wp.launch(
        kernels.topk_clips_kernel,
        dim=n,
        inputs=[arr(q, float), arr(weights, float), arr(keys, float), arr(query_db, wp.int32), arr(db_start, wp.int32), arr(db_count, wp.int32), m, k],
        outputs=[top, dist],
        device=dev,
    )
    return top.numpy(), dist.numpy()


def nearest_clip_numpy(queries, weights, keys, query_db=None, db_start=None, db_count=None, metric="literal"):
    """Reference: float32 difference, float64 squares summed in feature order, lowest index on ties."""
    queries = np.asarray(queries, np.float32)
    weights = np.asarray(weights, np.float32)
    keys = np.asarray(keys, np.float32)
    q = (weights * queries).astype(np.float32) if metric == "literal" else queries
    n = len(q)
    query_db = np.zeros(n, np.int32) if query_db is None else query_db
    db_start = np.zeros(1, np.int32) if db_start is None else db_start
    db_count = np.array([len(keys)], np.int32) if db_count is None else db_count
    out = np.empty(n, np.int64)
    dists = np.empty(n)
    for db in np.unique(query_db):
        rows = np.flatnonzero(query_db == db)
        k = keys[db_start[db] : db_start[db] + db_count[db]]
        acc = np.zeros((len(rows), len(k)))
        for d in range(q.shape[1]):
            diff = (q[rows, d, None] - k[None, :, d]).astype(np.float32).astype(np.float64)
            acc += weights[rows, d, None].astype(np.float64) * (diff * diff) if metric == "weighted" else diff * diff
        out[rows] = acc.argmin(axis=1) + db_start[db]
        dists[rows] = acc.min(axis=1)
    return out, dists
