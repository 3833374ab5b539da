"""Checkpoint files: written atomically with the last K kept, read as data without running any code.

A checkpoint is ``torch.save`` of a dict (:data:`SCHEMA`): tensors, dicts, lists, strings and
numbers only. It is never unpickled, not even by ``torch.load(weights_only=True)``, whose
restricted unpickler still hands file-chosen storage offsets, sizes, strides and dtypes to
torch's rebuild functions: :func:`load_checkpoint` walks the opcodes of the archive's
``data.pkl`` itself (:class:`~racon_warp.fileio.pickle_data.PickleReader`, as the AMP motion reader
does) and makes every tensor here from its storage record's raw bytes, with a dtype of
:data:`_STORAGE_DTYPES` and its extent checked against the record before torch sees it. On top
of that, :func:`load_checkpoint` checks the
version (:data:`CHECKPOINT_VERSION` only: no checkpoint of an older layout exists), every
required key and its type, that every weight, normaliser, optimizer moment and
retrieval statistic is finite, and that the checkpoint was trained on our skeleton — on the host,
before anything is built from it. :func:`save_checkpoint` applies the same check before writing,
so no file a run leaves behind fails to load.
"""

from __future__ import annotations

import logging
import math
import re
import zipfile
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch

from ..character import load_skeleton, skeleton_fingerprint
from ..errors import RaconError
from ..fileio.files import atomic_write
from ..fileio.pickle_data import Name, PickleReader, Pseudo, brief, same
from ..limits import MAX_ACTION_DIM, MAX_ITERATION, MAX_OBS_DIM, reading
from ..motion.database import CONTACT_RULES
from ..retrieval.knn import METRICS

log = logging.getLogger(__name__)

CHECKPOINT_VERSION = 4
"""The layout of :data:`SCHEMA`, the configuration one tree with the environment's nested as
``config.env``. Versions 2 and 3 had converters until no file of either remained; any other
version is refused with one line."""
KEEP_LAST = 5
"""Periodic checkpoints ``model_<iteration>.pt`` kept per run folder (``model_last.pt`` besides)."""
MAX_CHECKPOINT_BYTES = 4 << 30
"""Largest checkpoint read [bytes] (4 GiB, declared sizes included); beyond it a file is refused."""
MAX_CHECKPOINT_TENSOR_BYTES = 1 << 30
"""Most bytes a checkpoint's tensors may take in all once copied [bytes] (1 GiB, or twice what
their storages hold where that is more: a full checkpoint of 16k environments holds ~150 MB). Each tensor counts its
elements, not its storage: a view that repeats its storage (stride 0, overlapping strides) takes
its full size when checked or copied, so a small file cannot ask for gigabytes."""
MAX_TENSOR_EXTENT = MAX_CHECKPOINT_BYTES
"""Largest size, stride or storage offset of a checkpoint tensor [elements]: no element of a
checkpoint lies beyond its bytes, and torch keeps these as int64 (2^63 raises a TypeError)."""
MAX_CHECKPOINT_DEPTH = 32
"""Deepest nesting of dicts, lists and tuples accepted in a checkpoint (ours nest 7 deep: the
optimiser state of a learner, one parameter's moments, a tensor's arguments)."""
MAX_CHECKPOINT_VALUES = 1_000_000
"""Most values a checkpoint's pickle may build: each opcode counts one, a value referenced
again counts its size again. A full checkpoint of ours builds about 10,000."""

