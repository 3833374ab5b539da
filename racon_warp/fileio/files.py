"""File I/O shared by the project: atomic writes, and readers of files made by others.

- :func:`atomic_write`: write to a temporary file in the target's folder, flush it to disk,
  give it the permissions an ordinary ``open()`` would (``0o666 & ~umask``), then rename it over
  the target; on any failure (or a kill) the target is either the old file or the new one,
  never a partial one; no temporary file stays behind on a failure this process sees, and those
  of killed writers are removed by the next write of the same file.
- :func:`make_temp_dir`: a staging folder that ends with
  ``0o777 & ~umask`` like ``mkdir`` (``tempfile.mkdtemp`` always makes 0700).
- :func:`read_json`: JSON text whose decoding and parsing errors are all our error type.
- :func:`read_npz`: a ``.npz`` read with memory bounded by the declared sizes, which are checked
  against a budget and the machine's memory before anything is inflated; no pickles, no
  compression bombs.
"""

from __future__ import annotations

import glob
import json
import os
import re
import stat
import tempfile
import time
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

import numpy as np

from ..errors import RaconError
from ..limits import check_memory, cut

MAX_ARRAY_FILE_BYTES = 8 << 30
"""Largest numpy/zip payload any loader accepts [bytes] (8 GiB); larger declared sizes are refused."""


