"""Motion file loaders, one module per format, each returning :class:`~racon_warp.motion.Motion`
on the project's skeleton (z up, xyzw, skeleton order)."""

from __future__ import annotations

import gzip
import zlib
from pathlib import Path

from ...limits import reading
from ..motion import Motion, MotionError

SUFFIXES = {".txt": "deepmimic", ".json": "deepmimic", ".npy": "amp_npy", ".bvh": "bvh", ".npz": "amass"}
GZIP_KINDS = {"deepmimic"}
"""Formats also read gzip-compressed (``walk.txt.gz``): the repository's default motion set."""
MAX_MOTION_FILE_BYTES = 2 << 30
"""Largest motion file read [bytes] (2 GiB), compressed or, for ``.gz``, decompressed: loaders
hold the whole file in memory."""
TEXT_KINDS = {"deepmimic", "bvh"}
"""Formats read as text, parsed into Python numbers first."""
MAX_TEXT_MOTION_BYTES = 256 << 20
"""Largest text motion read [bytes] (256 MiB; for ``.gz``, decompressed): parsing takes about
seven times the text's size in Python objects, and 256 MiB is over an hour of DeepMimic frames
at 60 fps. A gzip file is decompressed only up to this size, so a small bomb is refused early."""


def format_suffix(path: str | Path) -> str:
    """The suffix naming a file's format, looking under ``.gz`` (``walk.txt.gz`` -> ``.txt``)."""
    path = Path(path)
    suffix = path.suffix.lower()
    return Path(path.stem).suffix.lower() if suffix == ".gz" else suffix


def motion_stem(path: str | Path) -> str:
    """The file name without its format and compression suffixes (``walk.txt.gz`` -> ``walk``)."""
    path = Path(path)
    return Path(path.stem).stem if path.suffix.lower() == ".gz" else path.stem


def read_text(path: str | Path) -> str:
    """A text file's content, decompressed when its name ends in ``.gz`` (at most
    :data:`MAX_TEXT_MOTION_BYTES` decompressed: a small gzip bomb is refused, not expanded)."""
    path = Path(path)
    if path.suffix.lower() != ".gz":
        return path.read_text()
    try:
        with gzip.open(path, "rb") as f:
            data = bytearray()  # grows with what the stream holds: read(MAX + 1) would allocate the whole budget first
            while len(data) <= MAX_TEXT_MOTION_BYTES and (chunk := f.read(1 << 20)):
                data += chunk
    except (gzip.BadGzipFile, EOFError, zlib.error) as e:
        raise MotionError(f"{path}: not a valid gzip file (truncated?): {e}") from None
    if len(data) > MAX_TEXT_MOTION_BYTES:
        raise MotionError(f"{path}: decompresses to more than the {MAX_TEXT_MOTION_BYTES} bytes accepted for a text motion file (MAX_TEXT_MOTION_BYTES)")
    return data.decode()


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
        raise MotionError(f"{path}: {size} bytes is more than the {MAX_TEXT_MOTION_BYTES} accepted for a text motion file (MAX_TEXT_MOTION_BYTES)")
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


__all__ = ["MAX_MOTION_FILE_BYTES", "MAX_TEXT_MOTION_BYTES", "SUFFIXES", "format_suffix", "load_motion", "motion_stem", "read_text"]
