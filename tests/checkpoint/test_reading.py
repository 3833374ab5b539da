"""Checkpoints are read as data (issue 27): the opcode walker of ``checkpoint`` makes every tensor
from its storage record's bytes, so no file-chosen offset, size, stride or dtype reaches torch's
rebuild functions. Real checkpoints read exactly as ``torch.load`` reads them; the hostile ones are
assembled here (a pickler that writes whatever storage references and rebuild arguments it is
given), none is committed."""

from __future__ import annotations

import io
import math
import pickle
import re
import zipfile
from collections import OrderedDict
from pathlib import Path

import pytest
import torch

from racon_warp.fileio import torch_archive
from racon_warp.learning.checkpoint import (
    CheckpointError,
    compact_checkpoint,
    load_checkpoint,
    read_archive,
    save_checkpoint,
)

from ..cli.test_user_errors import fake_checkpoint
from ..conftest import motion_file, trainer_of, tree_leaves


class Storage:
    """Pickles as the persistent reference torch.save writes: ``('storage', kind, key, device, numel)``."""

    def __init__(self, kind=torch.FloatStorage, key="0", numel=4, device="cpu", pid=None):
        self.pid = ("storage", kind, key, device, numel) if pid is None else pid


class Rebuild:
    """Pickles as ``torch._utils._rebuild_tensor_v2(*args)``, whatever the arguments."""

    def __init__(self, storage, offset=0, size=(4,), stride=(1,), requires_grad=False, hooks=None, *more):
        self.args = (storage, offset, size, stride, requires_grad, OrderedDict() if hooks is None else hooks, *more)

    def __reduce__(self):
        return torch._utils._rebuild_tensor_v2, self.args


class _Pickler(pickle.Pickler):
    def persistent_id(self, obj):
        return obj.pid if isinstance(obj, Storage) else None


def archive(path: Path, value, records: dict[str, bytes], *, byteorder: bytes = b"little", extra: tuple = ()) -> Path:
    """A torch zip archive holding ``value`` pickled (protocol 2, as torch.save) and ``records``."""
    buf = io.BytesIO()
    _Pickler(buf, protocol=2).dump(value)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        z.writestr("archive/data.pkl", buf.getvalue())
        z.writestr("archive/byteorder", byteorder)
        z.writestr("archive/version", b"3\n")
        for key, data in records.items():
            z.writestr(f"archive/data/{key}", data)
        for name, data in extra:
            z.writestr(name, data)
    return path


FOUR_FLOATS = torch.arange(4, dtype=torch.float32).numpy().tobytes()


def assert_same(ours, ref, path="") -> None:
    """``ours`` is ``ref`` value for value: types, dict order and state-dict metadata, and every
    tensor's dtype, shape, strides, offset, storage size, requires_grad and bytes."""
    assert type(ours) is type(ref), (path, type(ours), type(ref))
    if isinstance(ref, torch.Tensor):
        assert (ours.dtype, ours.shape, ours.stride(), ours.storage_offset(), ours.requires_grad) == (
            ref.dtype,
            ref.shape,
            ref.stride(),
            ref.storage_offset(),
            ref.requires_grad,
        ), path
        assert ours.untyped_storage().nbytes() == ref.untyped_storage().nbytes(), path
        assert torch.equal(_storage_bytes(ours), _storage_bytes(ref)), path
    elif isinstance(ref, dict):
        assert list(ours) == list(ref) and getattr(ours, "_metadata", None) == getattr(ref, "_metadata", None), path
        for k in ref:
            assert_same(ours[k], ref[k], f"{path}.{k}")
    elif isinstance(ref, list | tuple):
        assert len(ours) == len(ref), path
        for i, (a, b) in enumerate(zip(ours, ref, strict=True)):
            assert_same(a, b, f"{path}[{i}]")
    else:
        assert ours == ref or (isinstance(ref, float) and math.isnan(ref) and math.isnan(ours)), (path, ours, ref)


def _storage_bytes(t: torch.Tensor) -> torch.Tensor:
    """The whole storage under ``t`` as a uint8 tensor (``bytes(storage)`` goes byte by byte in Python)."""
    return torch.empty(0, dtype=torch.uint8).set_(t.untyped_storage())