_NONE = type(None)
SCHEMA: dict[str, tuple[type, ...]] = {
    "version": (int,),
    "iteration": (int,),
    "config": (dict,),
    "skeleton": (str,),
    "state_dim": (int,),
    "obs_dims": (dict,),
    "action_dims": (dict,),
    "databases": (list, dict),
    "controller": (dict,),
    "retriever": (dict, _NONE),
    "discriminator": (dict, _NONE),
    "disc_optimizer": (dict, _NONE),
    "retrieval": (dict,),
}
"""Required keys and their types: ``retrieval`` is {key_mean, key_std: lists of floats, metric:
str}. Optional: ``rng`` (:func:`rng_state`); ``env`` (environment state, tensors, checked against
the run by ``RaconEnv.check_state_dict`` when it is loaded); ``replay`` ({data: (rows, dim) float
tensor, size, head: ints}); ``commands_advanced`` (bool: the environment drew the next decision's commands already); ``latents`` (ASE's skill latents, {z:
(N, latent_dim) float, steps_left: (N,) int64}, checked against the run when loaded); anything
else is ignored."""
POLICY_KEYS = ("actor_state_dict", "critic_state_dict")
"""Required keys of a PPO learner's entry (rsl-rl ``PPO.save``); ``optimizer_state_dict`` is
optional (the compact resume checkpoint has none)."""
_CHECKED_FINITE = (
    "controller",
    "retriever",
    "discriminator",
    "disc_optimizer",
    "retrieval",
    "env",
    "replay",
    "latents",
)
_PERIODIC = re.compile(r"model_(\d+)\.pt")


class CheckpointError(RaconError):
    """A checkpoint file that is not one of ours, is damaged, or does not fit this run."""


def save_checkpoint(state: dict, path: str | Path, keep_last: int | None = KEEP_LAST) -> Path:
    """Check ``state`` against the schema, write it to ``path`` atomically (permissions from the
    umask), then delete all but the newest ``keep_last`` ``model_<iteration>.pt`` in its folder."""
    path = Path(path)
    validate_checkpoint(state, f"checkpoint to write ({path})")
    atomic_write(path, lambda f: torch.save(state, f))
    if keep_last is not None and keep_last > 0:
        periodic = sorted((int(m.group(1)), p) for p in path.parent.iterdir() if (m := _PERIODIC.fullmatch(p.name)))
        for _, old in periodic[:-keep_last]:
            old.unlink(missing_ok=True)
    return path


def load_checkpoint(path: str | Path, expect_config: str | None = None) -> dict:
    """Read and check a checkpoint: no code from the file runs; errors name the file and the key."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    with reading(path):
        return _load_checkpoint(path, expect_config)


def _load_checkpoint(path: Path, expect_config: str | None) -> dict:
    ckpt = read_archive(path)
    validate_checkpoint(ckpt, str(path))
    from .configs import TrainConfig  # here: configs import the environment's modules (torch)

    try:  # every reader builds the configuration from it: a mistyped tree fails here, once
        TrainConfig.from_dict(ckpt["config"])
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: key 'config': {e}") from None
    if expect_config is not None and ckpt["config"]["name"] != expect_config:
        raise CheckpointError(f"{path}: checkpoint of config {ckpt['config']['name']!r}, not {expect_config!r}")
    return ckpt


RESUME_ONLY_KEYS = ("env", "rng", "replay", "commands_advanced", "latents")
"""What only an exact continuation reads (the environment's state, the generators, the
discriminator replay); a compact checkpoint drops them with the optimiser moments."""


def compact_checkpoint(ckpt: dict) -> dict:
    """The compact form of a checkpoint: the networks, normalisers, configuration and retrieval
    statistics (what play, evaluation, export and a resume need), without optimiser moments,
    environment state, generators or replay. A run resumed from it starts new Adam moments at the
    configured learning rate, fresh environments and an empty replay; the rest continues (weights,
    action noise, iteration count). The campaign commits this form (``checkpoints/``)."""
    out = {k: v for k, v in ckpt.items() if k not in RESUME_ONLY_KEYS}
    for name in ("controller", "retriever"):
        if out.get(name) is not None:
            out[name] = {k: v for k, v in out[name].items() if k != "optimizer_state_dict"}
    out["disc_optimizer"] = None
    return out


def retrieval_stats(ckpt: dict) -> tuple[np.ndarray, np.ndarray]:
    """The (mean, std) (D,) float32 retrieval normalisation a checkpoint's weights were learned in."""
    return tuple(np.asarray(ckpt["retrieval"][k], np.float32) for k in ("key_mean", "key_std"))


