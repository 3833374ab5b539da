"""A training run's logs: TensorBoard scalars and histograms, and one JSON line per iteration.

Both go to the run folder (``OUT/tensorboard``, ``OUT/metrics.jsonl``, see
:data:`~racon_warp.learning.checkpoint.RUN_LOG`) and are written by rank 0 only; a logger
without a folder (tests, evaluation) writes nothing. TensorBoard's writer opens on the first
record, so a run that fails before its first iteration leaves no event file.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .checkpoint import RUN_LOG


class RunLogger:
    """Per-iteration statistics of one run into ``out_dir`` (None: nothing is written)."""

    def __init__(self, out_dir: str | Path | None, rank: int = 0):
        self.out_dir = Path(out_dir) if out_dir is not None and rank == 0 else None
        self._writer = None

    @property
    def writer(self):
        """TensorBoard's ``SummaryWriter`` (opened on first use), None without a folder."""
        if self._writer is None and self.out_dir is not None:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(log_dir=str(self.out_dir / "tensorboard"), flush_secs=10)
        return self._writer

    def log(self, iteration: int, stats: dict[str, float], clip_counts: np.ndarray) -> None:
        """Every statistic as a scalar at ``iteration``, the retrieved clips (counts per global
        clip id, (num_clips,)) as a histogram, and one JSON line ``{"iteration": it, ...}``."""
        writer = self.writer
        if writer is None:
            return
        for k, v in stats.items():
            writer.add_scalar(k, v, iteration)
        if clip_counts.sum() > 0:
            writer.add_histogram("retrieval/clip_id", np.repeat(np.arange(len(clip_counts)), clip_counts), iteration)
        with open(self.out_dir / RUN_LOG, "a") as f:
            f.write(json.dumps({"iteration": iteration, **{k: float(v) for k, v in stats.items()}}) + "\n")

    def flush(self) -> None:
        if self._writer is not None:
            self._writer.flush()