def storages_shared(tree) -> set[tuple[str, str]]:
    """Pairs of tensor key paths whose tensors share one storage (views of each other)."""
    tensors = []

    def walk(v, name):
        if isinstance(v, torch.Tensor):
            tensors.append((name, v.untyped_storage().data_ptr()))
        elif isinstance(v, dict):
            for k, x in v.items():
                walk(x, f"{name}.{k}")
        elif isinstance(v, list | tuple):
            for i, x in enumerate(v):
                walk(x, f"{name}[{i}]")

    walk(tree, "")
    return {(a, b) for a, pa in tensors for b, pb in tensors if a < b and pa == pb and pa}


# -- real checkpoints read exactly as torch.load reads them -----------------------------------
@pytest.fixture(scope="module")
def real_checkpoints(tmp_path_factory):
    """A full checkpoint of 4 environments after one iteration (Adam moments, environment state,
    generators, discriminator replay), and its compact form. One configuration only: an
    iteration takes long on a shared CPU, and every kind of value another one holds (the
    retriever's, the discriminator's networks) is in this one."""
    from racon_warp.learning.configs import get_config
    from racon_warp.motion import load_motion
    from racon_warp.motion.database import MotionDatabase
    from racon_warp.task.env import RaconEnv

    tmp = tmp_path_factory.mktemp("real")
    files = ("deepmimic/humanoid3d_walk.txt", "deepmimic/humanoid3d_run.txt")
    dbs = {
        "locomotion": MotionDatabase.build(
            "locomotion", [load_motion(motion_file(f)).resampled(30).ground_aligned() for f in files]
        )
    }
    cfg = get_config("racon").replace(steps_per_iteration=14)
    runner = trainer_of(cfg, RaconEnv(cfg.env, dbs, 4, seed=0), None)
    runner.run_iteration()
    full = runner.checkpoints.save(tmp / "full.pt")
    return [full, save_checkpoint(compact_checkpoint(load_checkpoint(full)), tmp / "compact.pt", keep_last=None)]


@pytest.mark.slow
def test_real_checkpoints_read_exactly_as_torch_load_reads_them(real_checkpoints, monkeypatch):
    full = real_checkpoints[0]
    reference = [torch.load(p, map_location="cpu", weights_only=True) for p in real_checkpoints]
    assert reference[0]["controller"]["optimizer_state_dict"]["state"]  # Adam moments are in it
    assert {"env", "rng", "replay"} <= set(reference[0]) and reference[0]["rng"]["torch"].dtype == torch.uint8
    assert hasattr(reference[0]["controller"]["actor_state_dict"], "_metadata")

    def no_torch_load(*args, **kwargs):
        raise AssertionError("torch.load was called")

    monkeypatch.setattr(torch, "load", no_torch_load)
    monkeypatch.setattr(torch._utils, "_rebuild_tensor_v2", no_torch_load)
    for path, ref in zip(real_checkpoints, reference, strict=True):
        ours = read_archive(path)
        assert_same(ours, ref)
        assert not any(t.untyped_storage().resizable() for t in _tensors(ours))  # no view can grow its storage
        assert load_checkpoint(path)["iteration"] == ref["iteration"]
    assert full.stat().st_size > 1 << 20


def _tensors(tree):
    return (leaf for leaf in tree_leaves(tree) if isinstance(leaf, torch.Tensor))


