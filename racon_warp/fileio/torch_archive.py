"""torch's zip archives (``torch.save`` files) read as data, never unpickled: the reader of
racon's checkpoints (:mod:`racon_warp.learning.checkpoint` checks the schema on top).

Not even ``torch.load(weights_only=True)``, whose restricted unpickler still hands file-chosen
storage offsets, sizes, strides and dtypes to torch's rebuild functions: :func:`read_archive`
walks the opcodes of the archive's ``data.pkl`` itself
(:class:`~racon_warp.fileio.pickle_data.PickleReader`, as the AMP motion reader does) and makes
every tensor from its storage record's raw bytes, with a dtype of :data:`_STORAGE_DTYPES` and its
extent checked against the record before torch sees it.
"""

from __future__ import annotations

import math
import re
import zipfile
from collections import OrderedDict
from pathlib import Path

import torch

from ..errors import CheckpointError
from .pickle_data import Name, PickleReader, Pseudo, brief, same

MAX_CHECKPOINT_BYTES = 4 << 30
"""Largest checkpoint read [bytes] (4 GiB, declared sizes included); beyond it a file is refused."""
MAX_TENSOR_EXTENT = MAX_CHECKPOINT_BYTES
"""Largest size, stride or storage offset of a checkpoint tensor [elements]: no element of a
checkpoint lies beyond its bytes, and torch keeps these as int64 (2^63 raises a TypeError)."""
MAX_CHECKPOINT_DEPTH = 32
"""Deepest nesting of dicts, lists and tuples accepted in a checkpoint (ours nest 7 deep: the
optimiser state of a learner, one parameter's moments, a tensor's arguments)."""
MAX_CHECKPOINT_VALUES = 1_000_000
"""Most values a checkpoint's pickle may build: each opcode counts one, a value referenced
again counts its size again. A full checkpoint of ours builds about 10,000."""

_STORAGE_DTYPES = {
    "FloatStorage": torch.float32, "DoubleStorage": torch.float64, "LongStorage": torch.int64, "IntStorage": torch.int32,
    "ByteStorage": torch.uint8, "BoolStorage": torch.bool,
}  # fmt: skip
"""The dtypes a checkpoint's tensors may have, by the storage class ``torch.save`` names for
each (ours hold float32 weights, int64 and int32 counters and indices, uint8 generator states;
float64 and bool are admitted for states of that kind)."""
_LOCATION = re.compile(r"cpu|cuda(:\d{1,3})?")
"""Devices a storage may have been saved from; every tensor is made on the CPU."""
_RECORD_KEY = re.compile(r"\d{1,12}")
_LEGACY_MAGIC = b"\x80\x02\x8a\x0al\xfc\x9cF\xf9 j\xa8P\x19"
"""How a legacy (pre-1.6, not zip) torch file starts: a pickled magic number."""
_ZIP_ERRORS = (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, RuntimeError, NotImplementedError)
"""What :mod:`zipfile` raises on a damaged archive (RuntimeError: an encrypted entry)."""
_RECORD_CHUNK = 1 << 24
"""Bytes of a storage record read at a time [bytes]: reading never holds a second copy of it."""


class _Storage(Pseudo):
    """Storage record ``data/<key>`` of the archive as ``numel`` elements of ``dtype``: a new
    fixed-size storage holding the record's bytes, which only a tensor built here may hold."""

    what = "torch storage"

    def __init__(self, key: str, storage: torch.UntypedStorage, dtype: torch.dtype, numel: int):
        self.key, self.storage, self.dtype, self.numel = key, storage, dtype, numel


def _module_metadata(value) -> bool:
    """Whether ``value`` is what ``state_dict()`` puts in a state dict's ``_metadata``: the
    version of each module's entries, ``{module prefix: {'version': int}}``."""
    return (
        type(value) is OrderedDict
        and not vars(value)
        and all(
            isinstance(k, str) and type(v) is dict and all(isinstance(a, str) and type(b) is int for a, b in v.items())
            for k, v in value.items()
        )
    )


