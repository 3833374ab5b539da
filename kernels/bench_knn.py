"""Nearest-clip retrieval benchmark over a grid of sizes: `python kernels/bench_knn.py --device cuda:0`.

Prints one JSON line per size (see racon_warp/retrieval/bench.py for the fields); the tables in
docs/benchmarks.md come from these lines. Unattended on a GPU: about 3-5 minutes, most of it
compiling (five shapes of the tiled kernel, the reference scan) and the numpy reference.
"""

import argparse
import json
import sys

import warp as wp

from racon_warp.retrieval.bench import TILES_CUDA, bench_knn, parse_shape, shape_name

SIZES = [(4096, 50_000, 32), (4096, 1_000_000, 32), (1024, 50_000, 128)]
SMALL = [(256, 5_000, 21), (1024, 50_000, 32), (4096, 50_000, 32)]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--device", default="cpu", help="Warp device")
    p.add_argument(
        "--small", action="store_true", help="CPU-sized grid: " + ", ".join("x".join(map(str, s)) for s in SMALL)
    )
    p.add_argument("--metric", default="literal", choices=["literal", "weighted"])
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument(
        "--tiles",
        nargs="*",
        default=[shape_name(*t) for t in TILES_CUDA],
        help="kernel shapes tried on CUDA: register block QxK, optionally /threads TQxTK (16x16 if left out)",
    )
    args = p.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    tiles = [parse_shape(t) for t in args.tiles]
    sizes = SMALL if args.small else SIZES
    for n, m, d in sizes:
        print(
            json.dumps(bench_knn(n, m, d, device=args.device, metric=args.metric, repeats=args.repeats, tiles=tiles)),
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
