"""Batched exact nearest-clip search: host validation, then the Warp kernels.

Shapes: queries and weights (num_queries, feat_dim); keys (num_keys, feat_dim), every database
back to back; ``db_start``/``db_count`` (num_databases,) give each database's key range; and
``query_db`` (num_queries,) the database each query searches. All float32/int32 Warp arrays on
one device. Indices returned are global key indices (subtract ``db_start`` for a clip id).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..errors import RaconError
from ..options import Metric, choices
from . import kernels

METRICS = {name: code for code, name in enumerate(choices(Metric))}


class RetrievalFault(RuntimeError):
    """A kernel reported a fault flag (e.g. an empty database range)."""


def validate(queries, weights, keys, query_db, db_start, db_count) -> None:
    """Host-side checks before any launch; messages name the expected shapes."""
    n, d = queries.shape
    if keys.ndim != 2 or keys.shape[1] != d:
        raise ValueError(
            f"keys must have shape (num_keys, {d}) to match queries (num_queries, {d}), got {tuple(keys.shape)}"
        )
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


BACKENDS = ("auto", "tiled", "torch", "scan")
TORCH_QUERY_BLOCK = 512
"""Queries per block of the CPU torch path."""
TORCH_KEY_BLOCK = 1024
"""Keys per block of the CPU torch path (512 x 1024 float32 = 2 MiB, cache-resident)."""


def _torch_exact(query, weights, keys, rows, cols, metric: int):
    """The contract's exact distance of pairs (rows[c], cols[c]): float32 differences, float64
    squares, summed in feature order (bit-identical to :func:`nearest_clip_numpy`)."""
    import torch  # noqa: PLC0415

    acc = torch.zeros(len(rows), dtype=torch.float64, device=query.device)
    for d in range(query.shape[1]):
        diff = (query[rows, d] - keys[cols, d]).double()
        sq = diff * diff
        if metric == METRICS["weighted"]:
            sq = weights[rows, d].double() * sq
        acc += sq
    return acc


def _torch_scale(query, weights, keys, rows, cols, metric: int):
    """S of the rounding bound (as in kernels.compare_exactly) for pairs (rows[c], cols[c])."""
    q = query[rows].double()
    k = keys[cols].double()
    t = q * q + k * k
    if metric == METRICS["weighted"]:
        t = weights[rows].double() * t
    return t.sum(1)


def _packed(a: wp.array) -> wp.array:
    """The (width, vectors, V) float array ``a`` seen as (width, vectors) vectors of V floats (an
    alias; ``array.view`` keeps a third dimension for V = 1)."""
    view = wp.array(ptr=a.ptr, dtype=wp.types.vector(a.shape[2], float), shape=a.shape[:2], device=a.device)
    view._ref = a  # the view keeps its memory alive, as Warp's own views do
    return view


class NearestClip:
    """Reusable buffers for one batch size; call :meth:`search` every retrieval event.

    Backends: ``"tiled"`` (the tiled Warp kernel, the default on CUDA; no host sync, so
    :meth:`search` can sit inside a captured graph once :meth:`prepare_keys` has run),
    ``"torch"`` (the default on CPU, where a Warp launch runs on one thread: blocked float32
    matmuls on every core with the same float64 re-check; syncs) and ``"scan"`` (the one-thread-
    per-query reference kernel). All return the exact float64 argmin, ties to the lowest index.
    Call :meth:`check_faults` once per iteration (it syncs) to surface kernel fault flags.

    ``tile`` is the tiled kernel's register block (queries, keys) per thread, ``threads`` its
    block of threads (queries, keys; one of ``kernels.THREAD_GRIDS``); ``num_splits`` the number
    of blocks sharing one query block's keys (None: about four blocks per multiprocessor on
    CUDA, 1 on CPU). Feature widths up to ``kernels.CHUNK`` (D <= 32 for the literal metric)
    keep each block's query tile in shared memory for the whole scan.
    """

    def __init__(
        self,
        num_queries: int,
        feat_dim: int,
        device=None,
        metric: str = "literal",
        backend: str = "auto",
        tile: tuple[int, int] = (8, 8),
        threads: tuple[int, int] = (16, 16),
        num_splits: int | None = None,
    ):
        if metric not in METRICS:
            raise RaconError(f"metric must be one of {', '.join(METRICS)}, got {metric!r}")
        if backend not in BACKENDS:
            raise RaconError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
        if not 1 <= feat_dim <= kernels.MAX_FEAT_DIM:
            raise RaconError(
                f"feat_dim must be in 1..{kernels.MAX_FEAT_DIM} (the rounding bound's range), got {feat_dim}"
            )
        if tile[0] not in (1, 2, 4, 8) or tile[1] not in (1, 2, 4, 8):
            raise RaconError(f"tile must be (rows, keys) per thread from 1, 2, 4, 8, got {tile}")
        if tuple(threads) not in kernels.THREAD_GRIDS:
            raise RaconError(
                f"threads must be (queries, keys) threads per block from {kernels.THREAD_GRIDS}, got {threads}"
            )
        self.metric = METRICS[metric]
        self.device = wp.get_device(device)
        self.backend = ("tiled" if self.device.is_cuda else "torch") if backend == "auto" else backend
        if num_splits is not None and num_splits < 1:
            raise RaconError(f"num_splits must be >= 1 or None (automatic), got {num_splits}")
        self.num_queries, self.feat_dim, self.tile, self.threads, self.num_splits = (
            num_queries,
            feat_dim,
            tile,
            tuple(threads),
            num_splits,
        )
        self.weighted_query = wp.empty((num_queries, feat_dim), dtype=float, device=self.device)
        self.best = wp.empty(num_queries, dtype=wp.int32, device=self.device)
        """Global key index of each query's nearest key, int32 (num_queries,); -1 if none."""
        self.best_dist = wp.empty(num_queries, dtype=wp.float64, device=self.device)
        """Its exact squared distance, float64 (num_queries,)."""
        self.faults = wp.zeros(1, dtype=wp.int32, device=self.device)
        self._all = wp.empty(0, dtype=wp.int32, device=self.device)
        self._prepared = None
        if self.backend == "tiled":
            width = feat_dim * (2 if self.metric == METRICS["weighted"] else 1)
            self._kernel = kernels.nearest_clip_tiled_kernel(
                *tile, threads=self.threads, resident=width <= kernels.CHUNK
            )
            self._block_queries = tile[0] * self.threads[0]
            self._num_qblocks = (num_queries + self._block_queries - 1) // self._block_queries
            # query-side features, transposed and packed (see kernels.py): written as floats
            # (width, vectors, V), read by the scan as vectors (width, vectors); zeros past the
            # last query
            vq = kernels.pack_width(tile[0])
            self._x = wp.zeros((width, (num_queries + vq - 1) // vq, vq), dtype=float, device=self.device)
            self._x_packed = _packed(self._x)
            self._h = wp.empty(num_queries, dtype=float, device=self.device)
            self._thresh = wp.empty(num_queries, dtype=float, device=self.device)
            self._block_lo = wp.empty(self._num_qblocks, dtype=wp.int32, device=self.device)
            self._block_hi = wp.empty(self._num_qblocks, dtype=wp.int32, device=self.device)

    # -- key table --------------------------------------------------------------------------
    def prepare_keys(self, keys: wp.array) -> None:
        """Precompute the key-side features of ``keys`` (allocates: call before graph capture,
        again after the key table changes)."""
        if keys.ndim != 2 or keys.shape[1] != self.feat_dim:
            raise ValueError(f"keys must have shape (num_keys, {self.feat_dim}), got {tuple(keys.shape)}")
        if self.backend == "tiled":
            m, dev = keys.shape[0], self.device
            vk = kernels.pack_width(self.tile[1])
            y = wp.zeros(
                (self._kernel_width(), (m + vk - 1) // vk, vk), dtype=float, device=dev
            )  # zeros past the last key
            g = wp.empty(m, dtype=float, device=dev)
            rho = kernels.rho_lo(self.feat_dim)
            wp.launch(
                kernels.tile_key_features_kernel, dim=m, inputs=[keys, self.metric, rho], outputs=[y, g], device=dev
            )
            block_keys = self.tile[1] * self.threads[1]
            splits = 1
            if self.num_splits is not None:
                splits = self.num_splits
            elif dev.is_cuda:
                # about four blocks per multiprocessor, no more splits than key tiles
                splits = max(
                    1,
                    min(
                        (4 * dev.sm_count + self._num_qblocks - 1) // self._num_qblocks,
                        (m + block_keys - 1) // block_keys,
                        256,
                    ),
                )
            slots = splits * self.threads[1]
            self._prepared = {
                "keys": keys, "ptr": keys.ptr, "shape": keys.shape, "y": y, "y_packed": _packed(y), "g": g, "splits": splits,
                "slot_dist": wp.empty((self.num_queries, slots), dtype=wp.float64, device=dev),
                "slot_key": wp.empty((self.num_queries, slots), dtype=wp.int32, device=dev),
            }  # fmt: skip
        else:
            self._prepared = {"keys": keys, "ptr": keys.ptr, "shape": keys.shape}

    def _kernel_width(self) -> int:
        return self.feat_dim * (2 if self.metric == METRICS["weighted"] else 1)

    def _ensure_prepared(self, keys) -> dict:
        p = self._prepared
        if p is None or p["ptr"] != keys.ptr or p["shape"] != keys.shape:
            self.prepare_keys(keys)
        return self._prepared

    # -- search -----------------------------------------------------------------------------
    def _check_batch(self, queries) -> None:
        """The buffers are sized for one batch: a search of another shape would read past them."""
        if tuple(queries.shape) != (self.num_queries, self.feat_dim):
            raise ValueError(
                f"queries must have shape ({self.num_queries}, {self.feat_dim}) (this NearestClip's batch), got {tuple(queries.shape)}"
            )

    def search(self, queries, weights, keys, query_db, db_start, db_count, active=None) -> wp.array:
        """Nearest key per query, int32 (num_queries,); only where ``active`` (int32) is non-zero.
        ``queries`` are raw: METRIC_LITERAL searches with Q = weights * queries."""
        validate(queries, weights, keys, query_db, db_start, db_count)
        self._check_batch(queries)
        query = queries
        if self.metric == METRICS["literal"]:
            wp.launch(
                kernels.weight_query_kernel,
                dim=queries.shape,
                inputs=[queries, weights],
                outputs=[self.weighted_query],
                device=self.device,
            )
            query = self.weighted_query
        return self.search_weighted(query, weights, keys, query_db, db_start, db_count, active)

    def search_weighted(self, query, weights, keys, query_db, db_start, db_count, active=None) -> wp.array:
        """As :meth:`search`, with ``query`` already Q = w * q for METRIC_LITERAL (q for
        METRIC_WEIGHTED)."""
        self._check_batch(query)
        if active is None:
            active = self._all
        if self.backend == "scan":
            wp.launch(
                kernels.nearest_clip_kernel,
                dim=query.shape[0],
                inputs=[query, weights, keys, query_db, db_start, db_count, self.metric, active],
                outputs=[self.best, self.best_dist, self.faults],
                device=self.device,
            )
        elif self.backend == "torch":
            self._ensure_prepared(keys)
            self._search_torch(query, weights, keys, query_db, db_start, db_count, active)
        else:
            self._search_tiled(query, weights, keys, query_db, db_start, db_count, active, self._ensure_prepared(keys))
        return self.best

    def _search_tiled(self, query, weights, keys, query_db, db_start, db_count, active, p) -> None:
        dev, n = self.device, query.shape[0]
        rho = kernels.rho_lo(self.feat_dim)
        wp.launch(
            kernels.tile_query_features_kernel,
            dim=n,
            inputs=[query, weights, self.metric, rho],
            outputs=[self._x, self._h, self._thresh],
            device=dev,
        )
        wp.launch(
            kernels.query_block_range_kernel,
            dim=self._num_qblocks,
            inputs=[query_db, db_start, db_count, active, self._block_queries],
            outputs=[self._block_lo, self._block_hi],
            device=dev,
        )
        splits = p["splits"]
        wp.launch(
            self._kernel,
            dim=(self._num_qblocks * splits, self.threads[0] * self.threads[1]),
            inputs=[
                self._x_packed,
                self._h,
                p["y_packed"],
                p["g"],
                query,
                weights,
                keys,
                self.metric,
                query_db,
                db_start,
                db_count,
                active,
                self._block_lo,
                self._block_hi,
                splits,
                kernels.c_upper(self.feat_dim),
            ],  # fmt: skip
            outputs=[self._thresh, p["slot_dist"], p["slot_key"]],
            block_dim=self.threads[0] * self.threads[1],
            device=dev,
        )
        wp.launch(
            kernels.merge_slots_kernel,
            dim=n,
            inputs=[p["slot_dist"], p["slot_key"], p["slot_dist"].shape[1], query_db, db_count, active],
            outputs=[self.best, self.best_dist, self.faults],
            device=dev,
        )

    def _search_torch(self, query, weights, keys, query_db, db_start, db_count, active) -> None:
        """Exact search with blocked float32 torch matmuls (the bound of kernels.py), host code.

        Queries are split into blocks of TORCH_QUERY_BLOCK, keys into blocks of TORCH_KEY_BLOCK
        (a 2 MiB float32 product that stays in cache); one worker thread per core takes query
        blocks, each running torch on one thread (faster than torch's own threading on small
        blocks, and much faster on a loaded machine)."""
        import torch  # noqa: PLC0415

        if self.device.is_cuda:
            # torch runs on its own stream: let the Warp launches before this one finish
            wp.synchronize_device(self.device)
        t = wp.to_torch
        q, w, k = t(query), t(weights), t(keys)
        qdb, start, count = t(query_db).long(), t(db_start).long(), t(db_count).long()
        best, best_dist = t(self.best), t(self.best_dist)
        rows_all = (
            torch.arange(q.shape[0], device=q.device) if active.shape[0] == 0 else torch.nonzero(t(active)).flatten()
        )
        if len(rows_all) == 0:
            return
        empty = count[qdb[rows_all]] <= 0
        if bool(empty.any()):
            best[rows_all[empty]] = -1
            best_dist[rows_all[empty]] = 1.0e300
            t(self.faults)[0] |= int(kernels.FAULT_EMPTY_DATABASE)
            rows_all = rows_all[~empty]
        weighted = self.metric == METRICS["weighted"]
        rho = kernels.rho_lo(self.feat_dim)
        p = self._prepared
        if "ya_t" not in p:
            # key side [K, g, 1] (literal) or [k*k, k, 1] (weighted), rounded to float32 once,
            # stored transposed (features, keys) for the matmuls
            ones = torch.ones(len(k), 1, dtype=torch.float32, device=k.device)
            if weighted:
                ya = torch.cat([k * k, k, ones], 1)
            else:
                ya = torch.cat([k, (-0.5 * rho * (k.double() ** 2).sum(1)).float()[:, None], ones], 1)
            p["ya_t"] = ya.T.contiguous()
        tasks = []
        for db in torch.unique(qdb[rows_all]).tolist():
            rows = rows_all[qdb[rows_all] == db]
            for r0 in range(0, len(rows), TORCH_QUERY_BLOCK):
                tasks.append((rows[r0 : r0 + TORCH_QUERY_BLOCK], int(start[db]), int(count[db])))

        # inference mode is thread-local: the workers take the caller's (a rollout runs in it)
        inference = torch.is_inference_mode_enabled()

        def run(task):
            with torch.inference_mode(inference):
                scan(task)

        def scan(task):
            r, s0, c = task
            qr = q[r]
            if weighted:
                wr = w[r]
                h = (-0.5 * rho * (wr.double() * qr.double() ** 2).sum(1)).float()
                xa = torch.cat([(-0.5 * rho * wr.double()).float(), wr * qr, h[:, None]], 1)
            else:
                h = (-0.5 * rho * (qr.double() ** 2).sum(1)).float()
                xa = torch.cat([qr, torch.ones(len(r), 1, device=qr.device), h[:, None]], 1)
            e, j = self._torch_block_scan(q, w, k, r, xa, p["ya_t"], s0, c)
            best[r] = j.to(torch.int32)
            best_dist[r] = e

        workers = max(1, min(torch.get_num_threads(), len(tasks)))
        threads, precision = torch.get_num_threads(), torch.get_float32_matmul_precision()
        torch.set_float32_matmul_precision("highest")  # the bound assumes float32 products
        torch.set_num_threads(1)
        try:
            if workers == 1:
                for task in tasks:
                    run(task)
            else:
                from concurrent.futures import ThreadPoolExecutor  # noqa: PLC0415

                with ThreadPoolExecutor(workers) as pool:
                    list(pool.map(run, tasks))
        finally:
            torch.set_num_threads(threads)
            torch.set_float32_matmul_precision(precision)
        if self.device.is_cuda:
            torch.cuda.synchronize(q.device)  # results visible to Warp's stream

    def _torch_block_scan(self, q, w, k, r, xa, ya_t, s0: int, c: int):
        """Exact nearest key in [s0, s0 + c) for query rows ``r``: (distance f64, global index).

        The float32 scan keeps every key that passes the running threshold; the exact float64
        check runs once at the end on those still within the final one."""
        import torch  # noqa: PLC0415

        n = len(r)
        dev = q.device
        c_up = kernels.c_upper(self.feat_dim)
        tau = 1.0 + 12.0 * kernels.UNIT_ROUNDOFF
        athr = torch.full((n,), float("-inf"), device=dev)
        buf = torch.empty(n, min(c, TORCH_KEY_BLOCK), device=dev)
        cand_row, cand_key, cand_acc = [], [], []
        for k0 in range(s0, s0 + c, TORCH_KEY_BLOCK):
            kb = min(TORCH_KEY_BLOCK, s0 + c - k0)
            acc = buf[:, :kb]
            torch.mm(xa, ya_t[:, k0 : k0 + kb], out=acc)  # h + g + x.y: L = -2 acc
            top, jm = acc.max(1)
            flag = torch.nonzero(top >= athr).flatten()
            if len(flag) == 0:
                continue
            sub = acc if len(flag) == n else acc[flag]
            top, jm = top[flag], jm[flag]
            # T from the block's best key of each flagged row, then every key with L <= T
            upper = (-2.0 * top).double() + c_up * _torch_scale(q, w, k, r[flag], jm + k0, self.metric) + 1.0e-30
            athr[flag] = torch.maximum(athr[flag], -0.5 * (upper * tau).float())
            cr, cc = torch.nonzero(sub >= athr[flag][:, None], as_tuple=True)
            cand_row.append(flag[cr])
            cand_key.append(cc + k0)
            cand_acc.append(sub[cr, cc])
        cr, ck, ca = torch.cat(cand_row), torch.cat(cand_key), torch.cat(cand_acc)
        keep = ca >= athr[cr]  # the final threshold
        cr, ck = cr[keep], ck[keep]
        e = _torch_exact(q, w, k, r[cr], ck, self.metric)
        best_e = torch.full((n,), float("inf"), dtype=torch.float64, device=dev).scatter_reduce(0, cr, e, "amin")
        tie = e == best_e[cr]
        best_j = torch.full((n,), s0 + c, dtype=torch.long, device=dev).scatter_reduce(0, cr[tie], ck[tie], "amin")
        return best_e, best_j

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


def nearest_clip(
    queries, weights, keys, query_db=None, db_start=None, db_count=None, metric="literal", device=None, backend="auto"
) -> np.ndarray:
    """One-shot convenience on numpy inputs; returns global key indices (num_queries,)."""
    queries, weights, keys, query_db, db_start, db_count = _host_inputs(
        queries, weights, keys, query_db, db_start, db_count
    )
    dev = wp.get_device(device)
    arr = lambda x, t: wp.array(x, dtype=t, device=dev)  # noqa: E731
    nn = NearestClip(len(queries), queries.shape[1], dev, metric, backend)
    out = nn.search(
        arr(queries, float),
        arr(weights, float),
        arr(keys, float),
        arr(query_db, wp.int32),
        arr(db_start, wp.int32),
        arr(db_count, wp.int32),
    )
    return out.numpy()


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