class _CheckpointReader(PickleReader):
    """The value of a checkpoint's ``data.pkl``, by :class:`~racon_warp.fileio.pickle_data.PickleReader`.

    Admitted besides plain data, as ``torch.save`` writes them: ``OrderedDict`` (state dicts,
    with the ``_metadata`` their BUILD sets), storages as persistent references
    ``('storage', <torch.FloatStorage...>, key, device, numel)``, and tensors as
    ``_rebuild_tensor_v2(storage, offset, size, stride, requires_grad, OrderedDict())``. Each
    storage record is read once, of exactly the size its reference declares; each tensor is a
    view of it whose size, stride and offset are whole numbers >= 0 that stay inside it, checked
    here before torch makes the view (torch would grow a resizable storage to fit). Views that
    repeat their storage (stride 0) are counted by what a copy takes in :func:`_check_tensor_bytes`.
    """

    admitted = {
        ("collections", "OrderedDict"): "OrderedDict",
        ("torch._utils", "_rebuild_tensor_v2"): "rebuild_tensor",
    } | {("torch", name): name for name in _STORAGE_DTYPES}

    def __init__(self, path: Path, archive: zipfile.ZipFile, prefix: str):
        super().__init__(
            max_depth=(MAX_CHECKPOINT_DEPTH, "MAX_CHECKPOINT_DEPTH"),
            max_items=(MAX_CHECKPOINT_VALUES, "MAX_CHECKPOINT_VALUES"),
        )
        self.path, self.archive, self.prefix = path, archive, prefix
        self.storages: dict[str, _Storage] = {}

    def refuse(self, what: str) -> CheckpointError:
        return CheckpointError(f"{self.path}: checkpoint refused: {what}")

    def garbled(self, what: str) -> CheckpointError:
        return CheckpointError(f"{self.path}: not a readable racon checkpoint (garbled or truncated pickle: {what})")

    def call(self, func: Name, args: tuple):
        if func.name == "OrderedDict" and same(args, ()):
            return self.new(OrderedDict())
        if func.name == "rebuild_tensor" and len(args) == 6:
            return self.tensor(*args)
        raise self.refuse(f"{func.name} called with {brief(args)}")

    def build(self, obj, state):
        """BUILD: only the one ``torch.save`` writes, a state dict's ``_metadata`` (which
        ``load_state_dict`` hands to the modules), set once."""
        if (
            type(obj) is OrderedDict
            and not vars(obj)
            and isinstance(state, dict)
            and list(state) == ["_metadata"]
            and _module_metadata(state["_metadata"])
        ):
            obj._metadata = state["_metadata"]
            return obj
        raise self.refuse(f"BUILD of a {self.describe(obj)} with state {brief(state)}")

    def persistent(self, pid) -> _Storage:
        ok = (
            isinstance(pid, tuple)
            and len(pid) == 5
            and same(pid[0], "storage")
            and isinstance(pid[1], Name)
            and pid[1].name in _STORAGE_DTYPES
        )
        if not (
            ok
            and isinstance(pid[2], str)
            and _RECORD_KEY.fullmatch(pid[2])
            and isinstance(pid[3], str)
            and _LOCATION.fullmatch(pid[3])
            and type(pid[4]) is int
            and pid[4] >= 0
        ):
            raise self.refuse(
                f"persistent reference {brief(pid)} (a storage is ('storage', <one of {', '.join(_STORAGE_DTYPES)}>, key, device, size))"
            )
        _, kind, key, _, numel = pid
        dtype = _STORAGE_DTYPES[kind.name]
        known = self.storages.get(key)
        if known is None:
            known = self.storages[key] = _Storage(key, self.record(key, numel * dtype.itemsize, dtype), dtype, numel)
        elif (known.dtype, known.numel) != (dtype, numel):  # torch.load would reuse the first silently
            raise self.refuse(f"storage {key} referenced as {known.numel} {known.dtype} and as {numel} {dtype}")
        return known

    def record(self, key: str, nbytes: int, dtype: torch.dtype) -> torch.UntypedStorage:
        """Storage record ``key`` as a new fixed-size storage of its bytes, which must be ``nbytes``."""
        name = f"{self.prefix}data/{key}"
        try:
            info = self.archive.getinfo(name)
        except KeyError:
            raise self.garbled(f"storage record {name} is missing") from None
        if info.file_size != nbytes:
            raise self.garbled(f"storage {key} declares {nbytes} bytes, its record holds {info.file_size}")
        data = bytearray(nbytes)  # at most the record's size, which the archive's size bounds
        view = memoryview(data)
        try:
            with self.archive.open(info) as f:
                done = 0
                while done < nbytes:
                    n = f.readinto(view[done : done + _RECORD_CHUNK])
                    if not n:
                        raise EOFError(f"record {name} ends after {done} of {nbytes} bytes")
                    done += n
        except _ZIP_ERRORS as e:
            raise CheckpointError(f"{self.path}: not a readable racon checkpoint (damaged zip archive: {e})") from None
        if dtype == torch.bool and data.translate(None, b"\x00\x01"):
            raise self.refuse(f"bool storage {key} holds bytes other than 0 and 1")
        if not nbytes:
            return torch.UntypedStorage(0)
        # frombuffer: a storage that cannot be resized, so no view can grow it
        return torch.frombuffer(data, dtype=torch.uint8).untyped_storage()

    def tensor(self, storage, offset, size, stride, requires_grad, hooks) -> torch.Tensor:
        """``_rebuild_tensor_v2``'s tensor, a view of ``storage`` checked to lie inside it."""
        if not isinstance(storage, _Storage):
            raise self.refuse(f"a tensor whose storage is a {self.describe(storage)}")
        dims_ok = isinstance(size, tuple) and isinstance(stride, tuple) and len(size) == len(stride) <= 64
        if not (dims_ok and all(type(n) is int and 0 <= n <= MAX_TENSOR_EXTENT for n in (offset, *size, *stride))):
            raise self.refuse(
                f"a tensor of size {brief(size)}, stride {brief(stride)} at offset {brief(offset)} "
                f"(whole numbers >= 0, at most MAX_TENSOR_EXTENT = {MAX_TENSOR_EXTENT}; a stride per size)"
            )
        if type(requires_grad) is not bool or (requires_grad and not storage.dtype.is_floating_point):
            raise self.refuse(f"a {storage.dtype} tensor with requires_grad {brief(requires_grad)}")
        if not (type(hooks) is OrderedDict and not hooks and not vars(hooks)):
            raise self.refuse(f"a tensor with backward hooks {brief(hooks)}")
        numel = math.prod(size)
        if numel * storage.dtype.itemsize >= 1 << 63:  # torch's byte count would wrap (to 0 for 2^62 floats)
            raise self.refuse(f"a tensor of size {size}: {numel} elements, more than torch can count in bytes")
        end = offset + sum((n - 1) * s for n, s in zip(size, stride, strict=True)) + 1 if numel else offset
        if end > storage.numel:
            raise self.refuse(
                f"a tensor of size {size}, stride {stride} at offset {offset} reaches element {end} of storage {storage.key}, which holds {storage.numel}"
            )
        t = torch.empty(0, dtype=storage.dtype).set_(storage.storage, offset, size, stride)
        t.requires_grad = requires_grad
        return t