def test_every_admitted_dtype_and_view_reads_as_torch_load_reads_it(tmp_path):
    base = torch.arange(24, dtype=torch.float64).reshape(4, 6)
    state = {
        "dtypes": [torch.tensor([1.5, -0.0, float("nan")]), torch.tensor([1, -2], dtype=torch.int64), torch.tensor([3], dtype=torch.int32),
                   torch.tensor([0, 255], dtype=torch.uint8), torch.tensor([True, False]), torch.tensor(2.0, dtype=torch.float64)],
        "views": {"whole": base, "column": base[:, 2], "transposed": base.t(), "tail": base.view(-1)[20:], "empty": base[4:], "repeated": torch.zeros(1).expand(5)},
        "empty": torch.zeros(0, 3), "scalar": torch.tensor(7), "grad": torch.ones(2).requires_grad_(),
        "plain": {"n": [1, 2.5, None, True, "s", (1, (2, 3))], 7: "int key"},
        "state": torch.nn.Linear(2, 3).state_dict(),
    }  # fmt: skip
    torch.save(state, tmp_path / "all.pt")
    ours, ref = read_archive(tmp_path / "all.pt"), torch.load(tmp_path / "all.pt", weights_only=True)
    assert_same(ours, ref)
    assert storages_shared(ours) == storages_shared(ref) and (".views.column", ".views.whole") in storages_shared(ours)


# -- hostile archives: refused by the reader before torch makes anything -----------------------
def _cases():
    good = Storage()
    yield (
        "offset past the end",
        {"w": Rebuild(good, 1)},
        r"a tensor of size \(4,\), stride \(1,\) at offset 1 reaches element 5 of storage 0, which holds 4",
    )
    yield "stride past the end", {"w": Rebuild(good, 0, (2,), (4,))}, "reaches element 5 of storage 0"
    yield "2-D view past the end", {"w": Rebuild(good, 0, (2, 2), (2, 2))}, "reaches element 5"
    yield (
        "negative stride",
        {"w": Rebuild(good, 3, (4,), (-1,))},
        r"a tensor of size \(4,\), stride \(-1,\) at offset 3 \(whole numbers >= 0",
    )
    yield "negative size", {"w": Rebuild(good, 0, (-1,), (1,))}, "whole numbers >= 0"
    yield "negative offset", {"w": Rebuild(good, -1)}, "whole numbers >= 0"
    yield "float size", {"w": Rebuild(good, 0, (2.0,), (1,))}, "whole numbers >= 0"
    yield "fewer strides than sizes", {"w": Rebuild(good, 0, (2, 2), (1,))}, "a stride per size"
    yield (
        "2^62 elements at stride 0",
        {"w": Rebuild(good, 0, (1 << 31, 1 << 31), (0, 0))},
        r"a tensor of size \(2147483648, 2147483648\): 4611686018427387904 elements, more than torch can count in bytes",
    )
    # each beyond torch's int64 (its set_ raised a TypeError), refused by MAX_TENSOR_EXTENT first
    for what, size, stride in [
        ("stride 2^63", (1,), (1 << 63,)),
        ("stride 2^64-1", (1,), ((1 << 64) - 1,)),
        ("size (0, 2^63)", (0, 1 << 63), (1, 1)),
    ]:
        yield what, {"w": Rebuild(good, 0, size, stride)}, r"at most MAX_TENSOR_EXTENT = 4294967296"
    yield (
        "storage larger than its record",
        {"w": Rebuild(Storage(numel=1 << 33))},
        "storage 0 declares 34359738368 bytes, its record holds 16",
    )
    yield (
        "storage smaller than its record",
        {"w": Rebuild(Storage(numel=2), 0, (2,))},
        "storage 0 declares 8 bytes, its record holds 16",
    )
    yield "missing record", {"w": Rebuild(Storage(key="7"))}, "storage record archive/data/7 is missing"
    yield (
        "record key with a path",
        {"w": Rebuild(Storage(key="../0"))},
        r"persistent reference \('storage', <FloatStorage>, '../0'",
    )
    yield "unknown device", {"w": Rebuild(Storage(device="evil"))}, "persistent reference"
    yield (
        "float16 storage",
        {"w": Rebuild(Storage(kind=torch.HalfStorage, numel=8))},
        "pickled object of type torch.HalfStorage",
    )
    yield (
        "complex storage",
        {"w": Rebuild(Storage(kind=torch.ComplexFloatStorage, numel=2))},
        "pickled object of type torch.ComplexFloatStorage",
    )
    yield (
        "one record as two dtypes",
        {"a": Rebuild(good), "b": Rebuild(Storage(kind=torch.LongStorage, numel=2), 0, (2,))},
        r"storage 0 referenced as 4 torch.float32 and as 2 torch.int64",
    )
    yield (
        "bool bytes other than 0 and 1",
        {"w": Rebuild(Storage(kind=torch.BoolStorage, numel=16), 0, (16,))},
        "bool storage 0 holds bytes other than 0 and 1",
    )
    yield (
        "requires_grad on integers",
        {"w": Rebuild(Storage(kind=torch.IntStorage), 0, (4,), (1,), True)},
        "a torch.int32 tensor with requires_grad True",
    )
    yield (
        "backward hooks",
        {"w": Rebuild(good, 0, (4,), (1,), False, OrderedDict(hook=1))},
        "a tensor with backward hooks",
    )
    yield (
        "tensor metadata",
        {"w": Rebuild(good, 0, (4,), (1,), False, None, {"conj": True})},
        r"rebuild_tensor called with",
    )
    yield "storage outside a tensor", {"w": good}, "a torch storage inside a dict"
    yield (
        "another persistent kind",
        {"w": Rebuild(Storage(pid=("module", "x")))},
        r"persistent reference \('module', 'x'\)",
    )
    yield (
        "parameter",
        {"w": torch.nn.Parameter(torch.ones(2))},
        "pickled object of type torch._utils._rebuild_parameter",
    )


