"""Benchmark of nearest-clip retrieval: our exact search against torch (and FAISS on CPU).

``warp_ms`` is our search as :class:`NearestClip` runs it on that device (the tiled Warp kernel on
CUDA, timed as replays of a captured graph; the blocked torch path on CPU). ``torch_ms`` is the
usual float32 baseline, matmul + argmin, in the same process on the same device; ``faiss_cpu_ms``
is ``faiss.IndexFlatL2`` where faiss is installed (CPU only). Neither baseline is exact; ours is,
and ``agree`` is the fraction of queries whose index equals the numpy float64 reference's
(on ``agree_queries`` queries where the full reference is too slow). On CUDA, ``agree_scan``
compares every query against the one-thread-per-query scan kernel (exact by another argument),
and ``kernels_ms`` splits one eager search of the fastest register block into its kernels' GPU
times (Warp's CUDA activity timing: the query features, the block ranges, the scan, the merge),
so that the fixed cost beside the scan shows without a profiler.
"""

from __future__ import annotations

import os
import platform
import re
import time

import numpy as np
import torch
import warp as wp

from ..errors import RaconError
from . import kernels
from .knn import NearestClip, nearest_clip_numpy

# Nominal dense FP32 (non-tensor-core) peaks [TFLOP/s], for the roofline column; first match wins.
FP32_PEAK_TFLOPS = {"H100 PCIe": 51.2, "H100 NVL": 60.0, "H100": 66.9, "H200": 66.9}

TILES_CUDA = [((8, 8), (16, 16)), ((8, 8), (8, 16)), ((8, 8), (16, 8)), ((4, 8), (16, 16)), ((4, 4), (16, 16))]
"""Shapes of the tiled kernel timed on CUDA, (register block, threads) as (queries, keys) each;
the fastest is reported."""


def shape_name(tile: tuple[int, int], threads: tuple[int, int]) -> str:
    """``8x8/16x16``: register block / threads of a block."""
    return f"{tile[0]}x{tile[1]}/{threads[0]}x{threads[1]}"


def parse_shape(text: str) -> tuple[tuple[int, int], tuple[int, int]]:
    """``8x8`` (16 x 16 threads) or ``8x8/8x16`` -> ((8, 8), (8, 16))."""
    parts = text.split("/")
    try:
        dims = [tuple(int(v) for v in p.split("x")) for p in parts]
    except ValueError:
        dims = []
    if len(parts) > 2 or any(len(t) != 2 for t in dims) or not dims:
        raise RaconError(f"a kernel shape is QxK or QxK/TQxTK (register block / threads), got {text!r}")
    return dims[0], dims[1] if len(dims) == 2 else (16, 16)


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _peak(name: str) -> float | None:
    for key, value in FP32_PEAK_TFLOPS.items():
        if key in name:
            return value
    return None


def _time(fn, sync, repeats: int) -> float:
    """Median wall time [ms] of ``fn`` after one warm-up call, synchronised."""
    fn()
    sync()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync()
        samples.append(time.perf_counter() - t0)
    return float(np.median(samples)) * 1e3


