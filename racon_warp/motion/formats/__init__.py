"""Motion file loaders, one module per format, each returning :class:`~racon_warp.motion.Motion`
on the project's skeleton (z up, xyzw, skeleton order)."""

from __future__ import annotations

from pathlib import Path

from ..motion import Motion, MotionError

SUFFIXES = {".txt": "deepmimic", ".json": "deepmimic", ".npy": "amp_npy", ".bvh": "bvh", ".npz": "amass"}
MAX_MOTION_FILE_BYTES = 2 << 30
"""Largest motion file read [bytes] (2 GiB): loaders hold the whole file in memory."""


def load_motion(path: str | Path, *, label: str = "") -> Motion:
    """Load any supported motion file, chosen by suffix (see :data:`SUFFIXES`)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"motion file not found: {path}")
    kind = SUFFIXES.get(path.suffix.lower())
    if kind is None:
        raise MotionError(f"{path}: unknown motion format {path.suffix!r}; supported: {', '.join(sorted(SUFFIXES))}")
    size = path.stat().st_size
    if size > MAX_MOTION_FILE_BYTES:
        raise MotionError(f"{path}: {size} bytes is more than the {MAX_MOTION_FILE_BYTES} accepted for a motion file")
    if kind == "deepmimic":
        from .deepmimic import load_deepmimic as loader
    elif kind == "amp_npy":
        from .amp_npy import load_amp_npy as loader
    elif kind == "bvh":
        from .bvh import load_bvh as loader
    else:
        from .amass import load_amass as loader
    return loader(path, label=label)


__all__ = ["MAX_MOTION_FILE_BYTES", "SUFFIXES", "load_motion"]