def current_umask() -> int:
    """The process umask, read without changing it where the OS allows."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o022)  # no way to read it without setting it elsewhere
    os.umask(mask)
    return mask


def atomic_write(path: str | Path, write: Callable[[BinaryIO], None]) -> Path:
    """Write ``path`` through ``write(file)``, atomically and with umask-respecting permissions."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}{TEMP_MARK}", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
            os.fchmod(f.fileno(), 0o666 & ~current_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    _remove_stale_temps(path)
    return path


STALE_TEMP_S = 600.0
"""Age [s] after which a temporary file of :func:`atomic_write` counts as left by a killed writer."""
TEMP_MARK = ".racon-tmp-"
"""What the name of every temporary file of :func:`atomic_write` carries between the target's
name and ``tempfile``'s 8 random characters (``.db.npz.racon-tmp-k3j_9x2a.tmp``): the only
names :func:`_remove_stale_temps` ever deletes, so a user's ``.db.npz.old.tmp`` is left alone."""


def _remove_stale_temps(path: Path) -> None:
    """Delete temporaries of ``path`` that a killed writer of this user left: names of exactly
    the form :func:`atomic_write` makes (:data:`TEMP_MARK`), regular files (never a link)
    owned by this user and older than :data:`STALE_TEMP_S` (a live writer's is younger)."""
    ours = re.compile(rf"\.{re.escape(path.name)}{re.escape(TEMP_MARK)}[a-z0-9_]{{8}}\.tmp")
    now = time.time()
    for old in path.parent.glob(f".{glob.escape(path.name)}{TEMP_MARK}*.tmp"):
        try:
            st = old.lstat()
            if (
                ours.fullmatch(old.name)
                and stat.S_ISREG(st.st_mode)
                and st.st_uid == os.getuid()
                and now - st.st_mtime > STALE_TEMP_S
            ):
                old.unlink()
        except OSError:
            pass


def make_temp_dir(parent: str | Path | None = None) -> Path:
    """A new empty folder under ``parent`` with ``mkdir``'s permissions (``0o777 & ~umask``)."""
    path = Path(tempfile.mkdtemp(dir=parent, prefix=".staging."))
    os.chmod(path, 0o777 & ~current_umask())
    return path


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def read_json(path: str | Path, what: str, error: type[RaconError] = RaconError, read=None):
    """The JSON value in the text file ``path``; any undecodable, malformed, absurdly nested or
    absurdly long-numbered text raises ``error`` (a :class:`RaconError`) naming the file
    (``what``: the kind of file, for the message). ``read(path) -> str`` reads the text (default:
    UTF-8; the motion loaders pass one that also decompresses ``.gz``)."""
    path = Path(path)
    try:
        text = read(path) if read is not None else path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise error(f"{path}: not a text file ({what} expected; byte {e.start} is not UTF-8)") from None
    return parse_json(text, str(path), what, error)


def parse_json(text: str, where: str, what: str, error: type[RaconError] = RaconError):
    """The JSON value of ``text``; malformed, absurdly nested or absurdly long-numbered text
    raises ``error`` prefixed by ``where`` (a file, or a file and line)."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise error(f"{where}: not valid {what} JSON (truncated?): {e.msg} at line {e.lineno}") from None
    except (ValueError, RecursionError) as e:  # numbers beyond int()'s digit limit, nesting beyond the stack
        raise error(f"{where}: not valid {what} JSON: {type(e).__name__}: {str(e)[:200]}") from None


def _npy_header(f: BinaryIO, where: str) -> tuple[tuple[int, ...], bool, np.dtype]:
    """Shape, Fortran order and dtype from a ``.npy`` header (no data read)."""
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            return np.lib.format.read_array_header_1_0(f)
        if version in ((2, 0), (3, 0)):
            return np.lib.format.read_array_header_2_0(f)
    except Exception as e:  # numpy parses the header with ast.literal_eval (no code runs), which raises many types
        raise RaconError(
            f"{where}: not a numpy array file (bad .npy header: {type(e).__name__}: {str(e)[:200]})"
        ) from None
    raise RaconError(f"{where}: unsupported .npy format version {version}")


def declared_bytes(shape: tuple[int, ...], dtype: np.dtype) -> int:
    return int(np.prod(shape, dtype=object)) * dtype.itemsize


def read_npy(f: BinaryIO, size: int, where: str, *, allow_object: bool = False):
    """One ``.npy`` array of ``size`` bytes in all from ``f``, its declared size checked first.

    Returns the array, or ``(header, f)`` positioned after the header when the dtype holds
    Python objects and ``allow_object`` (the caller unpickles it with its own rules).
    """
    start = f.tell()
    shape, fortran, dtype = _npy_header(f, where)
    if dtype.hasobject:
        if not allow_object:
            raise RaconError(f"{where}: holds Python objects (a pickle), which are refused")
        return (shape, fortran, dtype), f
    if any(n < 0 for n in shape):
        raise RaconError(f"{where}: declares a negative array shape {shape}")
    need = declared_bytes(shape, dtype)
    have = size - (f.tell() - start)
    if need > have or need > MAX_ARRAY_FILE_BYTES:
        raise RaconError(f"{where}: declares an array of shape {shape} ({need} bytes) but holds {max(have, 0)} bytes")
    try:
        data = bytearray()  # grows with the bytes really there, never with a declared size
        while len(data) < need:
            chunk = f.read(min(1 << 24, need - len(data)))
            if not chunk:
                raise RaconError(f"ends after {len(data)} of {need} bytes (truncated?)")
            data += chunk
        array = np.frombuffer(data, dtype=dtype)
        return array.reshape(shape[::-1]).transpose() if fortran else array.reshape(shape)
    except (ValueError, TypeError) as e:
        raise RaconError(f"{where}: unreadable array data: {e}") from None


MAX_NPZ_MEMBERS = 4096
"""Most members of a ``.npz`` read (a database has 18, an AMASS file about 8)."""


ZIP_ERRORS = (
    zipfile.BadZipFile, zipfile.LargeZipFile, zlib.error, OSError, EOFError, ValueError, NotImplementedError, RuntimeError,
)  # fmt: skip
"""What :mod:`zipfile` raises reading a damaged archive (RuntimeError: an encrypted entry;
zlib.error: a damaged deflated one)."""


def read_npz(
    path: str | Path, what: str, max_bytes: int | None = None, limit_name: str = "MAX_ARRAY_FILE_BYTES",
    check: Callable[[str, np.ndarray], None] | None = None,
) -> dict[str, np.ndarray]:  # fmt: skip
    """Every array of the ``.npz`` at ``path``; ``what`` names the file kind in errors.

    What the archive declares its members expand to is checked before any is inflated: at most
    ``max_bytes`` (default :data:`MAX_ARRAY_FILE_BYTES`; named ``limit_name`` in the message) and at most what this machine can hold
    (:func:`~racon_warp.limits.check_memory`). The budget is on the expanded size, not on how
    well a file compresses: a legitimate file of zeros loads, a small file that expands past
    the budget or the memory is refused before its bulk is allocated; each member is then read
    with no more bytes than it declares (:func:`read_npy`), smallest first, and handed to
    ``check(name, array)`` as it is read: a format's own checks of its small members refuse a
    file before its largest members are inflated."""
    path = Path(path)
    max_bytes = MAX_ARRAY_FILE_BYTES if max_bytes is None else max_bytes
    try:
        with zipfile.ZipFile(path) as z:
            members = z.infolist()
            if len(members) > MAX_NPZ_MEMBERS:
                raise RaconError(
                    f"{path}: {len(members)} archive members, more than the {MAX_NPZ_MEMBERS} of a {what} (MAX_NPZ_MEMBERS)"
                )
            total = sum(info.file_size for info in members)
            if total > max_bytes:
                raise RaconError(
                    f"{path}: declares {total} bytes of arrays, more than the {max_bytes} accepted for a {what} ({limit_name})"
                )
            check_memory(total, str(path), f"its {len(members)} arrays")
            arrays = {}
            for info in sorted(members, key=lambda i: i.file_size):
                name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
                where = f"{path}: field {cut(name, 60)!r}"
                if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
                    raise RaconError(f"{where}: unsupported zip compression {info.compress_type}")
                if name in arrays:
                    raise RaconError(f"{where}: appears twice in the archive")
                with z.open(info) as f:
                    arrays[name] = read_npy(f, info.file_size, where)
                if check is not None:
                    check(name, arrays[name])
            return arrays
    except RaconError:
        raise
    except FileNotFoundError:
        raise
    except ZIP_ERRORS as e:
        raise RaconError(f"{path}: not a readable {what} (.npz archive; truncated?): {e}") from None


def check_output_file(
    path: str | Path, what: str, *, suffixes: tuple[str, ...] = (), overwrite: bool = True, ours: Callable[[Path], bool] | None = None,
    make_folder: bool = False,
) -> Path:  # fmt: skip
    """Validate an output file before any work starts: a known suffix (when ``suffixes`` are
    given), an existing writable folder, not a folder, and never a non-regular file (a device
    node or pipe that the atomic rename would replace). An existing regular file is replaced only
    with ``overwrite`` or when ``ours(path)`` recognises it as one of our own files of this kind
    (a database being rebuilt). With ``make_folder`` a missing folder is fine when the writer
    creates it (:func:`atomic_write` does) below an existing one. Raises :class:`RaconError`
    naming the path."""
    path = Path(path)
    if suffixes and path.suffix.lower() not in suffixes:
        raise RaconError(f"{what} output {path} must end in {' or '.join(suffixes)}")
    folder = path.parent
    while make_folder and not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        raise RaconError(
            f"cannot write {path}: folder {folder} does not exist"
            if not folder.exists()
            else f"cannot write {path}: {folder} is not a folder"
        )
    if not os.access(folder, os.W_OK | os.X_OK):
        raise RaconError(f"cannot write {path}: folder {folder} is not writable")
    if path.is_dir():
        raise RaconError(f"cannot write {path}: it is a folder")
    if path.exists() or path.is_symlink():
        if not path.is_file() or path.is_symlink():
            raise RaconError(f"cannot write {path}: it exists and is not a regular file")
        if not overwrite and not (ours is not None and ours(path)):
            mine = f" and is not a {what} written by racon" if ours is not None else ""
            raise RaconError(f"{path} exists{mine}; pass --overwrite to replace it")
    return path


__all__ = [
    "MAX_ARRAY_FILE_BYTES",
    "ZIP_ERRORS",
    "atomic_write",
    "check_output_file",
    "current_umask",
    "make_temp_dir",
    "parse_json",
    "read_json",
    "read_npy",
    "read_npz",
]
