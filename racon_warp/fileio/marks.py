"""Racon's mark on the files it writes, and how it recognises them again.

A command replaces an existing output without ``--overwrite`` only when the file carries this
mark (its own output of an earlier run: rerunning a command or the README's tour just works); any
other file is refused (:func:`racon_warp.fileio.files.check_output_file` with ``ours=written_by_racon``).
Where each kind of file carries it:

- PNG (``racon plot``): a ``tEXt`` chunk ``Comment`` = :data:`MARK` before the image data;
- GIF (``racon export video``): a comment extension :data:`MARK`;
- MP4: the container's ``comment`` metadata :data:`MARK`;
- USD (``racon export usd``): the root layer's ``comment`` :data:`MARK`;
- a retrieval log (``racon play --log``, ``.jsonl``): every line is a retrieval event as racon
  writes it (the mark is the format itself, so that each line stays one plain event);
- ``eval.json``: the top-level key ``"written_by": MARK``; ``eval.md``: its first line, the
  heading ``# racon eval: ...``;
- ``.pt`` (``racon export policy``, TorchScript): the archive's extra file ``extra/written_by`` =
  :data:`MARK`; (``racon export checkpoint``, a compact checkpoint): the key
  ``"written_by": MARK``, found in the archive's ``data.pkl`` by walking its opcodes. A training
  checkpoint carries no mark: its run folder is claimed by the run (``racon train``), and a
  compact export never replaces one unasked;
- ``.onnx`` (``racon export policy``): the model's metadata ``written_by`` = :data:`MARK`.
"""

from __future__ import annotations

import json
import pickletools
import zipfile
from pathlib import Path

from .files import ZIP_ERRORS

MARK = "written by racon_warp"
"""The text of the mark."""
MARK_KEY = "written_by"
"""The name the mark goes under where a format names its entries (JSON, checkpoints, metadata)."""
_MARK_BYTES = MARK.encode()
RETRIEVAL_LOG_KEYS = frozenset(("step", "t", "env", "clip", "database"))
"""The keys of one line of a retrieval log."""
EVAL_MD_HEADING = "# racon eval: "
"""How the first line of ``eval.md`` starts."""
_SCAN_CHUNK = 1 << 20
"""Bytes read at a time while looking for the mark in a binary file [bytes]."""


def _contains_mark(path: Path) -> bool:
    """Whether the bytes of :data:`MARK` occur in the file (read in chunks, overlapping by the
    mark's length, so that a mark across a chunk border is found)."""
    tail = b""
    with open(path, "rb") as f:
        while chunk := f.read(_SCAN_CHUNK):
            window = tail + chunk
            if _MARK_BYTES in window:
                return True
            tail = window[-(len(_MARK_BYTES) - 1) :]
    return False


def _png_marked(path: Path) -> bool:
    """Whether the PNG's text chunks before its image data hold ``Comment`` = :data:`MARK`."""
    with open(path, "rb") as f:
        if f.read(8) != b"\x89PNG\r\n\x1a\n":
            return False
        while header := f.read(8):
            if len(header) < 8:
                return False
            size, kind = int.from_bytes(header[:4], "big"), header[4:]
            if kind in (b"IDAT", b"IEND") or size > 1 << 20:
                return False
            data = f.read(size)
            f.read(4)  # CRC
            if kind == b"tEXt" and data == b"Comment\x00" + _MARK_BYTES:
                return True
    return False


def _retrieval_log(path: Path) -> bool:
    lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    try:
        return bool(lines) and all(set(json.loads(line)) == RETRIEVAL_LOG_KEYS for line in lines)
    except (ValueError, TypeError):  # not JSON, or a line that is not an object
        return False


def _eval_json(path: Path) -> bool:
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError):
        return False
    return isinstance(value, dict) and value.get(MARK_KEY) == MARK


def _eval_md(path: Path) -> bool:
    with open(path, encoding="utf-8", errors="replace") as f:
        return f.readline().startswith(EVAL_MD_HEADING)


def _torch_archive_marked(path: Path) -> bool:
    """Whether the torch zip archive holds the mark: TorchScript's ``<archive>/extra/written_by``
    of :data:`MARK`, or a pickle (``<archive>/data.pkl``, no larger than :data:`_MAX_PICKLE`)
    holding the key ``written_by`` with the value :data:`MARK`. Only uncompressed entries are
    read (torch writes no other); nothing is unpickled."""
    try:
        with zipfile.ZipFile(path) as archive:
            for info in archive.infolist():
                if info.compress_type != zipfile.ZIP_STORED or info.flag_bits & 0x1:  # compressed, encrypted
                    continue
                if info.filename.endswith(f"/extra/{MARK_KEY}") and info.file_size == len(_MARK_BYTES):
                    return archive.read(info) == _MARK_BYTES
                if info.filename.endswith("/data.pkl") and info.file_size <= _MAX_PICKLE:
                    return _pickle_holds_mark(archive.read(info))
    except ZIP_ERRORS:
        return False  # not a zip, or one zipfile cannot read: not racon's
    return False


def _pickle_holds_mark(data: bytes) -> bool:
    """Whether the pickle ``data`` pushes the string :data:`MARK_KEY` and, as the next string,
    :data:`MARK` (a dict's key and its value, memo opcodes between them), read opcode by opcode
    with :mod:`pickletools` (which runs nothing). A text that merely contains the mark is not it."""
    if _MARK_BYTES not in data:  # most files: no walk
        return False
    previous = None
    try:
        for opcode, arg, _ in pickletools.genops(data):
            if isinstance(arg, str) and "UNICODE" in opcode.name:
                if previous == MARK_KEY and arg == MARK:
                    return True
                previous = arg
            elif opcode.name not in ("BINPUT", "LONG_BINPUT", "MEMOIZE", "PUT"):
                previous = None
    except (ValueError, EOFError, UnicodeDecodeError):  # a garbled pickle: not racon's
        return False
    return False


_MAX_PICKLE = 64 << 20
"""Largest ``data.pkl`` [bytes] read to look for the mark (a checkpoint's is a few MB)."""
_BY_SUFFIX = {
    ".png": _png_marked, ".gif": _contains_mark, ".mp4": _contains_mark, ".usd": _contains_mark, ".usda": _contains_mark,
    ".usdc": _contains_mark, ".jsonl": _retrieval_log, ".json": _eval_json, ".md": _eval_md, ".pt": _torch_archive_marked,
    ".onnx": _contains_mark,
}  # fmt: skip


def written_by_racon(path: str | Path) -> bool:
    """Whether the existing file ``path`` carries racon's mark for its kind (by suffix; a kind
    without a mark: False). Unreadable files are not racon's."""
    path = Path(path)
    check = _BY_SUFFIX.get(path.suffix.lower())
    try:
        return check is not None and check(path)
    except OSError:
        return False


__all__ = ["EVAL_MD_HEADING", "MARK", "MARK_KEY", "RETRIEVAL_LOG_KEYS", "written_by_racon"]
