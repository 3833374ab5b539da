"""Checkpoint files: written atomically with the last K kept, read as data without running any code.

A checkpoint is ``torch.save`` of a dict (:data:`SCHEMA`): tensors, dicts, lists, strings and
numbers only. It is never unpickled: :func:`load_checkpoint` reads it with
:func:`~racon_warp.fileio.torch_archive.read_archive`, which walks the archive's pickle as data
and makes every tensor from its storage record's bytes. On top of that, :func:`load_checkpoint`
checks the version (:data:`CHECKPOINT_VERSION` only: no checkpoint of an older layout exists),
every required key and its type, what the tensors take once copied, that every weight,
normaliser, optimizer moment and retrieval statistic is finite, and that the checkpoint was
trained on our skeleton — on the host, before anything is built from it.
:func:`save_checkpoint` applies the same check before writing, so no file a run leaves behind
fails to load.
"""

from __future__ import annotations

import logging
import math
import re
from pathlib import Path

import numpy as np
import torch

from ..character import load_skeleton, skeleton_fingerprint
from ..errors import CheckpointError
from ..fileio.files import atomic_write
from ..fileio.pickle_data import brief
from ..fileio.torch_archive import read_archive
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
MAX_CHECKPOINT_TENSOR_BYTES = 1 << 30
"""Most bytes a checkpoint's tensors may take in all once copied [bytes] (1 GiB, or twice what
their storages hold where that is more: a full checkpoint of 16k environments holds ~150 MB). Each tensor counts its
elements, not its storage: a view that repeats its storage (stride 0, overlapping strides) takes
its full size when checked or copied, so a small file cannot ask for gigabytes."""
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
    # rng.torch was checked by _check_rng; the named generators against those of this run
    sizes = {f"rng.generators.{name}": (state["generators"][name], g.get_state()) for name, g in generators.items()}
    devices = {f"rng.generators.{name}": g.device for name, g in generators.items()}
    for key, (saved, ours) in sizes.items():  # torch's own check raises a RuntimeError
        if saved.numel() != ours.numel():
            raise CheckpointError(
                f"{where}: key {key!r} holds {saved.numel()} bytes, a generator state of this torch has {ours.numel()}"
            )
        _try_generator_state(saved, devices[key], key, where)


def _try_generator_state(saved: torch.Tensor, device, key: str, where: str) -> None:
    """:class:`CheckpointError` unless ``saved`` is a state a ``device`` generator takes: one of
    the right size may still be none (an mt19937 state holds an index < 624), so it is tried on
    a scratch generator, leaving every generator in use as it was."""
    try:
        torch.Generator(device=device).set_state(saved.clone())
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
    # the CPU states are tried as the file is read, before a resume builds its environment (a
    # minute on a GPU); a CUDA generator's state waits for the run that knows its device
    cpu_size = torch.get_rng_state().numel()
    if r["torch"].numel() != cpu_size:
        raise CheckpointError(
            f"{where}: key 'rng.torch' holds {r['torch'].numel()} bytes, a generator state of this torch has {cpu_size}"
        )
    _try_generator_state(r["torch"], "cpu", "rng.torch", where)
    for name, state in r["generators"].items():
        if state.numel() == cpu_size:
            _try_generator_state(state, "cpu", f"rng.generators.{name}", where)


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
