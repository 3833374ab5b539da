"""Motion file loaders, one module per format, each returning :class:`~racon_warp.motion.Motion`
on the project's skeleton (z up, xyzw, skeleton order)."""

from __future__ import annotations

from pathlib import Path

from ...limits import reading
from ..motion import Motion, MotionError

# the text helpers the loaders share live in .text, so that no loader imports this package back
from .text import MAX_TEXT_MOTION_BYTES, motion_stem, read_text

SUFFIXES = {".txt": "deepmimic", ".json": "deepmimic", ".npy": "amp_npy", ".bvh": "bvh", ".npz": "amass"}
GZIP_KINDS = {"deepmimic"}
"""Formats also read gzip-compressed (``walk.txt.gz``): the repository's default motion set."""
MAX_MOTION_FILE_BYTES = 2 << 30
"""Largest motion file read [bytes] (2 GiB), compressed or, for ``.gz``, decompressed: loaders
hold the whole file in memory."""
TEXT_KINDS = {"deepmimic", "bvh"}
"""Formats read as text, parsed into Python numbers first (:mod:`.text`)."""


def format_suffix(path: str | Path) -> str:
    """The suffix naming a file's format, looking under ``.gz`` (``walk.txt.gz`` -> ``.txt``)."""
    path = Path(path)
    suffix = path.suffix.lower()
    return Path(path.stem).suffix.lower() if suffix == ".gz" else suffix


def load_motion(path: str | Path, *, label: str = "") -> Motion:
    """Load any supported motion file, chosen by suffix (see :data:`SUFFIXES`)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"motion file not found: {path}")
    kind = SUFFIXES.get(format_suffix(path))
    if kind is None:
        raise MotionError(f"{path}: unknown motion format {path.suffix!r}; supported: {', '.join(sorted(SUFFIXES))}")
    if path.suffix.lower() == ".gz" and kind not in GZIP_KINDS:
        raise MotionError(f"{path}: compressed {kind} files are not read; decompress it first")
    size = path.stat().st_size
    if size > MAX_MOTION_FILE_BYTES:
        raise MotionError(f"{path}: {size} bytes is more than the {MAX_MOTION_FILE_BYTES} accepted for a motion file")
    if kind in TEXT_KINDS and size > MAX_TEXT_MOTION_BYTES:  # a .gz is bounded as it decompresses (read_text)
        raise MotionError(
            f"{path}: {size} bytes is more than the {MAX_TEXT_MOTION_BYTES} accepted for a text motion file (MAX_TEXT_MOTION_BYTES)"
        )
    if kind == "deepmimic":
        from .deepmimic import load_deepmimic as loader
    elif kind == "amp_npy":
        from .amp_npy import load_amp_npy as loader
    elif kind == "bvh":
        from .bvh import load_bvh as loader
    else:
        from .amass import load_amass as loader
    with reading(path):
        return loader(path, label=label)


__all__ = [
    "MAX_MOTION_FILE_BYTES",
    "MAX_TEXT_MOTION_BYTES",
    "SUFFIXES",
    "format_suffix",
    "load_motion",
    "motion_stem",
    "read_text",
]
