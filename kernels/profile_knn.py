"""One size of the tiled nearest-clip scan, searched a few times, for a profiler to read.

    ncu --clock-control none -k regex:nearest_clip_tiled -s 2 -c 1 --section SpeedOfLight \\
        --section Occupancy --section LaunchStats --section WarpStateStats \\
        python kernels/profile_knn.py --size 4096 1000000 32 --tile 8x8

(`kernels/gpu_check.sh profile` runs it like this for the sizes of the retrieval tables in docs/benchmarks.md.) Eager
searches on random normal data, as `bench_knn.py` draws them; without a profiler it prints the
median wall time of the searches, so that a run shows what the profiled launches cost.
"""

import argparse
import sys
import time

import numpy as np
import warp as wp

from racon_warp.retrieval.bench import parse_shape, random_search
from racon_warp.retrieval.knn import NearestClip


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda:0", help="Warp device")
    p.add_argument(
        "--size",
        nargs=3,
        type=int,
        default=[4096, 1_000_000, 32],
        metavar=("N", "M", "D"),
        help="queries, keys, features",
    )
    p.add_argument(
        "--tile", default="8x8", help="kernel shape: register block QxK, optionally /threads TQxTK (16x16 if left out)"
    )
    p.add_argument("--metric", default="literal", choices=["literal", "weighted"])
    p.add_argument("--searches", type=int, default=4, help="eager searches (the first compiles and prepares the keys)")
    args = p.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    dev = wp.get_device(args.device)
    n, m, d = args.size
    tile, threads = parse_shape(args.tile)
    _, _, _, search_args = random_search(np.random.default_rng(0), n, m, d, dev)
    nn = NearestClip(n, d, dev, args.metric, backend="tiled", tile=tile, threads=threads)
    times = []
    for _ in range(args.searches):
        t0 = time.perf_counter()
        nn.search(*search_args)
        wp.synchronize_device(dev)
        times.append(time.perf_counter() - t0)
    print(f"{n} x {m} x {d} {args.metric}, tile {args.tile}, {nn._prepared['splits']} splits on {dev.name}: "
          f"median of the last {len(times) - 1} searches {np.median(times[1:]) * 1e3:.2f} ms")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