@pytest.mark.parametrize("name, value, needle", list(_cases()), ids=[c[0] for c in _cases()])
def test_hostile_tensor_arguments_are_refused_before_torch_makes_a_tensor(tmp_path, monkeypatch, name, value, needle):
    records = {"0": bytes(16) if "bool" not in name else bytes([0, 1, 7]) + bytes(13)}
    if name in ("float16 storage", "complex storage", "parameter"):
        records = {"0": FOUR_FLOATS}
    path = tmp_path / "evil.pt"
    if name == "parameter":
        torch.save(value, path)
    else:
        archive(path, value, records)
    made, set_ = [], torch.Tensor.set_
    monkeypatch.setattr(torch.Tensor, "set_", lambda t, *a: made.append(a) or set_(t, *a))
    monkeypatch.setattr(torch, "load", lambda *a, **k: pytest.fail("torch.load was called"))
    with pytest.raises(CheckpointError, match=f"^{re.escape(str(path))}: .*{needle}"):
        read_archive(path)
    assert len(made) == (name == "one record as two dtypes"), made  # no view but that of a well-formed tensor


def test_what_torch_load_accepted_and_the_reader_refuses(tmp_path):
    """torch.load(weights_only=True) read these without complaint: a bool tensor holding 7, a
    stride-0 tensor whose byte count wraps to 0, and a storage read under another dtype than
    the one its reference names (the second tensor silently became float32)."""
    bools = archive(
        tmp_path / "bools.pt",
        {"w": Rebuild(Storage(kind=torch.BoolStorage, numel=3), 0, (3,))},
        {"0": bytes([0, 1, 7])},
    )
    assert torch.load(bools, weights_only=True)["w"].view(torch.uint8).tolist() == [0, 1, 7]
    wraps = archive(tmp_path / "wraps.pt", {"w": Rebuild(Storage(), 0, (1 << 31, 1 << 31), (0, 0))}, {"0": FOUR_FLOATS})
    assert torch.load(wraps, weights_only=True)["w"].nbytes == 0
    retyped = archive(
        tmp_path / "retyped.pt",
        {"a": Rebuild(Storage()), "b": Rebuild(Storage(kind=torch.LongStorage, numel=2), 0, (2,))},
        {"0": FOUR_FLOATS},
    )
    assert torch.load(retyped, weights_only=True)["b"].dtype == torch.float32
    for path, needle in [
        (bools, "bool storage 0 holds bytes other than 0 and 1"),
        (wraps, "more than torch can count in bytes"),
        (retyped, "storage 0 referenced as 4 torch.float32 and as 2 torch.int64"),
    ]:
        with pytest.raises(CheckpointError, match=needle):
            read_archive(path)
    # the well-formed version of the same archive reads as torch.load reads it
    good = archive(tmp_path / "good.pt", {"w": Rebuild(Storage(), 1, (3,))}, {"0": FOUR_FLOATS})
    assert_same(read_archive(good), torch.load(good, weights_only=True))
    assert read_archive(good)["w"].tolist() == [1.0, 2.0, 3.0]


