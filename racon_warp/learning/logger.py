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
import os
from pathlib import Path

import numpy as np
import torch

from ..errors import RaconError
from .checkpoint import RUN_LOG


def device_description(device: str | torch.device, world_size: int = 1) -> str:
    """What a run trains on, for its log: the card's name for CUDA (``NVIDIA H100 80GB HBM3``;
    ``8 x ...`` for a run over several ranks), ``cpu`` for the CPU."""
    device = torch.device(device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else device.type
    return f"{world_size} x {name}" if world_size > 1 else name


RUN_ENTRIES = (RUN_LOG, "tensorboard", "model_last.pt")
"""What a run writes inside its folder besides ``model_<iteration>.pt``."""


def check_run_entries(folder: Path) -> None:
    """:class:`~racon_warp.errors.RaconError` when a name a run writes inside ``folder`` is a
    symbolic link, or its log has other hard links: appending through either would change a
    file outside the run folder (``--resume DIR --out DIR`` appended to wherever
    ``DIR/metrics.jsonl`` pointed). Checked when the run starts, before any iteration."""
    if not folder.is_dir():
        return
    for entry in folder.iterdir():
        if entry.is_symlink() and (
            entry.name in RUN_ENTRIES or (entry.name.startswith("model_") and entry.name.endswith(".pt"))
        ):
            raise RaconError(
                f"{entry} is a symbolic link: racon writes its own files inside a run folder, never through a link (remove it, or choose another --out)"
            )
    log_file = folder / RUN_LOG
    if log_file.is_file() and log_file.stat().st_nlink > 1:
        raise RaconError(
            f"{log_file} has other hard links: appending to it would change them too (copy it, or choose another --out)"
        )


def open_log(path: Path):
    """``path`` opened to append, never through a symbolic link (``O_NOFOLLOW``), created with
    the umask's permissions."""
    flags = os.O_WRONLY | os.O_APPEND | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(path, flags, 0o666)
    except OSError:
        if path.is_symlink():
            raise RaconError(
                f"{path} is a symbolic link: racon writes its own files inside a run folder, never through a link"
            ) from None
        raise
    return os.fdopen(fd, "a")


class RunLogger:
    """Per-iteration statistics of one run into ``out_dir`` (None: nothing is written);
    ``device`` (:func:`device_description`) goes into every JSON line where given."""

    def __init__(self, out_dir: str | Path | None, rank: int = 0, device: str = ""):
        self.out_dir = Path(out_dir) if out_dir is not None and rank == 0 else None
        self.device = device
        self._writer = None
        if self.out_dir is not None:
            check_run_entries(self.out_dir)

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
        with open_log(self.out_dir / RUN_LOG) as f:
            row = {"iteration": iteration, **{k: float(v) for k, v in stats.items()}}
            if self.device:
                row["device"] = self.device
            f.write(json.dumps(row) + "\n")

    def flush(self) -> None:
        if self._writer is not None:
            self._writer.flush()
