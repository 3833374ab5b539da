"""``racon eval``: score checkpoints on a seeded command suite and print the paper's tables."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..options import Suite, choices
from .console import CompileNotice, LazyBar, add_command, device_name, positive_int
from .inputs import check_evaluated

SUITE_NAMES = choices(Suite)


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return value


def write_reports(out: Path, texts: dict[str, str]) -> list[Path]:
    """Write every file or none: each atomically, and the ones already written removed again if
    a later one fails (a half-written report is worse than none)."""
    from ..fileio.files import atomic_write

    written = []
    try:
        for name, text in texts.items():
            written.append(atomic_write(out / name, lambda f, text=text: f.write(text.encode())))
    except BaseException:
        for path in written:
            path.unlink(missing_ok=True)
        raise
    return written


def checked_inputs(args):
    """The checkpoints and the evaluated databases of ``racon eval`` and ``racon results``,
    every one checked (readable checkpoint, known database, device, N at least the number of
    databases) before any simulation. Returns (policies, DatabaseSet): each checkpoint read once
    (:func:`~racon_warp.learning.policy.load_policy`; a run folder: its newest)."""
    from ..evaluation.evaluate import DatabaseSet
    from ..learning.policy import load_policy
    from ..motion.registry import resolve_database
    from ..sim.world import resolve_device

    policies = [load_policy(path) for path in args.checkpoints]  # each refused now, before the bar
    resolve_device(args.device)
    if args.db:
        sources = list(args.db)
    else:  # the first checkpoint's training databases, found here
        sources = [r.text for r in policies[0].training_databases()]
    dbset = DatabaseSet(sources=tuple(sources), databases=tuple(resolve_database(s) for s in sources))
    dbset.env_database(args.num_envs)
    return policies, dbset


def evaluate_with_progress(args, what: str, show: bool) -> dict:
    """What ``racon eval`` and ``racon results`` share: the suite of ``args``, every input
    checked (:func:`checked_inputs`) before any simulation, then one evaluation of them all with
    a progress bar on stderr (``show``) named ``what``. Returns the report."""
    from ..evaluation.evaluate import EvalConfig, evaluate

    config = EvalConfig(suite=args.suite, seconds=args.seconds, seed=args.seed)
    policies, dbset = checked_inputs(args)
    bar = LazyBar(
        len(policies) * config.steps,
        f"{what} {config.suite}",
        "step",
        enabled=show,
        notice=CompileNotice(enabled=show).start(),
    )
    report = evaluate(
        policies, dbset, num_envs=args.num_envs, device=args.device, config=config, progress=lambda i, t: bar.update(1)
    )
    bar.close()
    return report


def add_evaluation_arguments(p, suite: str) -> None:
    """The arguments of ``racon eval`` and ``racon results`` that say what is evaluated and how
    (checkpoints, databases, the suite, default ``suite``, N, device, horizon, seed, --quiet)."""
    p.set_defaults(precheck=check_evaluated)
    p.add_argument(
        "checkpoints",
        nargs="+",
        metavar="CKPT",
        help="model_*.pt files from racon train, or run folders (each its newest)",
    )
    p.add_argument(
        "--db",
        nargs="+",
        metavar="NAME_OR_NPZ",
        help="databases to evaluate on (default: the first checkpoint's training databases)",
    )
    p.add_argument("--suite", choices=SUITE_NAMES, default=suite, help="command suite")
    p.add_argument("--num-envs", type=positive_int, default=64, help="characters N per checkpoint")
    p.add_argument("--device", type=device_name, default="cpu", help="Warp/torch device of the evaluation")
    p.add_argument(
        "--seconds", type=_positive_float, default=10.0, help="horizon [s] (at most each checkpoint's episode length)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the suite and the environments")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def cmd_eval(args) -> int:
    from ..evaluation.table import UNITS, json_ready, markdown, paper_tables
    from ..fileio.files import check_output_file
    from ..fileio.marks import MARK, MARK_KEY, written_by_racon

    # Everything checkable is checked before any simulation starts.
    if args.out is not None:
        for name in (
            "eval.json",
            "eval.md",
        ):  # an earlier racon eval's reports are replaced, other files only when asked
            check_output_file(
                args.out / name, "report", overwrite=args.overwrite, ours=written_by_racon, make_folder=True
            )
    report = evaluate_with_progress(args, "eval", show=not (args.quiet or args.json))
    report["tables"] = paper_tables(report)
    report["units"] = UNITS
    report[MARK_KEY] = MARK
    text = json.dumps(json_ready(report), indent=1, allow_nan=False)  # undefined metrics are null
    table = markdown(report)
    if args.out is not None:
        write_reports(args.out, {"eval.json": text + "\n", "eval.md": table})
    print(text if args.json else table, end="\n" if args.json else "")
    return 0


def add_eval_parser(sub, formatter) -> None:
    p = add_command(
        sub,
        "eval",
        cmd_eval,
        formatter,
        help="score checkpoints: MVE, TRate, Len, FID, MModality per database",
        description="Run each checkpoint with N characters (split evenly over the databases) on a seeded command "
        "suite for --seconds, one episode per character, deterministic actions, and print the paper's Table 1/2 "
        "layout per database and overall (with the Real Motion reference row), then every metric. "
        "Suites: " + ", ".join(SUITE_NAMES) + ". Definitions: docs/metrics.md.\n\n"
        "Examples:\n"
        "  racon eval runs/racon/model_last.pt --num-envs 64 --device cpu\n"
        "  racon eval runs/racon/model_last.pt runs/amp/model_last.pt --db locomotion zombie.npz --suite turns "
        "--num-envs 4096 --device cuda:0 --out results/",
    )
    add_evaluation_arguments(p, suite="in-range")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.add_argument("--out", type=Path, help="folder for eval.json and eval.md (written atomically)")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace eval.json and eval.md in --out even if racon did not write them",
    )