def latest_checkpoint(folder: str | Path) -> Path | None:
    """The newest checkpoint in ``folder``, chosen by its name without reading any: the
    ``model_<iteration>.pt`` of the highest iteration, or ``model_last.pt`` (what a run writes at
    its end) unless that periodic one was written after it (a run resumed in the folder and
    stopped before its end); ``None`` when there is none. Writes are atomic
    (:func:`save_checkpoint`), so a killed run leaves no partial file to skip."""
    folder = Path(folder)
    periodic = sorted((int(m.group(1)), p) for p in folder.glob("model_*.pt") if (m := _PERIODIC.fullmatch(p.name)))
    newest = periodic[-1][1] if periodic else None
    last = folder / "model_last.pt"
    if not last.is_file():
        return newest
    if newest is not None and newest.stat().st_mtime_ns > last.stat().st_mtime_ns:
        return newest
    return last


RUN_LOG = "metrics.jsonl"
"""A run folder's per-iteration log (one JSON line per iteration), beside its checkpoints."""


def run_files(folder: str | Path) -> list[Path]:
    """What a training run leaves in its folder and a new run there would replace or prune:
    ``model_<iteration>.pt``, ``model_last.pt`` and ``metrics.jsonl`` (sorted; [] for no folder)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(
        p
        for p in folder.iterdir()
        if p.is_file() and (_PERIODIC.fullmatch(p.name) or p.name in ("model_last.pt", RUN_LOG))
    )


def checkpoint_iteration(path: str | Path) -> int:
    """The iteration a periodic checkpoint's name holds (``model_150.pt``: 150); -1 for any other
    name (``model_last.pt``, ``metrics.jsonl``)."""
    m = _PERIODIC.fullmatch(Path(path).name)
    return int(m.group(1)) if m else -1


def checkpoint_file(path: str | Path) -> Path:
    """``path`` itself when it is not a folder; for a run folder, its newest checkpoint by name
    (:func:`latest_checkpoint`; what ``racon train --out`` wrote), which alone is then read and
    checked. Every command that takes a checkpoint takes either."""
    path = Path(path)
    if not path.is_dir():
        return path
    found = latest_checkpoint(path)
    if found is None:
        raise CheckpointError(f"no checkpoint in {path} (model_*.pt)")
    return found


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


def validate_checkpoint(ckpt, where: str) -> None:
    """Raise :class:`CheckpointError` naming ``where`` and the key if ``ckpt`` breaks the schema."""
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{where}: not a racon checkpoint (holds a {type(ckpt).__name__}, not a dict)")
    version = ckpt.get("version")
    if type(version) is not int or version != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{where}: checkpoint version {version!r:.40}, this racon_warp reads version {CHECKPOINT_VERSION}"
        )
    for key, types in SCHEMA.items():
        if key not in ckpt:
            raise CheckpointError(f"{where}: key {key!r} is missing")
        value = ckpt[key]
        if not isinstance(value, types) or isinstance(value, bool):
            names = " or ".join("None" if t is _NONE else t.__name__ for t in types)
            raise CheckpointError(f"{where}: key {key!r} must be {names}, got {type(value).__name__}")
    ours = skeleton_fingerprint(load_skeleton())
    if ckpt["skeleton"] != ours:
        raise CheckpointError(f"{where}: trained on another skeleton ({ckpt['skeleton']:.40}), ours is {ours}")
    MAX_ITERATION.check(ckpt["iteration"], where, "key 'iteration'", CheckpointError)
    MAX_OBS_DIM.check(ckpt["state_dim"], where, "key 'state_dim'", CheckpointError, low=1)
    if not isinstance(ckpt["config"].get("name"), str):
        raise CheckpointError(f"{where}: key 'config.name' is missing or not a string")
    for name in ("controller", "retriever"):
        for sizes in ("obs_dims", "action_dims"):
            dim = ckpt[sizes].get(name)
            if not isinstance(dim, int):
                raise CheckpointError(f"{where}: key '{sizes}.{name}' must be an int > 0, got {brief(dim)}")
            (MAX_OBS_DIM if sizes == "obs_dims" else MAX_ACTION_DIM).check(
                dim, where, f"key '{sizes}.{name}'", CheckpointError, low=1
            )
        learner = ckpt[name]
        if learner is not None:
            for key in POLICY_KEYS:
                if not isinstance(learner.get(key), dict):
                    raise CheckpointError(f"{where}: key '{name}.{key}' is missing or not a dict")
    _check_databases(ckpt["databases"], where)
    _check_retrieval(ckpt["retrieval"], where)
    for name in ("controller", "retriever"):
        opt = (ckpt[name] or {}).get("optimizer_state_dict")
        if opt is not None and not isinstance(opt, dict):
            raise CheckpointError(f"{where}: key '{name}.optimizer_state_dict' must be a dict")
    if "rng" in ckpt:
        _check_rng(ckpt["rng"], where)
    if "replay" in ckpt:
        _check_replay(ckpt["replay"], where)
    if not isinstance(ckpt.get("commands_advanced", False), bool):
        raise CheckpointError(
            f"{where}: key 'commands_advanced' must be True or False, got {type(ckpt['commands_advanced']).__name__}"
        )
    _check_tensor_bytes(ckpt, where)
    for key in _CHECKED_FINITE:
        _check_finite(ckpt.get(key), key, where)
    for name in ("controller", "retriever"):
        _check_normalizers(ckpt[name], name, where)


def _check_databases(dbs, where: str) -> None:
    if isinstance(dbs, list):
        if not all(isinstance(n, str) for n in dbs):
            raise CheckpointError(f"{where}: key 'databases' must list database names (strings)")
        return
    for name, entry in dbs.items():
        if (
            not isinstance(name, str)
            or not isinstance(entry, dict)
            or not isinstance(entry.get("contacts"), str)
            or entry["contacts"] not in CONTACT_RULES
        ):
            raise CheckpointError(
                f"{where}: key 'databases.{name!s:.40}' must be {{'contacts': 'feet' or 'hands'}}, got {entry!r:.80}"
            )


def _check_retrieval(r, where: str) -> None:
    if not isinstance(r, dict) or not isinstance(r.get("metric"), str):
        raise CheckpointError(f"{where}: key 'retrieval' must be a dict with a string 'metric'")
    if r["metric"] not in METRICS:
        raise CheckpointError(
            f"{where}: key 'retrieval.metric' must be one of {', '.join(METRICS)}, got {r['metric']!r:.40}"
        )
    lists = {}
    for key in ("key_mean", "key_std"):
        v = r.get(key)
        if (
            not isinstance(v, list | tuple)
            or not v
            or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
        ):
            raise CheckpointError(f"{where}: key 'retrieval.{key}' must be a non-empty list of numbers")
        lists[key] = v
    if len(lists["key_mean"]) != len(lists["key_std"]):
        raise CheckpointError(
            f"{where}: keys 'retrieval.key_mean' and 'retrieval.key_std' differ in length ({len(lists['key_mean'])}, {len(lists['key_std'])})"
        )
    bad = [i for i, s in enumerate(lists["key_std"]) if not s > 0]
    if bad:
        raise CheckpointError(f"{where}: key 'retrieval.key_std[{bad[0]}]' must be > 0, got {lists['key_std'][bad[0]]}")


def _check_replay(r, where: str) -> None:
    """The replay's ring-buffer counters index its rows: they must lie within them."""
    data = r.get("data") if isinstance(r, dict) else None
    if not (isinstance(data, torch.Tensor) and data.is_floating_point() and data.dim() == 2):
        raise CheckpointError(
            f"{where}: key 'replay' must be {{'data': (rows, dim) float tensor, 'size': int, 'head': int}}"
        )
    rows = data.shape[0]
    for key, hi in (("size", rows), ("head", max(rows - 1, 0))):
        v = r.get(key)
        if type(v) is not int or not 0 <= v <= hi:
            raise CheckpointError(
                f"{where}: key 'replay.{key}' must be an int in [0, {hi}] for {rows} rows, got {v!r:.40}"
            )