def test_archives_that_are_not_torch_save_files_are_one_line(tmp_path, capsys):
    from ..cli.test_user_errors import assert_one_error, run

    value = {"w": Rebuild(Storage())}
    legacy = tmp_path / "legacy.pt"
    torch.save({"w": torch.ones(2)}, legacy, _use_new_zipfile_serialization=False)
    script = tmp_path / "script.pt"
    torch.jit.save(torch.jit.script(torch.nn.Linear(2, 2)), str(script))
    two = archive(tmp_path / "two.pt", value, {"0": FOUR_FLOATS}, extra=(("other/data.pkl", b"."),))
    twice = archive(tmp_path / "twice.pt", value, {"0": FOUR_FLOATS})
    with zipfile.ZipFile(twice, "a") as z, pytest.warns(UserWarning, match="Duplicate name"):
        z.writestr("archive/data/0", bytes(16))
    big_endian = archive(tmp_path / "big.pt", value, {"0": FOUR_FLOATS}, byteorder=b"big")
    cases = [
        (legacy, "not a racon checkpoint (a legacy (non-zip) torch file: load it with torch and save it again)"),
        (script, "not a racon checkpoint (a TorchScript archive, not a torch.save file)"),
        (two, "not a racon checkpoint (a zip file, but not one written by torch.save)"),
        (twice, "not a racon checkpoint (a zip entry appears twice)"),
        (big_endian, "checkpoint refused: storages of byte order b'big' (racon reads little-endian checkpoints)"),
    ]
    for path, needle in cases:
        with pytest.raises(CheckpointError, match=f"^{re.escape(str(path))}: {re.escape(needle)}$"):
            load_checkpoint(path)
    code, err = run(capsys, "export", "policy", legacy, "--out", tmp_path / "exported")
    assert_one_error(code, err, "a legacy (non-zip) torch file")
    assert not (tmp_path / "exported").exists()


def test_budgets_of_the_pickle_name_their_limit(tmp_path, monkeypatch):
    deep: list = []
    for _ in range(torch_archive.MAX_CHECKPOINT_DEPTH):
        deep = [deep]
    torch.save(fake_checkpoint(config={"name": "racon", "deep": deep}), tmp_path / "deep.pt")
    with pytest.raises(
        CheckpointError,
        match=r"deep.pt: checkpoint refused: nests containers deeper than the 32 levels accepted \(MAX_CHECKPOINT_DEPTH\)",
    ):
        load_checkpoint(tmp_path / "deep.pt")
    torch.save(fake_checkpoint(), tmp_path / "good.pt")
    load_checkpoint(tmp_path / "good.pt")
    monkeypatch.setattr(torch_archive, "MAX_CHECKPOINT_VALUES", 100)
    with pytest.raises(
        CheckpointError,
        match=r"good.pt: checkpoint refused: builds more than the 100 values accepted \(MAX_CHECKPOINT_VALUES\)",
    ):
        load_checkpoint(tmp_path / "good.pt")


def test_a_state_sharing_a_dict_is_not_written(tmp_path):
    """The reader refuses a dict referenced twice, so a state that shares one is refused on save
    (nothing a run writes fails to load)."""
    shared = {"lr": 1e-3}
    state = fake_checkpoint(disc_optimizer={"state": {}, "param_groups": [shared, shared]})
    with pytest.raises(
        CheckpointError,
        match=r"keys 'disc_optimizer.param_groups\[\d\]' and 'disc_optimizer.param_groups\[\d\]' hold the same dict",
    ):
        save_checkpoint(state, tmp_path / "model_1.pt")
    torch.save(state, tmp_path / "shared.pt")
    with pytest.raises(CheckpointError, match="shared.pt: checkpoint refused: a dict referenced twice"):
        load_checkpoint(tmp_path / "shared.pt")


