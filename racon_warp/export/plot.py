"""Training curves of a run folder to PNG.

Scalars come from ``RUN_DIR/metrics.jsonl`` (one JSON object of scalar statistics per
iteration, with key ``"iteration"``) and from the TensorBoard event files under
``RUN_DIR/tensorboard`` (read with TensorBoard's ``EventAccumulator``). Where both hold a tag,
the JSONL values are used. Tags are grouped into panels (:data:`PANELS`) so that each panel
holds quantities of one unit and scale, named on its y axis; legends sit beside the axes, never
over the curves.
"""

from __future__ import annotations

import fnmatch
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import RaconError
from ..fileio.files import atomic_write, check_output_file, parse_json
from ..fileio.marks import MARK, written_by_racon


@dataclass(frozen=True)
class Panel:
    title: str
    tags: tuple[str, ...]
    """Tag patterns it shows (``fnmatch``: ``reward/*``)."""
    ylabel: str
    """What its y axis measures, with the unit."""
    share: bool = False
    """Values are shares in [0, 1]: the y axis always spans [0, 1]."""


PANELS: tuple[Panel, ...] = (
    Panel("Rewards (mean per step)", ("reward/*",), "reward per step"),
    Panel("Episode length [s]", ("episode/mean_length_s",), "mean episode length [s]"),
    Panel("Episodes ended", ("episode/finished",), "episodes per iteration"),
    Panel("Episode ends per character", ("episode/terminations_per_env",), "per character and iteration"),
    Panel("Why episodes ended", ("episode/*_share",), "share of ended episodes", share=True),
    Panel("Discriminator accuracy", ("disc/accuracy*",), "share classified right", share=True),
    Panel("Discriminator losses", ("disc/loss", "disc/grad_penalty", "disc/logit_reg"), "loss"),
    Panel("Discriminator logits", ("disc/mean_logit*",), "mean logit"),
    Panel("PPO value loss", ("controller/value", "retriever/value"), "value loss"),
    Panel("PPO surrogate loss", ("controller/surrogate", "retriever/surrogate"), "surrogate loss"),
    Panel("Policy entropy", ("controller/entropy", "retriever/entropy"), "entropy [nats]"),
    Panel("Distinct clips retrieved", ("retrieval/distinct_clips",), "clips per iteration"),
    Panel("Retrieval weights", ("retrieval/weight_*",), "feature weight"),
    Panel("Throughput [env-steps/s]", ("perf/env_steps_per_s", "perf/env_only_steps_per_s"), "env-steps/s"),
)
"""The panels in drawing order; a tag goes to the first panel with a pattern that matches it
(tags no panel matches, such as learning rates and fault counters, are not drawn)."""

Series = dict[str, tuple[np.ndarray, np.ndarray]]
"""Tag -> (iterations (K,) int64, values (K,) float64), sorted by iteration."""


def read_jsonl(path: str | Path) -> Series:
    """Scalars of a ``metrics.jsonl``; ``ValueError`` names the file and line of a bad record."""
    path = Path(path)
    rows: dict[str, list[tuple[int, float]]] = {}
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        record = parse_json(line, f"{path}: line {n}", "metrics")
        if not isinstance(record, dict) or "iteration" not in record:
            raise RaconError(f"{path}: line {n}: expected an object with an 'iteration' key")
        it = record["iteration"]
        if isinstance(it, bool) or not isinstance(it, (int, float)):
            raise RaconError(f"{path}: line {n}: 'iteration' must be a number, got {it!r}")
        for key, value in record.items():
            if key != "iteration" and isinstance(value, (int, float)) and not isinstance(value, bool):
                rows.setdefault(key, []).append((int(it), float(value)))
    return _series(rows)