def rng_state(generators: dict[str, torch.Generator]) -> dict:
    """The state of torch's global generators (CPU and every CUDA device; rsl-rl samples actions
    from them) and of the named ``generators``, for a checkpoint's ``rng`` entry."""
    return {
        "torch": torch.get_rng_state(),
        "cuda": list(torch.cuda.get_rng_state_all()) if torch.cuda.is_available() else [],
        "generators": {name: g.get_state() for name, g in generators.items()},
    }


def check_rng_state(state, generators: dict[str, torch.Generator], where: str) -> None:
    """:class:`CheckpointError` unless ``state`` (:func:`rng_state` of a file) holds every
    generator named, each of the size this torch's generators have."""
    _check_rng(state, where)
    missing = sorted(set(generators) - set(state["generators"]))
    if missing:
        raise CheckpointError(f"{where}: key 'rng.generators' lacks {', '.join(missing)}")
    sizes = {"rng.torch": (state["torch"], torch.get_rng_state())}
    sizes |= {f"rng.generators.{name}": (state["generators"][name], g.get_state()) for name, g in generators.items()}
    devices = {"rng.torch": "cpu"} | {f"rng.generators.{name}": g.device for name, g in generators.items()}
    for key, (saved, ours) in sizes.items():  # torch's own check raises a RuntimeError
        if saved.numel() != ours.numel():
            raise CheckpointError(
                f"{where}: key {key!r} holds {saved.numel()} bytes, a generator state of this torch has {ours.numel()}"
            )
        try:  # a state of the right size may still be no state (an mt19937 state holds an index < 624): try it on a scratch generator
            torch.Generator(device=devices[key]).set_state(saved.clone())
        except RuntimeError as e:
            raise CheckpointError(
                f"{where}: key {key!r} is not a generator state of this torch ({str(e).splitlines()[0][:120]})"
            ) from None