# -- configuration values read from a checkpoint or --set --------------------------------------
@pytest.mark.parametrize(
    "world, needle",
    [
        ({"capture_graph": 1}, "configuration key 'env.world.capture_graph' must be bool, got 1 (int)"),
        ({"hands_may_touch": "yes"}, "configuration key 'env.world.hands_may_touch' must be bool, got 'yes'"),
        ({"max_contacts": 10**9}, "WorldConfig.max_contacts must be <= 1024 (MAX_WORLD_CONTACTS), got 1000000000"),
        ({"max_constraints": 0}, "WorldConfig.max_constraints must be > 0, got 0"),
        ({"substeps": 10**6}, "WorldConfig.substeps must be <= 64 (MAX_SUBSTEPS), got 1000000"),
        ({"pd_gain_scale": float("nan")}, "WorldConfig.pd_gain_scale must be finite and >= 0, got nan"),
        ({"min_root_height": float("inf")}, "WorldConfig.min_root_height must be finite, got inf"),
        ({"ground_tolerance": -0.5}, "WorldConfig.ground_tolerance must be finite and >= 0, got -0.5"),
    ],
)
def test_a_checkpoint_s_world_settings_are_checked_before_anything_is_built(tmp_path, world, needle):
    path = tmp_path / "bad.pt"
    torch.save(fake_checkpoint(config={"name": "racon", "env": {"world": world}}), path)
    with pytest.raises(CheckpointError, match=f"^{re.escape(str(path))}: key 'config': {re.escape(needle)}"):
        load_checkpoint(path)


def test_set_values_out_of_range_are_one_line_before_any_world_is_built(capsys, tmp_path, monkeypatch):
    from racon_warp.sim import world as world_module
    from racon_warp.sim.world import WorldConfig
    from racon_warp.task.config import EnvConfig

    from ..cli.test_user_errors import assert_one_error, run

    monkeypatch.setattr(world_module.CharacterWorld, "__init__", lambda *a, **k: pytest.fail("a world was built"))
    for setting, needle in [
        (
            "env.world.substeps=1000000",
            "override 'env.world.substeps=1000000': --substeps must be <= 64 (MAX_SUBSTEPS), got 1000000",
        ),
        (
            "env.world.max_contacts=-1",
            "override 'env.world.max_contacts=-1': setting 'max_contacts' must be > 0, got -1",
        ),
        ("env.world.pd_gain_scale=NaN", "setting 'pd_gain_scale' must be finite and >= 0, got nan"),
        ("env.episode_s=Infinity", "setting 'episode_s' must be in (0, 3600.0] s (MAX_EPISODE_S), got inf"),
        ("env.episode_s=1e300", "setting 'episode_s' must be in (0, 3600.0] s (MAX_EPISODE_S), got 1e+300"),
        (
            "controller.hidden_dims=[200000,200000]",
            "setting 'hidden_dims'[0] must be a size in [1, 8192] units (MAX_NETWORK_WIDTH), got 200000",
        ),
        (
            "steps_per_iteration=14000000000",
            "--steps-per-iteration must be in [1, 3584] control steps (MAX_STEPS_PER_ITERATION), got 14000000000",
        ),
        ("env.world.capture_graph=1", "configuration key 'env.world.capture_graph' must be bool, got 1 (int)"),
    ]:
        code, err = run(
            capsys, "train", "--set", setting, "--num-envs", "2", "--iterations", "1", "--out", tmp_path / "run"
        )
        assert_one_error(code, err, needle)
    assert not (tmp_path / "run").exists()
    # the dataclasses themselves, as Python code builds them
    with pytest.raises(TypeError, match=r"WorldConfig.capture_graph must be True or False, got 1 \(int\)"):
        WorldConfig(capture_graph=1)
    with pytest.raises(TypeError, match=r"WorldConfig.max_contacts must be a whole number, got 64.0 \(float\)"):
        WorldConfig(max_contacts=64.0)
    with pytest.raises(TypeError, match=r"EnvConfig.use_retrieval must be True or False, got 'no' \(str\)"):
        EnvConfig(use_retrieval="no")
    with pytest.raises(ValueError, match="EnvConfig.action_scale must be finite, got nan"):
        EnvConfig(action_scale=float("nan"))
