"""The ``racon`` command: benchmarks, motion databases, training and policy export.

Every subcommand prints one clear line and exits with status 2 on bad input (unknown device,
malformed file, wrong shape), never a traceback.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import sys

from .console import (
    CompileNotice,
    Formatter,
    LazyBar,
    add_command,
    add_group,
    non_negative_int,
    positive_int,
    start_warp,
    stop_compile_notices,
)
from .errors import RaconError

__all__ = ["UsageError", "build_parser", "main", "non_negative_int", "positive_int", "user_message"]


class UsageError(RaconError):
    """A bad command line (unknown flag, bad value), reported like every other user error."""


class _Parser(argparse.ArgumentParser):
    """argparse with the project's error style: one line, no usage dump (``--help`` has it)."""

    def error(self, message: str):
        what, argument = message, ""
        if message.startswith("argument ") and ": " in message:
            argument, what = message[len("argument ") :].split(": ", 1)
        raise UsageError(f"{what}, argument {argument}" if argument else message)


def cmd_bench_sim(args) -> int:
    from .sim import WorldConfig
    from .sim.bench import bench_sim
    from .sim.world import resolve_device

    resolve_device(args.device)
    config = WorldConfig(substeps=args.substeps, solver=args.solver)
    notice = CompileNotice()
    bar = LazyBar(args.frames, f"bench sim N={args.num_envs}", "frame", enabled=not args.json, notice=notice)
    with notice:
        result = bench_sim(config, args.num_envs, args.device, args.frames, seed=args.seed, progress=lambda i: bar.update())
    bar.close()
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"{result['device_name']} ({result['device']}), solver {result['solver']}, N={result['num_envs']}, "
            f"{result['substeps']} substeps ({result['physics_hz']:.0f} Hz physics), "
            f"CUDA graph: {'yes' if result['cuda_graph'] else 'no'}\n"
            f"  env-steps/s : {result['env_steps_per_s']:,.0f}\n"
            f"  build       : {result['build_s']:.2f} s\n"
            f"  first step  : {result['first_step_s']:.2f} s (kernel compilation, cached afterwards)\n"
            f"  fallen      : {result['terminated_at_end']} of {result['num_envs']} at the end"
        )
    return 0


def cmd_bench_knn(args) -> int:
    from .retrieval.bench import bench_knn
    from .sim.world import resolve_device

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
    from .sim import SOLVERS

    bench_sub = add_group(sub, "bench", formatter, help="measure throughput", dest="bench", metavar="WHAT")
    sim = add_command(
        bench_sub, "sim", cmd_bench_sim, formatter, help="step N simulated characters with random PD targets",
        description="Build N worlds, step F control frames (30 Hz) with random PD targets and report "
        "env-steps/s (frames x N / s), build time and first-step (compile) time.",
    )  # fmt: skip
    sim.add_argument("--device", default="cpu", help="Warp device: cpu, cuda, cuda:0, ...")
    sim.add_argument("--num-envs", type=positive_int, default=16, help="number of characters N")
    sim.add_argument("--frames", type=positive_int, default=60, help="control frames F to time")
    sim.add_argument("--substeps", type=positive_int, default=4, help="physics steps per control step")
    sim.add_argument("--solver", choices=SOLVERS, default="mujoco-warp", help="Newton solver")
    sim.add_argument("--seed", type=int, default=0, help="seed of the random targets")
    sim.add_argument("--json", action="store_true", help="print one JSON object instead of a table")

    knn = add_command(
        bench_sub, "knn", cmd_bench_knn, formatter, help="nearest-clip retrieval: our kernel against torch and numpy",
        description="Exact nearest-neighbour search of N weighted queries over M keys of D features, on random data.",
    )  # fmt: skip
    knn.add_argument("--device", default="cpu", help="Warp device")
    knn.add_argument("--num-queries", type=positive_int, default=4096, help="queries N (one per environment)")
    knn.add_argument("--num-keys", type=positive_int, default=50_000, help="database keys M")
    knn.add_argument("--dim", type=positive_int, default=32, help="features D")
    knn.add_argument("--seed", type=int, default=0, help="seed of the random keys and queries")
    knn.add_argument("--json", action="store_true", help="print one JSON object")