def restore_rng_state(state: dict, generators: dict[str, torch.Generator], where: str) -> None:
    """Put back what :func:`rng_state` saved, after :func:`check_rng_state`."""
    check_rng_state(state, generators, where)
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        count = torch.cuda.device_count()
        if len(state["cuda"]) != count:  # a run moved to a host of another size: it continues, not bit for bit
            log.warning(
                "%s: the checkpoint holds the random state of %d CUDA devices, this machine has %d: the first %d are restored, so the continuation is not exact",
                where,
                len(state["cuda"]),
                count,
                min(count, len(state["cuda"])),
            )
        for device, cuda_state in enumerate(state["cuda"][:count]):
            torch.cuda.set_rng_state(cuda_state, device)
    for name, g in generators.items():
        g.set_state(state["generators"][name])


def _check_rng(r, where: str) -> None:
    def byte_tensor(t) -> bool:
        return isinstance(t, torch.Tensor) and t.dtype == torch.uint8 and t.dim() == 1

    ok = (
        isinstance(r, dict)
        and byte_tensor(r.get("torch"))
        and isinstance(r.get("cuda"), list)
        and isinstance(r.get("generators"), dict)
    )
    if (
        not ok
        or not all(byte_tensor(t) for t in r["cuda"])
        or not all(isinstance(k, str) and byte_tensor(t) for k, t in r["generators"].items())
    ):
        raise CheckpointError(
            f"{where}: key 'rng' must be {{'torch': bytes, 'cuda': [bytes], 'generators': {{name: bytes}}}} of uint8 tensors"
        )


def _walk(tree, root: str, where: str):
    """(key path, value) of every entry under ``tree``, at most a million. A dict or list met
    twice is refused: the reader refuses one referenced twice (:mod:`racon_warp.fileio.pickle_data`), so
    a state that shares one must not be written either."""
    stack = [(root, tree)]
    seen = 0
    containers: dict[int, str] = {}
    while stack:
        name, v = stack.pop()
        seen += 1
        if seen > 1_000_000:
            raise CheckpointError(
                f"{where}: {f'key {root!r}' if root else 'the checkpoint'} holds more than a million entries"
            )
        if isinstance(v, dict | list):
            if id(v) in containers:
                raise CheckpointError(
                    f"{where}: keys {containers[id(v)]!r} and {name!r} hold the same {type(v).__name__} (a checkpoint holds each dict and list once)"
                )
            containers[id(v)] = name
        yield name, v
        if isinstance(v, dict):
            stack.extend((f"{name}.{k}" if name else str(k), x) for k, x in v.items())
        elif isinstance(v, list | tuple):
            stack.extend((f"{name}[{i}]", x) for i, x in enumerate(v))


