"""``racon bench sim`` and ``racon bench knn``: throughput of the world and of retrieval."""

from __future__ import annotations

import json

from ..options import Solver, choices
from .console import (
    CompileNotice,
    LazyBar,
    add_command,
    add_group,
    device_name,
    positive_int,
)


def cmd_bench_sim(args) -> int:
    from ..sim import WorldConfig
    from ..sim.bench import bench_sim
    from ..sim.world import resolve_device

    resolve_device(args.device)
    config = WorldConfig(substeps=args.substeps, solver=args.solver)
    notice = CompileNotice()
    bar = LazyBar(args.frames, f"bench sim N={args.num_envs}", "frame", enabled=not args.json, notice=notice)
    with notice:
        result = bench_sim(
            config, args.num_envs, args.device, args.frames, seed=args.seed, progress=lambda i: bar.update()
        )
    bar.close()
    first_step = (
        f"{notice.compiled} kernel modules compiled, cached afterwards"
        if notice.compiled
        else "warm-up; kernels from Warp's cache"
    )
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"{result['device_name']} ({result['device']}), solver {result['solver']}, N={result['num_envs']}, "
            f"{result['substeps']} substeps ({result['physics_hz']:.0f} Hz physics), "
            f"CUDA graph: {'yes' if result['cuda_graph'] else 'no'}\n"
            f"  env-steps/s : {result['env_steps_per_s']:,.0f}\n"
            f"  build       : {result['build_s']:.2f} s\n"
            f"  first step  : {result['first_step_s']:.2f} s ({first_step})\n"
            f"  fallen      : {result['terminated_at_end']} of {result['num_envs']} at the end (expected: random joint targets, no policy)"
        )
    return 0


def cmd_bench_knn(args) -> int:
    from ..retrieval.bench import bench_knn
    from ..sim.world import resolve_device

    resolve_device(args.device)
    with CompileNotice():
        r = bench_knn(args.num_queries, args.num_keys, args.dim, device=args.device, seed=args.seed)
    if args.json:
        print(json.dumps(r))
        return 0
    frac = f"{100 * r['fraction_of_fp32_peak']:.1f} % of FP32 peak" if r["fraction_of_fp32_peak"] else "peak unknown"
    print(
        f"{r['device_name']} ({r['device']}): N={r['num_queries']} queries, M={r['num_keys']} keys, D={r['dim']}\n"
        f"  warp  : {r['warp_ms']:.3f} ms/batch, {r['queries_per_s']:,.0f} queries/s, {r['warp_gflops']:.1f} GFLOP/s ({frac})\n"
        f"  torch : {r['torch_ms']:.3f} ms/batch (matmul + argmin)\n"
        f"  agreement with the reference argmin: {100 * r['agree']:.2f} %"
    )
    return 0


def add_bench_parser(sub, formatter) -> None:

    bench_sub = add_group(sub, "bench", formatter, help="measure throughput", dest="bench", metavar="WHAT")
    sim = add_command(
        bench_sub, "sim", cmd_bench_sim, formatter, help="step N simulated characters with random PD targets",
        description="Build N worlds, step F control frames (30 Hz) with random PD targets and report "
        "env-steps/s (frames x N / s), build time and first-step (compile) time.",
    )  # fmt: skip
    sim.add_argument("--device", type=device_name, default="cpu", help="Warp device: cpu, cuda, cuda:0, ...")
    sim.add_argument("--num-envs", type=positive_int, default=16, help="number of characters N")
    sim.add_argument("--frames", type=positive_int, default=60, help="control frames F to time")
    sim.add_argument("--substeps", type=positive_int, default=4, help="physics steps per control step")
    sim.add_argument("--solver", choices=choices(Solver), default="mujoco-warp", help="Newton solver")
    sim.add_argument("--seed", type=int, default=0, help="seed of the random targets")
    sim.add_argument("--json", action="store_true", help="print one JSON object instead of a table")

    knn = add_command(
        bench_sub, "knn", cmd_bench_knn, formatter, help="nearest-clip retrieval: our kernel against torch and numpy",
        description="Exact nearest-neighbour search of N weighted queries over M keys of D features, on random data.",
    )  # fmt: skip
    knn.add_argument("--device", type=device_name, default="cpu", help="Warp device")
    knn.add_argument("--num-queries", type=positive_int, default=4096, help="queries N (one per environment)")
    knn.add_argument("--num-keys", type=positive_int, default=50_000, help="database keys M")
    knn.add_argument("--dim", type=positive_int, default=32, help="features D")
    knn.add_argument("--seed", type=int, default=0, help="seed of the random keys and queries")
    knn.add_argument("--json", action="store_true", help="print one JSON object")
