"""The results page (``racon results``): the paper's Tables 1 and 2 for a set of checkpoints
evaluated together, with what each checkpoint's training cost.

The scores come from one :func:`~.evaluate.evaluate` report (same suite, seed, databases and N
for every row) rendered by :func:`~.table.paper_sections`; this module adds only the training
record of each checkpoint, read from its run folder's ``metrics.jsonl``
(:data:`~racon_warp.learning.checkpoint.RUN_LOG`): per iteration, ``perf/env_steps_per_s`` x
``perf/iteration_s`` is the env-steps of that iteration (all ranks), ``perf/iteration_s`` its
wall time [s], ``device`` the card it ran on (several where a campaign moved between machines).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from ..errors import RaconError
from ..learning.checkpoint import RUN_LOG
from .table import markdown_table, paper_sections

log = logging.getLogger(__name__)

RESULTS_MARKER = "<!-- written by racon results -->"
"""First line of every results page: ``racon results`` replaces such a file without --overwrite."""


@dataclass(frozen=True, kw_only=True)
class TrainingRecord:
    """What training a checkpoint took, from its run folder's log."""

    iteration: int
    """The checkpoint's training iteration."""
    env_steps: int | None
    """Environment steps of iterations 1..iteration, all ranks; None when the log lacks any."""
    wall_s: float | None
    """Wall time of those iterations [s] (rollouts and updates; no set-up, no checkpoint
    writing); None when the log lacks any."""
    cards: tuple[str, ...] = ()
    """The devices those iterations ran on (the log's ``device``), in order of first use; empty
    for a log written before ``racon train`` recorded it."""
    note: str = ""
    """Why a figure is missing (no log, iterations absent from it), else empty."""


def training_record(checkpoint: str | Path, iteration: int) -> TrainingRecord:
    """The record of ``checkpoint`` (at ``iteration``) from ``metrics.jsonl`` beside it. A line
    per iteration; where an iteration is logged more than once (a run continued from an earlier
    checkpoint), the last line counts. Unreadable lines are skipped (and said)."""
    path = Path(checkpoint).parent / RUN_LOG
    if not path.is_file():
        return TrainingRecord(
            iteration=iteration, env_steps=None, wall_s=None, note=f"no {RUN_LOG} beside the checkpoint"
        )
    lines: dict[int, tuple[float, float, str]] = {}
    bad = 0
    for text in path.read_text(errors="replace").splitlines():
        try:
            row = json.loads(text)
            device = row.get("device", "")
            lines[int(row["iteration"])] = (
                float(row["perf/env_steps_per_s"]) * float(row["perf/iteration_s"]),
                float(row["perf/iteration_s"]),
                device if isinstance(device, str) else "",
            )
        except (ValueError, KeyError, TypeError, AttributeError):
            bad += 1
    if bad:
        log.warning("%s: %d unreadable lines skipped", path, bad)
    missing = [i for i in range(1, iteration + 1) if i not in lines]
    if missing:
        note = f"{RUN_LOG} lacks {len(missing)} of its {iteration} iterations"
        return TrainingRecord(iteration=iteration, env_steps=None, wall_s=None, note=note)
    steps = sum(lines[i][0] for i in range(1, iteration + 1))
    wall = sum(lines[i][1] for i in range(1, iteration + 1))
    cards = tuple(dict.fromkeys(lines[i][2] for i in range(1, iteration + 1) if lines[i][2]))
    return TrainingRecord(iteration=iteration, env_steps=round(steps), wall_s=wall, cards=cards)


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "n/a"
    hours, rest = divmod(round(seconds), 3600)
    return f"{hours} h {rest // 60:02d} min" if hours else f"{rest // 60} min {rest % 60:02d} s"


def results_markdown(report: dict, records: Sequence[TrainingRecord], *, date: str, commit: str) -> str:
    """The results page: how it was made, the paper's table per database and overall, then one
    row per checkpoint with its training record. ``records`` in the report's checkpoint order."""
    entries = report["checkpoints"]
    if len(records) != len(entries):
        raise RaconError(
            f"results_markdown needs one training record per checkpoint, got {len(records)} for {len(entries)}"
        )
    out = [
        RESULTS_MARKER,
        "# Results",
        "",
        (
            f"Written by `racon results` on {date} at commit `{commit}`. Every row below comes from one evaluation: "
            f"suite `{report['suite']}`, seed {report['seed']}, {report['seconds']:g} s horizon, N = {report['num_envs']} "
            f"characters per checkpoint on {', '.join(f'`{d}`' for d in report['databases'])}, device `{report['device']}`. "
            "Columns and the Real Motion row (the FID floor, with its 5-95 % bootstrap interval) as in the paper's "
            "Tables 1 and 2; definitions in [metrics.md](metrics.md)."
        ),
        "",
        *paper_sections(report, "##"),
        "## Checkpoints",
        "",
    ]
    body = []
    for entry, record in zip(entries, records):
        steps = f"{record.env_steps:,}" if record.env_steps is not None else "n/a"
        body.append([
            entry["label"], f"`{entry['config']}`", f"`{entry['checkpoint']}`", str(record.iteration), steps, _duration(record.wall_s),
            ", ".join(record.cards) or "not recorded", record.note or "-",
        ])  # fmt: skip
    out += [
        markdown_table(
            ["Method", "config", "checkpoint", "iteration", "env-steps", "training wall time", "card", "note"], body
        ),
        "",
    ]
    out += [
        (
            "Env-steps and wall time: the sum over the checkpoint's training iterations in its run folder's "
            f"`{RUN_LOG}` (a stage it was initialised from, `--init-from`, is not included); card: the devices those "
            "iterations ran on, as the log records them."
        ),
        "",
    ]
    return "\n".join(out)
