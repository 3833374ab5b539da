"""Output files of the exporters: checked before any work starts, written atomically.

Output paths are checked with :func:`racon_warp.fileio.files.check_output_file`. Writers that can fill a
file object use :func:`racon_warp.fileio.files.atomic_write`; USD's layer export
and ffmpeg need a path, so :func:`atomic_output` hands them a temporary path beside the target
(same suffix, so the format follows it) with the same guarantees: the target is the old file or
the complete new one, with ordinary (umask) permissions, and nothing stays behind on failure.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

from ..fileio.files import current_umask


@contextlib.contextmanager
def atomic_output(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` with the same suffix; when the block succeeds,
    flush it to disk, give it umask permissions and rename it onto ``path``; on any error
    remove it."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
            os.fchmod(f.fileno(), 0o666 & ~current_umask())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