def torch_nearest(q: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """Expanded-distance matmul + argmin, in query chunks that keep the matrix under 2 GiB."""
    k2 = (k * k).sum(1)
    chunk = max(1, (1 << 29) // k.shape[0])
    out = []
    for s in range(0, q.shape[0], chunk):
        qs = q[s : s + chunk]
        out.append(torch.argmin(k2[None, :] - 2.0 * qs @ k.T, dim=1))
    return torch.cat(out)


def _timed_search(nn: NearestClip, args, dev, repeats: int) -> float:
    sync = lambda: wp.synchronize_device(dev)  # noqa: E731
    nn.search(*args)  # compiles, prepares the key table
    sync()
    if dev.is_cuda:
        with wp.ScopedCapture(device=dev) as capture:
            nn.search(*args)
        return _time(lambda: wp.capture_launch(capture.graph), sync, repeats)
    return _time(lambda: nn.search(*args), sync, repeats)


def _kernel_times(nn: NearestClip, args) -> dict[str, float]:
    """GPU time [ms] of each kernel of one eager search by ``nn`` (its keys already prepared),
    keyed by kernel name without Warp's hash and suffix."""
    with wp.ScopedTimer("knn", print=False, synchronize=True, cuda_filter=wp.TIMING_KERNEL) as timer:
        nn.search(*args)
    times: dict[str, float] = {}
    for r in timer.timing_results:
        name = kernel_name(r.name)
        times[name] = times.get(name, 0.0) + r.elapsed
    return times


def kernel_name(cuda_name: str) -> str:
    """A Warp kernel's CUDA function name without the module hash and the forward suffix:
    ``merge_slots_kernel_1a2b3c4d_cuda_kernel_forward`` -> ``merge_slots_kernel``."""
    return re.sub(r"_[0-9a-f]{7,8}$", "", cuda_name.removesuffix("_cuda_kernel_forward"))


def random_search(rng: np.random.Generator, num_queries: int, num_keys: int, dim: int, device):
    """The benchmark's search: normal queries q and keys k, weights w in [0.1, 2), float32
    (num_queries, dim) / (num_keys, dim), all in one database; returns (q, w, k, the arguments
    of :meth:`NearestClip.search` on ``device``)."""
    q = rng.normal(size=(num_queries, dim)).astype(np.float32)
    w = rng.uniform(0.1, 2.0, size=(num_queries, dim)).astype(np.float32)
    k = rng.normal(size=(num_keys, dim)).astype(np.float32)
    arr = lambda x, t=float: wp.array(x, dtype=t, device=device)  # noqa: E731
    args = (
        arr(q),
        arr(w),
        arr(k),
        arr(np.zeros(num_queries, np.int32), wp.int32),
        arr(np.zeros(1, np.int32), wp.int32),
        arr(np.array([num_keys], np.int32), wp.int32),
    )
    return q, w, k, args


def bench_knn(
    num_queries: int,
    num_keys: int,
    dim: int,
    device: str = "cpu",
    seed: int = 0,
    repeats: int = 10,
    metric: str = "literal",
    tiles: list[tuple[tuple[int, int], tuple[int, int]]] | None = None,
    reference_elements: int = 1 << 25,
) -> dict:
    """Time one search of ``num_queries`` random queries in one database of ``num_keys`` keys of
    ``dim`` features; returns one JSON-able dict (see the module docstring)."""
    if min(num_queries, num_keys, dim) <= 0:
        raise RaconError(f"num_queries, num_keys and dim must be > 0, got {num_queries}, {num_keys}, {dim}")
    dev = wp.get_device(device)
    rng = np.random.default_rng(seed)
    q, w, k, args = random_search(rng, num_queries, num_keys, dim, dev)
    result = {
        "num_queries": num_queries, "num_keys": num_keys, "dim": dim, "metric": metric,
        "device": str(dev), "device_name": dev.name, "host_cpu": _cpu_name(), "host_cores": os.cpu_count(),
        "warp_version": wp.config.version, "torch_version": torch.__version__,
    }  # fmt: skip

    if dev.is_cuda:
        tiles_ms = {}
        best = None
        for tile, threads in tiles or TILES_CUDA:
            nn = NearestClip(num_queries, dim, dev, metric, backend="tiled", tile=tile, threads=threads)
            tiles_ms[shape_name(tile, threads)] = ms = _timed_search(nn, args, dev, repeats)
            if best is None or ms < best[0]:
                best = (ms, shape_name(tile, threads), nn.best.numpy(), nn)
        warp_ms, shape, ours, fastest = best
        result.update(
            backend="tiled",
            tile=shape,
            splits=fastest._prepared["splits"],
            tiles_ms=tiles_ms,
            kernels_ms=_kernel_times(fastest, args),
        )
    else:
        nn = NearestClip(num_queries, dim, dev, metric)
        warp_ms = _timed_search(nn, args, dev, repeats)
        ours = nn.best.numpy()
        result.update(backend=nn.backend, torch_threads=torch.get_num_threads())

    flops = 2.0 * num_queries * num_keys * dim * (2 if metric == "weighted" else 1)  # the expansion's FMAs
    result.update(
        warp_ms=warp_ms, queries_per_s=num_queries / warp_ms * 1e3, warp_gflops=flops / warp_ms * 1e-6, flops=flops
    )
    peak = _peak(dev.name) if dev.is_cuda else None
    result["fp32_peak_tflops"] = peak
    result["fraction_of_fp32_peak"] = result["fraction_of_fp32_roofline"] = (
        (result["warp_gflops"] / (peak * 1e3)) if peak else None
    )

    # torch baseline (paper-literal metric only: Q = w * q against the keys)
    tdev = "cuda" if dev.is_cuda else "cpu"
    Q = (w * q).astype(np.float32)
    tq, tk = torch.as_tensor(Q, device=tdev), torch.as_tensor(k, device=tdev)
    tsync = torch.cuda.synchronize if dev.is_cuda else (lambda: None)
    if metric == "literal":
        result["torch_ms"] = _time(lambda: torch_nearest(tq, tk), tsync, repeats)
        result["torch_agree"] = float(np.mean(torch_nearest(tq, tk).cpu().numpy() == ours))
    else:
        result["torch_ms"] = None

    # exact reference: numpy float64 on a subset of the queries where the full one is too slow
    sub = min(num_queries, max(16, reference_elements // num_keys))
    rows = np.sort(rng.choice(num_queries, sub, replace=False))
    ref, _ = nearest_clip_numpy(q[rows], w[rows], k, metric=metric)
    result["agree"] = float(np.mean(ref == ours[rows]))
    result["agree_queries"] = int(sub)
    if dev.is_cuda:
        scan = NearestClip(num_queries, dim, dev, metric, backend="scan")
        scan.search(*args)
        result["agree_scan"] = float(np.mean(scan.best.numpy() == ours))

    result["faiss_cpu_ms"] = None
    if not dev.is_cuda and metric == "literal":
        try:
            import faiss  # noqa: PLC0415
        except ImportError:
            faiss = None
        if faiss is not None:
            index = faiss.IndexFlatL2(dim)
            index.add(k)
            Qc = np.ascontiguousarray(Q)
            # ours and faiss alternate call by call, so that a shared machine's load hits both alike
            ours_ms, faiss_ms = [], []
            for _ in range(repeats):
                t0 = time.perf_counter()
                nn.search(*args)
                t1 = time.perf_counter()
                index.search(Qc, 1)
                t2 = time.perf_counter()
                ours_ms.append((t1 - t0) * 1e3)
                faiss_ms.append((t2 - t1) * 1e3)
            result["faiss_cpu_ms"] = float(np.median(faiss_ms))
            result["warp_ms_alternating"] = float(np.median(ours_ms))
            result["ours_over_faiss"] = float(np.median(np.array(ours_ms) / np.array(faiss_ms)))
            result["faiss_agree"] = float(np.mean(index.search(Qc, 1)[1][:, 0] == ours))
            result["faiss_threads"] = faiss.omp_get_max_threads()
    result["bound"] = {"rho_lo": kernels.rho_lo(dim), "c_upper": kernels.c_upper(dim)}
    return result