def _check_tensor_bytes(ckpt: dict, where: str) -> None:
    """Every tensor counted by what a copy of it takes, before any is checked or copied. The
    limit is :data:`MAX_CHECKPOINT_TENSOR_BYTES` or twice the bytes the tensors' storages really
    hold, whichever is larger: a large run's honest checkpoint (copies as large as its storage)
    always passes, a small file whose views repeat their storage (stride 0) cannot ask for more."""
    tensors = [(name, v) for name, v in _walk(ckpt, "", where) if isinstance(v, torch.Tensor)]
    storages = {}
    for _, v in tensors:
        storage = v.untyped_storage()
        storages[storage.data_ptr()] = max(storages.get(storage.data_ptr(), 0), storage.nbytes())
    limit = max(MAX_CHECKPOINT_TENSOR_BYTES, 2 * sum(storages.values()))
    total = 0
    for name, v in tensors:
        total += v.numel() * v.element_size()
        if total > limit:
            stored = v.untyped_storage().nbytes()
            raise CheckpointError(
                f"{where}: tensors take more than the {limit} bytes accepted (MAX_CHECKPOINT_TENSOR_BYTES, or twice what they store) "
                f"once copied; key {name!r} alone is {v.numel() * v.element_size()} bytes over {stored} stored"
            )


def _check_normalizers(learner, root: str, where: str) -> None:
    """Every observation normaliser of a learner divides by a spread > 0: rsl-rl normalises by
    ``(x - mean) / (std + 0.01)``, so its std and variance must be >= 0 (0 is an observation
    that never varied in training; a std of -0.01 divides by 0, any std < 0 flips the input)."""
    for name, v in _walk(learner, root, where):
        leaf = name.rsplit(".", 1)[-1]
        if isinstance(v, torch.Tensor) and leaf in ("_std", "_var") and "normalizer" in name and v.is_floating_point():
            bad = v < 0
            if bool(bad.any()):
                raise CheckpointError(
                    f"{where}: key {name!r} must be >= 0 everywhere (a spread), got {float(v[bad].flatten()[0])}"
                )


NETWORK_SIZE_SLACK = 1 << 20
"""Weights an actor may declare beyond twice what its state dict stores before it is refused
unbuilt (4 MiB of float32)."""


def check_network_sizes(ckpt: dict, config, where: str) -> None:
    """The policy networks the configuration declares are not far larger than the weights the
    file stores for them, before any is built: an actor of ``obs_dims`` inputs, the configured
    hidden widths and ``action_dims`` outputs holds at least its layers' weights and biases, so
    a small file cannot make ``racon eval``, ``play`` or ``export policy`` build gigabytes. The
    margin (twice the stored weights and :data:`NETWORK_SIZE_SLACK`) leaves a near miss to the
    state dict's own check, whose message names the layer that differs."""
    for name in ("controller", "retriever"):
        learner = ckpt[name]
        if learner is None:
            continue
        widths = [ckpt["obs_dims"][name], *getattr(config, name).hidden_dims, ckpt["action_dims"][name]]
        declared = sum(a * b + b for a, b in zip(widths, widths[1:]))
        stored = sum(
            v.numel()
            for _, v in _walk(learner["actor_state_dict"], "", where)
            if isinstance(v, torch.Tensor) and v.is_floating_point()
        )
        if declared > 2 * stored + NETWORK_SIZE_SLACK:
            raise CheckpointError(
                f"{where}: key 'config.{name}.hidden_dims' {brief(list(getattr(config, name).hidden_dims))} with {ckpt['obs_dims'][name]} inputs "
                f"and {ckpt['action_dims'][name]} actions declares an actor of {declared} weights; '{name}.actor_state_dict' stores {stored}"
            )


def _check_finite(tree, root: str, where: str) -> None:
    """Every float and floating tensor under ``tree`` is finite; the error names its key path."""
    for name, v in _walk(tree, root, where):
        if isinstance(v, torch.Tensor):
            if (v.is_floating_point() or v.is_complex()) and not bool(torch.isfinite(v).all()):
                raise CheckpointError(f"{where}: key {name!r} holds non-finite values (NaN or inf)")
        elif isinstance(v, float):
            if not math.isfinite(v):
                raise CheckpointError(f"{where}: key {name!r} is not finite ({v})")


__all__ = [
    "CHECKPOINT_VERSION", "KEEP_LAST", "CheckpointError", "check_network_sizes", "check_rng_state", "latest_checkpoint", "load_checkpoint", "restore_rng_state",
    "rng_state", "save_checkpoint", "validate_checkpoint",
]  # fmt: skip
