"""Text motion files (DeepMimic, BVH), plain or gzip-compressed: their names and their content,
read within a bound."""

from __future__ import annotations

import gzip
import zlib
from pathlib import Path

from ..motion import MotionError

MAX_TEXT_MOTION_BYTES = 256 << 20
"""Largest text motion read [bytes] (256 MiB; for ``.gz``, decompressed): parsing takes about
seven times the text's size in Python objects, and 256 MiB is over an hour of DeepMimic frames
at 60 fps. A gzip file is decompressed only up to this size, so a small bomb is refused early."""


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
        raise MotionError(
            f"{path}: decompresses to more than the {MAX_TEXT_MOTION_BYTES} bytes accepted for a text motion file (MAX_TEXT_MOTION_BYTES)"
        )
    return data.decode()
