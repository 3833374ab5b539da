"""Benchmark of nearest-clip retrieval: our Warp kernel against torch and numpy (and FAISS)."""

from __future__ import annotations

import time

import numpy as np
import torch
import warp as wp

from .knn import NearestClip, nearest_clip_numpy

# Nominal dense FP32 (non-tensor-core) peaks, for the roofline column.
FP32_PEAK_TFLOPS = {"H100 PCIe": 51.2, "H100": 66.9, "H200": 66.9}


def _peak(name: str) -> float | None:
    for key, value in FP32_PEAK_TFLOPS.items():
        if key in name:
            return value
    return None


def _time(fn, sync, repeats: int) -> float:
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


def bench_knn(num_queries: int, num_keys: int, dim: int, device: str = "cpu", seed: int = 0, repeats: int = 5, numpy_limit: int = 2_000_000_000) -> dict:
    if min(num_queries, num_keys, dim) <= 0:
        raise ValueError(f"num_queries, num_keys and dim must be > 0, got {num_queries}, {num_keys}, {dim}")
    dev = wp.get_device(device)
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(num_queries, dim)).astype(np.float32)
    w = rng.uniform(0.1, 2.0, size=(num_queries, dim)).astype(np.float32)
    k = rng.normal(size=(num_keys, dim)).astype(np.float32)
    arr = lambda x, t=float: wp.array(x, dtype=t, device=dev)  # noqa: E731
    wq, ww, wk = arr(q), arr(w), arr(k)
    qdb, start, count = arr(np.zeros(num_queries, np.int32), wp.int32), arr(np.zeros(1, np.int32), wp.int32), arr(np.array([num_keys], np.int32), wp.int32)
    nn = NearestClip(num_queries, dim, dev)
    sync = lambda: wp.synchronize_device(dev)  # noqa: E731
    warp_ms = _time(lambda: nn.search(wq, ww, wk, qdb, start, count), sync, repeats)
    ours = nn.best.numpy()

    tdev = "cuda" if dev.is_cuda else "cpu"
    tq = torch.as_tensor(w * q, device=tdev)
    tk = torch.as_tensor(k, device=tdev)
    tsync = torch.cuda.synchronize if dev.is_cuda else (lambda: None)
    torch_ms = _time(lambda: torch_nearest(tq, tk), tsync, repeats)
    theirs = torch_nearest(tq, tk).cpu().numpy()

    result = {
        "num_queries": num_queries, "num_keys": num_keys, "dim": dim, "device": str(dev), "device_name": dev.name,
        "warp_ms": warp_ms, "torch_ms": torch_ms, "queries_per_s": num_queries / warp_ms * 1e3,
        "warp_gflops": 3.0 * num_queries * num_keys * dim / warp_ms * 1e-6,
        "torch_agree": float(np.mean(theirs == ours)),
    }  # fmt: skip
    peak = _peak(dev.name)
    result["fp32_peak_tflops"] = peak
    result["fraction_of_fp32_peak"] = result["warp_gflops"] / (peak * 1e3) if peak else None
    if num_queries * num_keys * dim <= numpy_limit:
        ref, _ = nearest_clip_numpy(q, w, k)
        result["agree"] = float(np.mean(ref == ours))
        t0 = time.perf_counter()
        Q = w * q
        ((Q[:, None, :] - k[None]) ** 2).sum(-1).argmin(1) if num_queries * num_keys * dim < 2e8 else None
        result["numpy_ms"] = (time.perf_counter() - t0) * 1e3 if num_queries * num_keys * dim < 2e8 else None
    else:
        result["agree"] = result["torch_agree"]
        result["agree_reference"] = "torch (numpy skipped at this size)"
    try:
        import faiss  # noqa: PLC0415

        index = faiss.IndexFlatL2(dim)
        index.add(k)
        Q = np.ascontiguousarray(w * q)
        t0 = time.perf_counter()
        index.search(Q, 1)
        result["faiss_cpu_ms"] = (time.perf_counter() - t0) * 1e3
    except ImportError:
        result["faiss_cpu_ms"] = None
    return result
