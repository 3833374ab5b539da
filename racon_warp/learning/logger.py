"""A training run's logs: TensorBoard scalars and histograms, and one JSON line per iteration.

Both go to the run folder (``OUT/tensorboard``, ``OUT/metrics.jsonl``, see
:data:`~racon_warp.learning.checkpoint.RUN_LOG`) and are written by rank 0 only; a logger
without a folder (tests, evaluation) writes nothing. TensorBoard's writer opens on the first
record, so a run that fails before its first iteration leaves no event file. Each JSON line also
names the ``device`` the iteration ran on (:func:`device_description`), so a campaign continued
on several machines says which card trained which iterations (``racon results`` reads it).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from .checkpoint import RUN_LOG


def device_description(device: str | torch.device, world_size: int = 1) -> str:
    """What a run trains on, for its log: the card's name for CUDA (``NVIDIA H100 80GB HBM3``;
    ``8 x ...`` for a run over several ranks), ``cpu`` for the CPU."""
    device = torch.device(device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else device.type
    return f"{world_size} x {name}" if world_size > 1 else name


class RunLogger:
    """Per-iteration statistics of one run into ``out_dir`` (None: nothing is written);
    ``device`` (:func:`device_description`) goes into every JSON line where given."""

    def __init__(self, out_dir: str | Path | None, rank: int = 0, device: str = ""):
        self.out_dir = Path(out_dir) if out_dir is not None and rank == 0 else None
        self.device = device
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
        clip id, (num_clips,)) as a histogram, and one JSON line ``{"iteration": it, ...,
        "device": name}``."""
        writer = self.writer
        if writer is None:
            return
        for k, v in stats.items():
            writer.add_scalar(k, v, iteration)
        if clip_counts.sum() > 0:
            writer.add_histogram("retrieval/clip_id", np.repeat(np.arange(len(clip_counts)), clip_counts), iteration)
        with open(self.out_dir / RUN_LOG, "a") as f:
            row = {"iteration": iteration, **{k: float(v) for k, v in stats.items()}}
            if self.device:
                row["device"] = self.device
            f.write(json.dumps(row) + "\n")

    def flush(self) -> None:
        if self._writer is not None:
            self._writer.flush()
