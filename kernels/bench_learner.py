"""Learner benchmark: a `racon` training iteration split into its four regions, for three paths
in the same run on the same device:

- ``baseline``: rsl-rl's PPO, torch's default Adam and matmul precision;
- ``optimised``: sync-free PPO, fused Adam, TF32 inside the updates, every step eager;
- ``graphed`` (with ``--capture-step``; CUDA): :class:`racon_warp.learning.speed.SpeedConfig`'s
  defaults, i.e. also the PPO mini-batch and discriminator steps as CUDA graphs, on a second
  environment whose whole step replays as a CUDA graph (``racon train --capture-step``).

A path that fails prints its error (a JSON row with ``error``) and the others still run.

`python kernels/bench_learner.py --device cuda:0 --num-envs 4096 16384 --iterations 3 --json`
prints one JSON line per (N, path): the median over the timed iterations (warm-up excluded) of
the rollout, the controller, retriever and discriminator updates [s] (the device synchronised
around each region), end-to-end env-steps/s, and the host syncs each region (rollout, updates) made in one extra,
untimed iteration (CUDA: torch's sync debug mode; CPU: Python-level tensor reads); then a table.
The training databases are built from the repository's motion set (as `racon train` does).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import traceback

import torch

from racon_warp.learning.speed import count_syncs
from racon_warp.warp_setup import init_warp

REGIONS = ("rollout", "controller", "retriever", "discriminator")
PATHS = ("baseline", "optimised", "graphed")


def path_speed(path: str):
    """The update switches of a benchmark path."""
    from racon_warp.learning.speed import SpeedConfig

    if path == "baseline":
        return SpeedConfig.baseline()
    return SpeedConfig() if path == "graphed" else SpeedConfig(graph_discriminator=False, graph_ppo=False)


def iteration(runner, sync) -> dict[str, float]:
    """One training iteration as ``Trainer.run_iteration`` runs it, timed per region."""
    from racon_warp.learning.speed import update_precision

    times = {}
    sync()
    t0 = time.perf_counter()
    rollout = runner.rollout()
    runner.env.retrieval.check_faults()
    sync()
    times["rollout"] = time.perf_counter() - t0
    with update_precision(runner.device, runner.speed):
        for name, fn in (
            ("controller", runner.update_controller),
            ("retriever", runner.update_retriever),
            ("discriminator", lambda: runner.update_discriminator(rollout["samples"])),
        ):
            t0 = time.perf_counter()
            fn()
            sync()
            times[name] = time.perf_counter() - t0
    return times


def sync_counts(runner) -> dict[str, int]:
    """Host syncs per region (the rollout and each update) in one iteration."""
    from racon_warp.learning.speed import update_precision

    device = torch.device(runner.device)
    with count_syncs(device) as c:
        rollout = runner.rollout()
    counts = {"rollout": c["count"]}
    with update_precision(runner.device, runner.speed):
        for name, fn in (
            ("controller", runner.update_controller),
            ("retriever", runner.update_retriever),
            ("discriminator", lambda: runner.update_discriminator(rollout["samples"])),
        ):
            with count_syncs(device) as c:
                fn()
            counts[name] = c["count"]
    return counts


def profile(runner, sync, out_path: str, title: str, rows: int = 45) -> dict[str, float]:
    """One more iteration under torch's profiler (CUPTI: torch's and Warp's kernels alike, graph
    replays included); appends the kernels by GPU time to ``out_path`` under ``title`` and returns each region's
    GPU kernel time [s] (the sum of its kernels' durations, overlap not removed)."""
    from torch.profiler import ProfilerActivity, record_function
    from torch.profiler import profile as torch_profile

    from racon_warp.learning.speed import update_precision

    sync()
    with torch_profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        with record_function("region:rollout"):
            rollout = runner.rollout()
            sync()
        with update_precision(runner.device, runner.speed):
            for name, fn in (
                ("controller", runner.update_controller),
                ("retriever", runner.update_retriever),
                ("discriminator", lambda: runner.update_discriminator(rollout["samples"])),
            ):
                with record_function(f"region:{name}"):
                    fn()
                    sync()
    with open(out_path, "a") as f:
        f.write(f"\n# {title}\n")
        f.write(prof.key_averages().table(sort_by="self_device_time_total", row_limit=rows, max_name_column_width=90))
    # a kernel's time goes to the region whose wall interval holds its start; the regions' own
    # record_function spans appear on the device timeline too (as GPU annotations): not kernels
    events = prof.events()
    regions = [e for e in events if e.name.startswith("region:") and e.device_type != torch.autograd.DeviceType.CUDA]
    kernels = [
        e for e in events if e.device_type == torch.autograd.DeviceType.CUDA and not e.name.startswith("region:")
    ]
    gpu = {}
    for r in regions:
        lo, hi = r.time_range.start, r.time_range.end
        gpu[r.name[7:]] = sum(k.time_range.elapsed_us() for k in kernels if lo <= k.time_range.start < hi) * 1e-6
    return gpu


def bench(
    num_envs: int,
    device: str,
    iterations: int,
    warmup: int,
    steps: int | None,
    databases,
    capture_step: bool = False,
    profile_dir: str | None = None,
):
    """Yields the result row of each path at ``num_envs`` environments (one eager environment for
    the first two, a captured one for ``graphed``); with ``profile_dir``, each row also holds its
    regions' GPU kernel time from one profiled iteration, and its kernel table is appended to
    ``profile_dir/profile.txt``."""
    from racon_warp.learning.configs import get_config
    from racon_warp.learning.learners import build_learners
    from racon_warp.learning.trainer import Trainer
    from racon_warp.task.env import RaconEnv

    cfg = get_config("racon")
    if steps:
        cfg = cfg.replace(steps_per_iteration=steps)
    env = RaconEnv(cfg.env, databases, num_envs, device, seed=0)
    dev = torch.device(env.torch_device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    for path in PATHS if capture_step else PATHS[:2]:
        torch.manual_seed(cfg.seed)
        speed = path_speed(path)
        if path == "graphed":
            del env
            env = RaconEnv(cfg.env, databases, num_envs, device, seed=0, capture_step=True)
        try:
            runner = Trainer(
                build_learners(cfg, env, str(dev), sync_free=speed.sync_free), env, None, device=str(dev), speed=speed
            )
            for _ in range(warmup):
                iteration(runner, sync)
            timed = [iteration(runner, sync) for _ in range(iterations)]
            syncs = sync_counts(runner)
            gpu = profile(runner, sync, f"{profile_dir}/profile.txt", f"N={num_envs} {path}") if profile_dir else None
        except Exception as e:  # a benchmark reports a failed path and goes on with the others
            traceback.print_exc()
            yield {"num_envs": num_envs, "path": path, "device": str(dev), "error": f"{type(e).__name__}: {e}"[:500]}
            continue
        med = {k: statistics.median(t[k] for t in timed) for k in REGIONS}
        total = statistics.median(sum(t.values()) for t in timed)
        row = {
            "num_envs": num_envs, "path": path, "device": str(dev),
            "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu",
            "steps_per_iteration": cfg.steps_per_iteration, "iterations": iterations, "warmup": warmup,
            **{f"{k}_s": v for k, v in med.items()},
            "update_s": sum(med[k] for k in REGIONS[1:]), "iteration_s": total,
            "env_steps_per_s": num_envs * cfg.steps_per_iteration / total,
            "syncs": syncs, "gpu_kernel_s": gpu, "speed": vars(speed), "capture_step": env.capture_step,
        }  # fmt: skip
        del runner
        if dev.type == "cuda":
            torch.cuda.empty_cache()
        yield row


def table(rows: list[dict]) -> str:
    head = f"{'N':>6} {'path':>9} {'rollout':>8} {'ctrl':>7} {'retr':>7} {'disc':>7} {'iter s':>7} {'steps/s':>9} {'syncs roll/c/r/d':>16}"
    lines = [head]
    for r in rows:
        if "error" in r:
            lines.append(f"{r['num_envs']:>6} {r['path']:>9} failed: {r['error']}")
            continue
        s = r["syncs"]
        lines.append(
            f"{r['num_envs']:>6} {r['path']:>9} {r['rollout_s']:8.3f} {r['controller_s']:7.3f} {r['retriever_s']:7.3f} "
            f"{r['discriminator_s']:7.3f} {r['iteration_s']:7.3f} {r['env_steps_per_s']:9.0f} {s['rollout']:>5}/{s['controller']}/{s['retriever']}/{s['discriminator']}"
        )
    for r in rows:
        if r.get("gpu_kernel_s"):
            g = r["gpu_kernel_s"]
            lines.append(
                f"N={r['num_envs']} {r['path']}: GPU kernel time of the profiled iteration [s]: "
                + ", ".join(f"{k} {v:.3f}" for k, v in g.items())
            )
    by_n = {}
    for r in rows:
        if "error" not in r:
            by_n.setdefault(r["num_envs"], {})[r["path"]] = r
    for n, p in by_n.items():
        b = p.get("baseline")
        for name in ("optimised", "graphed") if b else ():
            if name in p:
                o = p[name]
                lines.append(
                    f"N={n} {name}: updates x{b['update_s'] / o['update_s']:.2f} faster, end to end x{b['iteration_s'] / o['iteration_s']:.2f} (same device, same run)"
                )
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--num-envs", type=int, nargs="+", default=[8])
    p.add_argument("--iterations", type=int, default=3, help="timed iterations per (N, path)")
    p.add_argument("--warmup", type=int, default=1, help="untimed iterations first")
    p.add_argument("--steps-per-iteration", type=int, default=None, help="default: the racon config's")
    p.add_argument(
        "--capture-step",
        action="store_true",
        help="add the 'graphed' path: the environment step and the update steps as CUDA graphs",
    )
    p.add_argument("--json", action="store_true", help="JSON lines only (no table)")
    p.add_argument(
        "--profile",
        metavar="DIR",
        default=None,
        help="profile one more iteration per (N, path): kernels by GPU time appended to DIR/profile.txt, regions' GPU time in the row",
    )
    args = p.parse_args(argv)
    init_warp()
    import warp as wp

    from racon_warp.learning.configs import get_config
    from racon_warp.motion.registry import resolve_databases

    wp.config.log_level = wp.LOG_WARNING
    print(f"# torch {torch.__version__}, warp {wp.__version__}, device {args.device}", file=sys.stderr)
    databases = resolve_databases(get_config("racon").env.databases.names)
    rows = []
    for n in args.num_envs:
        for row in bench(
            n,
            args.device,
            args.iterations,
            args.warmup,
            args.steps_per_iteration,
            databases,
            args.capture_step,
            args.profile,
        ):
            print(json.dumps(row), flush=True)
            rows.append(row)
    if not args.json:
        print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