def read_archive(path: Path):
    """The value of the checkpoint at ``path``, read as data by :class:`_CheckpointReader` from
    torch's zip archive: uncompressed records whose sizes fit in the file (so nothing expands),
    one ``<name>/data.pkl``, little-endian storages. A legacy (non-zip) torch file, a TorchScript
    archive or any other file is refused with one line."""
    size = path.stat().st_size
    if size > MAX_CHECKPOINT_BYTES:
        raise CheckpointError(f"{path}: {size} bytes is more than the {MAX_CHECKPOINT_BYTES} accepted for a checkpoint")
    try:
        archive = zipfile.ZipFile(path)
    except _ZIP_ERRORS + (ValueError,) as e:
        with open(path, "rb") as f:
            legacy = f.read(len(_LEGACY_MAGIC)) == _LEGACY_MAGIC
        what = (
            "a legacy (non-zip) torch file: load it with torch and save it again"
            if legacy
            else f"not a torch zip archive: {e}"
        )
        raise CheckpointError(f"{path}: not a racon checkpoint ({what})") from None
    with archive:
        infos = archive.infolist()
        names = [i.filename for i in infos]
        pickles = [n for n in names if n.endswith("/data.pkl") and n.count("/") == 1]
        if len(pickles) == 1 and pickles[0].replace("data.pkl", "constants.pkl") in names:
            raise CheckpointError(f"{path}: not a racon checkpoint (a TorchScript archive, not a torch.save file)")
        declared = sum(i.file_size for i in infos)
        if declared > size or any(i.compress_type != zipfile.ZIP_STORED for i in infos):
            # torch writes stored (uncompressed) records: their sizes must fit in the file itself
            raise CheckpointError(
                f"{path}: not a racon checkpoint (compressed records, or {declared} bytes of records in a {size}-byte file)"
            )
        if len(set(names)) != len(names):
            raise CheckpointError(f"{path}: not a racon checkpoint (a zip entry appears twice)")
        if len(pickles) != 1:
            raise CheckpointError(f"{path}: not a racon checkpoint (a zip file, but not one written by torch.save)")
        prefix = pickles[0][: -len("data.pkl")]
        try:
            byteorder = archive.read(prefix + "byteorder") if prefix + "byteorder" in names else b"little"
            body = archive.read(pickles[0])
        except _ZIP_ERRORS as e:
            raise CheckpointError(f"{path}: not a readable racon checkpoint (damaged zip archive: {e})") from None
        if byteorder != b"little":
            raise CheckpointError(
                f"{path}: checkpoint refused: storages of byte order {brief(byteorder)} (racon reads little-endian checkpoints)"
            )
        return _CheckpointReader(path, archive, prefix).read(body)


__all__ = ["MAX_CHECKPOINT_BYTES", "MAX_CHECKPOINT_DEPTH", "MAX_CHECKPOINT_VALUES", "MAX_TENSOR_EXTENT", "read_archive"]