def read_tensorboard(folder: str | Path) -> Series:
    """Scalars of every TensorBoard event file under ``folder``."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    rows: dict[str, list[tuple[int, float]]] = {}
    files = sorted(Path(folder).rglob("events.out.tfevents.*"))
    for f in files:
        acc = EventAccumulator(str(f), size_guidance={"scalars": 0, "histograms": 1, "tensors": 1, "images": 1})
        acc.Reload()
        for tag in acc.Tags().get("scalars", []):
            rows.setdefault(tag, []).extend((e.step, e.value) for e in acc.Scalars(tag))
    return _series(rows)


def _series(rows: dict[str, list[tuple[int, float]]]) -> Series:
    out = {}
    for tag, pairs in rows.items():
        pairs.sort(key=lambda p: p[0])
        steps = np.array([p[0] for p in pairs], np.int64)
        values = np.array([p[1] for p in pairs], np.float64)
        # a resumed run may log an iteration twice: keep the last value
        last = np.r_[steps[1:] != steps[:-1], True]
        out[tag] = (steps[last], values[last])
    return out


def load_run_scalars(run_dir: str | Path) -> Series:
    """All scalars of a run folder (JSONL first, TensorBoard for tags the JSONL lacks)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"run folder not found: {run_dir}")
    series: Series = {}
    tb = run_dir / "tensorboard"
    if tb.is_dir():
        series.update(read_tensorboard(tb))
    jsonl = run_dir / "metrics.jsonl"
    if jsonl.is_file():
        series.update(read_jsonl(jsonl))
    if not series:
        raise RaconError(f"{run_dir}: no training scalars: neither {jsonl.name} nor TensorBoard scalars under {tb}")
    return series


def panel_tags(series: Series) -> list[tuple[Panel, list[str]]]:
    """The panels that have data, each with its tags (sorted), in :data:`PANELS` order."""
    panels, taken = [], set()
    for panel in PANELS:
        tags = sorted(
            t
            for t in series
            if t not in taken and np.isfinite(series[t][1]).any() and any(fnmatch.fnmatchcase(t, p) for p in panel.tags)
        )
        taken.update(tags)
        if tags:
            panels.append((panel, tags))
    return panels


def draw_run(series: Series, title: str):
    """A matplotlib ``Figure`` of the panels that have data (:func:`panel_tags`), three a row."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    panels = panel_tags(series)
    if not panels:
        raise RaconError(f"none of the scalars ({', '.join(sorted(series)[:8])}, ...) belongs to a known panel")
    cols = min(3, len(panels))
    rows = math.ceil(len(panels) / cols)
    fig = Figure(figsize=(6.0 * cols, 3.2 * rows), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax, (panel, tags) in zip(axes, panels):
        for tag in tags:
            steps, values = series[tag]
            ax.plot(steps, values, label=tag, marker="." if len(steps) < 30 else None, linewidth=1.2)
        ax.set_title(panel.title)
        ax.set_xlabel("iteration")
        ax.set_ylabel(panel.ylabel)
        if panel.share:
            ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.legend(
            fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, frameon=False
        )  # beside the curves
    for ax in axes[len(panels) :]:
        ax.set_visible(False)
    fig.suptitle(title)
    return fig


def plot_run(
    run_dir: str | Path, out: str | Path | None = None, title: str | None = None, overwrite: bool = True
) -> Path:
    """Draw the run's curves into one PNG (default ``RUN_DIR/curves.png``), written atomically;
    an existing file is replaced only with ``overwrite`` or when racon wrote it."""
    run_dir = Path(run_dir)
    series = load_run_scalars(run_dir)
    out = check_output_file(
        run_dir / "curves.png" if out is None else out,
        "plot",
        suffixes=(".png",),
        overwrite=overwrite,
        ours=written_by_racon,
    )
    try:
        fig = draw_run(series, title or str(run_dir))
    except RaconError as e:
        raise RaconError(f"{run_dir}: {e}") from None
    return atomic_write(out, lambda f: fig.savefig(f, format="png", metadata={"Comment": MARK}))
