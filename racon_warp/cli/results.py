"""``racon results``: evaluate a set of checkpoints together and write the results page."""

from __future__ import annotations

import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path

from .console import add_command
from .eval import add_evaluation_arguments, evaluate_with_progress

DEFAULT_OUT = Path("docs/results.md")


def _commit() -> str:
    """The short commit of the checkout racon_warp runs from, or ``unknown`` (an installed copy)."""
    try:
        found = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            check=False,
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return found.stdout.strip() if found.returncode == 0 and found.stdout.strip() else "unknown"


def _written_by_racon(path: Path) -> bool:
    from ..evaluation.results import RESULTS_MARKER

    with open(path, errors="replace") as f:
        return f.readline().rstrip("\n") == RESULTS_MARKER


def cmd_results(args) -> int:
    from ..evaluation.results import results_markdown, training_record
    from ..fileio.files import atomic_write, check_output_file

    # Everything checkable is checked before any simulation starts.
    check_output_file(
        args.out, "results page", suffixes=(".md",), overwrite=args.overwrite, ours=_written_by_racon, make_folder=True
    )
    report = evaluate_with_progress(args, "results", show=not args.quiet)
    records = [training_record(e["checkpoint"], e["iteration"]) for e in report["checkpoints"]]
    date = datetime.now(UTC).strftime("%Y-%m-%d")
    page = results_markdown(report, records, date=date, commit=_commit())
    atomic_write(args.out, lambda f: f.write(page.encode()))
    if not args.quiet:
        print(
            f"racon: wrote {args.out} ({len(report['checkpoints'])} checkpoints, suite {report['suite']}, seed {report['seed']})",
            file=sys.stderr,
        )
    return 0


def add_results_parser(sub, formatter) -> None:
    p = add_command(
        sub,
        "results",
        cmd_results,
        formatter,
        help="evaluate checkpoints together and write docs/results.md (the paper's tables)",
        description="Evaluate every checkpoint in one run of `racon eval` (the same suite, seed, databases and N "
        "for every row) and write a markdown page in the layout of the paper's Tables 1 and 2: per database and "
        "overall, the Real Motion row, then one row per checkpoint (and its s_retr row); then each checkpoint's "
        "configuration, training iteration, env-steps and training wall time (from the metrics.jsonl of its run "
        "folder). Give one checkpoint per configuration to compare configurations. The page is written "
        "atomically once every evaluation finished; an existing file is replaced only when racon results "
        "wrote it, or with --overwrite. Progress goes to stderr. Definitions: docs/metrics.md.\n\n"
        "Examples:\n"
        "  racon results runs/racon runs/amp runs/drecon --num-envs 64 --device cpu --out /tmp/results.md\n"
        "  racon results runs/*/model_last.pt --db locomotion --num-envs 4096 --device cuda:0 --seconds 20",
    )
    add_evaluation_arguments(p, suite="paper")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="the results page (.md)")
    p.add_argument("--overwrite", action="store_true", help="replace an --out file that racon results did not write")
