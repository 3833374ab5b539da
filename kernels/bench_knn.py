"""Nearest-clip retrieval benchmark over a grid of sizes: `python kernels/bench_knn.py --device cuda:0`.

Prints one JSON line per size; the table in kernels/README.md comes from these lines.
"""

import argparse
import json

import warp as wp

from racon_warp.retrieval.bench import bench_knn

SIZES = [(4096, 50_000, 32), (4096, 1_000_000, 32), (1024, 50_000, 128), (256, 5_000, 21)]

if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--device", default="cpu")
    p.add_argument("--small", action="store_true", help="CPU-sized grid")
    args = p.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    sizes = [(256, 5_000, 21), (1024, 50_000, 32)] if args.small else SIZES
    for n, m, d in sizes:
        print(json.dumps(bench_knn(n, m, d, device=args.device)), flush=True)