def build_parser() -> argparse.ArgumentParser:
    """The ``racon`` parser. Each subcommand comes from an ``add_*_parser(subparsers, formatter)``
    hook of its domain's ``cli`` module; those modules import only the standard library at the
    top, so building the parser (and ``--help``) loads neither Warp nor torch. ``racon train``'s
    hook returns the ``export`` subparsers, to which ``racon_warp.export.cli`` adds usd and video."""
    from .evaluation.cli import add_eval_parser
    from .export.cli import add_play_parsers
    from .learning.cli import add_train_parsers
    from .motion.cli import add_db_parser

    parser = _Parser(
        prog="racon",
        description=(
            "racon_warp: physically simulated humanoids that follow gamepad commands in the style of\n"
            "motion clips retrieved at run time (RACon), on Newton and Warp.\n\n"
            "Examples:\n"
            "  racon bench sim --device cpu --num-envs 16 --frames 60\n"
            "  racon bench sim --device cuda:0 --num-envs 4096 --frames 300 --json\n"
            "  racon db build locomotion --out loco.npz\n"
            "  racon db build zombie --from examples/zombie --out zombie.npz\n"
            "  racon train --config racon --num-envs 4096 --device cuda:0 --iterations 1000 --out runs/racon\n"
            "  racon export policy runs/racon/model_last.pt --out exported/\n"
            "  racon play runs/racon/model_last.pt --headless --script examples/demo.json --log retrievals.jsonl\n"
            "  racon export usd runs/racon/model_last.pt --script examples/demo.json --out demo.usda\n"
            "  racon export video runs/racon/model_last.pt --script examples/demo.json --out demo.gif\n"
            "  racon plot runs/racon\n"
        ),
        formatter_class=Formatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    for add_parser in (add_bench_parser, add_db_parser):
        add_parser(sub, Formatter)
    export_sub = add_train_parsers(sub, Formatter)
    add_play_parsers(sub, Formatter, export_sub)
    add_eval_parser(sub, Formatter)
    return parser


def _flags(parser: argparse.ArgumentParser) -> set[str]:
    """Every option string of ``parser`` and its subcommands."""
    out = set()
    for action in parser._actions:
        out.update(action.option_strings)
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                out |= _flags(sub)
    return out


def user_message(error: BaseException, flags: set[str] = frozenset()) -> str:
    """The one line ``racon`` prints for a user error: the message, with internal configuration
    names (``WorldConfig.substeps``, ``RetrievalConfig.metric``) turned into the flag that sets
    them (``--substeps``, ``--retrieval-metric``) or the plain field name."""
    if isinstance(error, OSError) and error.strerror:
        text = f"{error.strerror.lower()}, {error.filename}" if error.filename else error.strerror.lower()
    else:
        text = str(error)

    def plain(m: re.Match) -> str:
        field = m[2].replace("_", "-")
        for flag in (f"--{field}", f"--{m[1].lower()}-{field}"):
            if flag in flags:
                return flag
        return f"setting {m[2]!r}"

    return re.sub(r"\b([A-Z]\w*)Config\.(\w+)", plain, text.splitlines()[0] if text else type(error).__name__)


class _StderrHandler(logging.StreamHandler):
    """Log lines to whatever ``sys.stderr`` is when they are written (callers and tests may swap it)."""

    def __init__(self):
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:
        pass


def main(argv: list[str] | None = None) -> int:
    """The ``racon`` command. Returns the exit status: 0, 2 for any user error (one line on
    stderr, ``racon: error: <what>, <which file/argument>``), 130 on Ctrl-C. Warp starts only
    after the command line parsed (quiet unless ``RACON_DEBUG``; see :func:`console.start_warp`)."""
    library = logging.getLogger("racon_warp")
    if not any(isinstance(h, _StderrHandler) for h in library.handlers):  # once, though main() may run many times in one process
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter("racon: %(message)s"))
        library.addHandler(handler)
    library.setLevel(logging.DEBUG if os.environ.get("RACON_DEBUG") else logging.INFO)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help
        return e.code if isinstance(e.code, int) else 0
    except UsageError as e:
        print(f"racon: error: {e}", file=sys.stderr)
        return 2
    try:
        start_warp()  # after parsing: --help and usage errors never load Warp
        return args.func(args)
    except (RaconError, ValueError, OSError, FloatingPointError) as e:
        # RaconError: our validation; ValueError: configuration checks; OSError: files and folders
        print(f"racon: error: {user_message(e, _flags(parser))}", file=sys.stderr)
        if os.environ.get("RACON_DEBUG"):
            raise
        return 2
    except KeyboardInterrupt:
        return 130
    finally:
        stop_compile_notices()


if __name__ == "__main__":
    sys.exit(main())
