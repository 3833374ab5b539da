"""Render an evaluation report (:func:`~.evaluate.evaluate`) as the paper's tables.

Tables 1 and 2 of the paper have one row per method and the columns MVE, TRate, Len, FID and
MModality, with a *Real Motion* row (FID, MModality only) and an *Ours (s_retr)* row (MVE of the
retrieved reference only). We print that table for every evaluated database and overall (the
Real Motion FID, a bootstrap floor, with its 5-95 % interval), and a second table with every
metric. :func:`paper_tables` is the same content as JSON rows; :func:`paper_sections` the
markdown of the first, which ``racon results`` reuses.
"""

from __future__ import annotations

import math

from ..fileio.marks import EVAL_MD_HEADING
from .evaluate import OVERALL

PAPER_COLUMNS = (
    ("mve", "MVE(m/s) ↓", 3),
    ("trate", "TRate(%) ↓", 2),
    ("len", "Len(%) ↑", 2),
    ("fid", "FID ↓", 3),
    ("mmodality", "MModality", 3),
)
"""(key, header, decimals) of the paper's columns."""

ALL_COLUMNS = (
    ("mve", "MVE (m/s)", 3),
    ("mve_settled", "MVE settled (m/s)", 3),
    ("speed_along", "speed along cmd (m/s)", 3),
    ("command_speed", "cmd speed (m/s)", 3),
    ("heading_error_deg", "heading err (deg)", 1),
    ("facing_error_deg", "facing err (deg)", 1),
    ("trate", "TRate (%)", 2),
    ("len", "Len (%)", 2),
    ("falls_per_minute", "falls/char-min", 2),
    ("fid", "FID", 3),
    ("fid_held_out", "FID held-out halves", 3),
    ("mmodality", "MModality", 3),
    ("retr_mve", "s_retr MVE (m/s)", 3),
    ("retr_heading_error_deg", "s_retr heading err (deg)", 1),
    ("assigned_db_fraction", "ref from assigned db (%)", 1),
    ("windows", "windows", 0),
)


UNITS = {
    "mve": "m/s", "mve_settled": "m/s", "speed_along": "m/s", "command_speed": "m/s", "heading_error_deg": "deg", "facing_error_deg": "deg",
    "trate": "%", "len": "%", "falls_per_minute": "1/min", "fid": "", "fid_interval": "", "fid_held_out": "", "mmodality": "", "retr_mve": "m/s",
    "retr_speed_along": "m/s", "retr_heading_error_deg": "deg", "assigned_db_fraction": "%", "windows": "count",
    "episodes": "count", "falls": "count",
}  # fmt: skip
"""Unit of every metric key of a report (docs/metrics.md defines each)."""


def json_ready(value):
    """A copy of a report with every non-finite float (an undefined metric) as None, so that
    ``json.dumps(..., allow_nan=False)`` writes strict JSON (null, not NaN)."""
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _cell(value, decimals: int) -> str:
    if value is None:
        return "-"
    if isinstance(value, float) and not math.isfinite(value):
        return "n/a"
    return f"{value:.{decimals}f}"


def _paper_cell(row: dict, key: str, decimals: int) -> str:
    """A paper-table cell; the Real Motion FID with its interval, ``1.688 (0.543-3.772)``."""
    interval = row.get("fid_interval") if key == "fid" else None
    if interval is None:
        return _cell(row[key], decimals)
    return f"{_cell(row[key], decimals)} ({_cell(interval[0], decimals)}–{_cell(interval[1], decimals)})"


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def paper_tables(report: dict) -> dict[str, list[dict]]:
    """Per database (and ``overall``): the rows of the paper's table, {column key: value or None}."""
    tables = {}
    keys = [k for k, _, _ in PAPER_COLUMNS]
    for db in [*report["databases"], OVERALL]:
        real = report["real_motion"][db]
        rows = [
            {
                "method": "Real Motion",
                **{k: real.get(k) if k in ("fid", "mmodality") else None for k in keys},
                "fid_interval": real.get("fid_interval"),
            }
        ]
        for entry in report["checkpoints"]:
            m = entry["metrics"][db]
            rows.append({"method": entry["label"], **{k: m.get(k) for k in keys}})
            if entry["uses_retrieval"]:
                rows.append(
                    {
                        "method": f"{entry['label']} (s_retr)",
                        **{k: m.get("retr_mve") if k == "mve" else None for k in keys},
                    }
                )
        tables[db] = rows
    return tables


def _title(report: dict, db: str) -> str:
    if db != OVERALL:
        return f"Database `{db}`"
    mix = ", ".join(f"{n} {100 * f:.0f} %" for n, f in report["env_fractions"].items())
    return f"Overall ({mix} of the characters)"


def paper_sections(report: dict, level: str = "##") -> list[str]:
    """Markdown lines: per database and overall, a ``level`` heading and the paper's table."""
    out = []
    for db, rows in paper_tables(report).items():
        out += [f"{level} {_title(report, db)}", ""]
        body = [[r["method"]] + [_paper_cell(r, k, d) for k, _, d in PAPER_COLUMNS] for r in rows]
        out += [markdown_table(["Method"] + [h for _, h, _ in PAPER_COLUMNS], body), ""]
    return out


def _steps_run(entry: dict) -> str:
    """``300 steps`` or, for a rollout that stopped early, ``56 of 300 steps (stopped: why)``."""
    run, planned = entry.get("steps_run", entry["steps"]), entry["steps"]
    if run >= planned:
        return f"{planned} steps"
    return f"{run} of {planned} steps (stopped early: {entry['stopped_early']})"


def markdown(report: dict) -> str:
    """The paper-layout table per database and overall, then every metric, as markdown."""
    out = [
        f"{EVAL_MD_HEADING}suite `{report['suite']}`, {report['seconds']:g} s, N = {report['num_envs']}, "
        f"seed {report['seed']}, device {report['device']}",
        "",
        *paper_sections(report),
        "## Every metric",
        "",
    ]
    body = []
    for entry in report["checkpoints"]:
        for db in [*report["databases"], OVERALL]:
            m = entry["metrics"][db]
            body.append([entry["label"], db] + [_cell(m.get(k), d) for k, _, d in ALL_COLUMNS])
    for db in [*report["databases"], OVERALL]:
        real = report["real_motion"][db]
        body.append(
            ["Real Motion", db]
            + [
                _cell(real.get(k), d) if k in ("fid", "fid_held_out", "mmodality", "windows") else "-"
                for k, _, d in ALL_COLUMNS
            ]
        )
    out += [markdown_table(["Method", "Database"] + [h for _, h, _ in ALL_COLUMNS], body), ""]
    timing = [
        f"- {e['label']}: {_steps_run(e)}, rollout {e['timing']['rollout_s']:.1f} s ({e['timing']['env_steps_per_s']:.0f} env-steps/s), build {e['timing']['build_s']:.1f} s"
        for e in report["checkpoints"]
    ]
    out += ["Timing:", *timing, "", "Definitions: docs/metrics.md."]
    return "\n".join(out) + "\n"
