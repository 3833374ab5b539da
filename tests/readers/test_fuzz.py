"""Property-based fuzzing of every file reader: whatever the bytes, a reader returns a valid object
or raises our :class:`~racon_warp.errors.RaconError` — never another exception, never a hang, and
``racon db build`` never leaves a partial output file.

Inputs are random bytes, byte-level mutations (flips, cuts, insertions, repeats) of real files,
and structure-aware files (well-formed containers holding random fields). Seeded
(``derandomize``) with small example counts so that all of it takes well under a minute in CI;
``RACON_FUZZ_SCALE=50`` multiplies every count for a longer local run, and
``RACON_FUZZ_REPORT=1`` prints how many inputs each reader was given.
"""

from __future__ import annotations

import collections
import io
import json
import os
import pickletools
import re
import signal
import subprocess
import sys
import tracemalloc
import warnings
import zipfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from racon_warp.cli import main
from racon_warp.cli.main import user_message
from racon_warp.errors import RaconError
from racon_warp.learning.checkpoint import CHECKPOINT_VERSION, load_checkpoint
from racon_warp.limits import MAX_MESSAGE_CHARS
from racon_warp.motion import Motion, load_motion
from racon_warp.motion.database import MotionDatabase
from racon_warp.motion.formats import read_text

from ..cli.test_user_errors import fake_checkpoint
from ..conftest import motion_file, tree_leaves
from ..motion_writers import write_amp_npy, write_cmu_bvh

SCALE = int(os.environ.get("RACON_FUZZ_SCALE", "1"))
HANG_S = 20
"""An input that keeps a reader busy longer than this [s] counts as a hang."""
TRIED: collections.Counter = collections.Counter()
REFUSALS: collections.Counter = collections.Counter()
"""(reader, message with the path and numbers removed): how deep the inputs got."""


def fuzz(examples: int):
    return settings(
        max_examples=examples * SCALE, derandomize=True, database=None, deadline=None, print_blob=True,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.function_scoped_fixture, HealthCheck.large_base_example],
    )  # fmt: skip


@pytest.fixture(scope="module", autouse=True)
def report():
    yield
    if os.environ.get("RACON_FUZZ_REPORT"):
        print(
            "\nfuzz inputs tried:", dict(TRIED), "total", sum(v for k, v in TRIED.items() if not k.endswith("accepted"))
        )
        for (kind, message), n in sorted(REFUSALS.items()):
            print(f"  {kind:10s} {n:6d}  {message}")


@contextmanager
def time_limit(seconds: int):
    def hang(signum, frame):
        raise TimeoutError(f"input kept the reader busy for more than {seconds} s")

    old = signal.signal(signal.SIGALRM, hang)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def traced_peak(read):
    """``read()`` and the most memory Python and numpy held meanwhile [bytes] (the readers' arrays
    and storages are made from Python buffers, so tracemalloc sees them)."""
    tracemalloc.start()
    try:
        result = read()
        return result, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


MEMORY_PER_INPUT_BYTE = 16
"""What a reader may hold per byte of its input, beyond :data:`MEMORY_BASE` [bytes]."""
MEMORY_BASE = 16 << 20


def accepts_or_refuses(read, path, kind: str):
    """``read(path)``: our error or a result; anything else propagates and fails the test. A
    refusal is one line naming the file, at most :data:`MAX_MESSAGE_CHARS` as ``racon`` prints
    it; either way the reader held at most :data:`MEMORY_BASE` plus
    :data:`MEMORY_PER_INPUT_BYTE` per byte of the file (issue 34)."""
    TRIED[kind] += 1
    size = path.stat().st_size
    with time_limit(HANG_S):
        try:
            result, peak = traced_peak(lambda: read(path))
        except RaconError as e:
            line = user_message(e)
            assert str(path) in line and len(line) <= MAX_MESSAGE_CHARS, line[:300]
            if os.environ.get("RACON_FUZZ_REPORT"):
                message = re.sub(r"[-+]?\d[\w.+-]*", "#", str(e).replace(str(path), "FILE"))
                REFUSALS[kind, message[:70]] += 1
            return None
    assert peak <= MEMORY_BASE + MEMORY_PER_INPUT_BYTE * size, (kind, peak, size)
    TRIED[f"{kind} accepted"] += 1
    return result


# -- input strategies --------------------------------------------------------------------------
def mutations(seed: bytes, max_ops: int = 4):
    """Byte-level edits of ``seed``: bit flips, deletions, insertions, repeats, a truncation."""
    n = len(seed)
    op = st.one_of(
        st.tuples(st.just("flip"), st.integers(0, n - 1), st.integers(1, 255)),
        st.tuples(st.just("delete"), st.integers(0, n - 1), st.integers(1, 64)),
        st.tuples(st.just("insert"), st.integers(0, n), st.binary(min_size=1, max_size=16)),
        st.tuples(st.just("repeat"), st.integers(0, n - 1), st.integers(1, 64)),
        st.tuples(st.just("truncate"), st.integers(0, n - 1), st.just(0)),
    )

    def apply(ops):
        b = bytearray(seed)
        for kind, at, arg in ops:
            at = min(at, len(b))
            if kind == "flip" and at < len(b):
                b[at] ^= arg
            elif kind == "delete":
                del b[at : at + arg]
            elif kind == "insert":
                b[at:at] = arg
            elif kind == "repeat":
                b[at:at] = b[at : at + arg]
            elif kind == "truncate":
                del b[at:]
        return bytes(b)

    return st.lists(op, min_size=1, max_size=max_ops).map(apply)


def token_mutations(seed: bytes, vocabulary: tuple[str, ...], max_ops: int = 4):
    """Text edits of ``seed`` at the token level: a token replaced by a number (NaN, huge, negative,
    a float where an int belongs), by a keyword of the format, or removed."""
    tokens = seed.decode().split(" ")
    number = st.one_of(
        FLOATS.map(repr), st.integers(-(10**20), 10**20).map(str), st.sampled_from(["nan", "-inf", "1e999", "0", "-1"])
    )
    replacement = st.one_of(number, st.sampled_from(vocabulary), st.just(""))
    edit = st.tuples(st.integers(0, len(tokens) - 1), replacement)

    def apply(edits):
        out = list(tokens)
        for i, new in edits:
            lead, _, tail = re.fullmatch(r"(\s*[\[{]*)(.*?)([,\]}]*\s*)", out[i], re.S).groups()
            out[i] = lead + new + tail  # JSON brackets and commas around the token stay
        return " ".join(out).encode()

    return st.lists(edit, min_size=1, max_size=max_ops).map(apply)


def inputs(seed: bytes, structured=None):
    parts = [st.binary(max_size=256), mutations(seed)]
    if structured is not None:
        parts.append(structured)
    return st.one_of(*parts)


FLOATS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, 1.0, -1.0, 1e300, 1e-300, 0.0333])
)


def arrays():
    """Random numeric/str numpy arrays of small random shapes, including NaN and extremes."""
    dtypes = st.one_of(
        hnp.floating_dtypes(), hnp.integer_dtypes(), hnp.boolean_dtypes(), hnp.unicode_string_dtypes(max_len=4)
    )
    return hnp.arrays(dtypes, hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=5))


# -- real seed files, made small ---------------------------------------------------------------
@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    out = {}
    walk = json.loads(read_text(motion_file("deepmimic/humanoid3d_walk.txt")))
    out["deepmimic"] = json.dumps({"Loop": "wrap", "Frames": walk["Frames"][:20]}, separators=(", ", ": ")).encode()
    # no third-party BVH or AMP files are in the repository: written from its own clips
    written = tmp_path_factory.mktemp("written")
    write_cmu_bvh(
        load_motion(motion_file("deepmimic/humanoid3d_walk.txt")).resampled(30).ground_aligned().slice(0, 20),
        written / "walk.bvh",
    )
    out["bvh"] = (written / "walk.bvh").read_bytes()
    write_amp_npy(
        load_motion(motion_file("deepmimic/humanoid3d_run.txt")).resampled(30).ground_aligned(), written / "run.npy"
    )
    out["amp_npy"] = (written / "run.npy").read_bytes()
    buf = io.BytesIO()
    rng = np.random.default_rng(0)
    np.savez(
        buf,
        poses=rng.normal(0, 0.2, (20, 156)),
        trans=np.zeros((20, 3)) + [0, 0, 0.9],
        mocap_framerate=np.array(30.0),
        gender=np.array("neutral"),
    )
    out["amass"] = buf.getvalue()
    motion = load_motion(motion_file("deepmimic/humanoid3d_walk.txt")).resampled(30).ground_aligned()
    db = MotionDatabase.build("walk", [motion.slice(0, 20)])
    out["db_fields"] = {
        f: np.asarray(v) for f, v in np.load(db.save(tmp_path_factory.mktemp("seed") / "db.npz")).items()
    }
    buf = io.BytesIO()
    np.savez(buf, **out["db_fields"])
    out["db"] = buf.getvalue()
    buf = io.BytesIO()
    torch.save(fake_checkpoint(), buf)
    out["checkpoint"] = buf.getvalue()
    # each reader once, before any input is traced: what its first call imports is not the input's memory
    warm = tmp_path_factory.mktemp("warm")
    for kind, suffix, read in (
        ("deepmimic", ".txt", load_motion),
        ("bvh", ".bvh", load_motion),
        ("amp_npy", ".npy", load_motion),
        ("amass", ".npz", load_motion),
        ("db", ".npz", MotionDatabase.load),
        ("checkpoint", ".pt", load_checkpoint),
    ):
        (warm / f"{kind}{suffix}").write_bytes(out[kind])
        try:
            read(warm / f"{kind}{suffix}")
        except RaconError:
            pass
    return out


def valid_motion(m):
    assert isinstance(m, Motion) and m.num_frames >= 1
    for a in (m.root_pos, m.root_rot, m.dofs):
        assert np.isfinite(a).all()


# -- motion loaders ----------------------------------------------------------------------------
def deepmimic_structured(seed: bytes):
    random_frames = st.builds(
        lambda frames, loop: json.dumps({"Loop": loop, "Frames": frames}, allow_nan=True).encode(),
        st.lists(st.lists(FLOATS, min_size=43, max_size=45), min_size=0, max_size=4),
        st.sampled_from(["wrap", "none", 3]),
    )
    return st.one_of(random_frames, token_mutations(seed, ("[", "]", ",", "[[", "{}", "null", "true", '"x"')))


BVH_WORDS = (
    "ROOT",
    "JOINT",
    "End",
    "Site",
    "{",
    "}",
    "OFFSET",
    "CHANNELS",
    "MOTION",
    "Frames:",
    "Frame",
    "Time:",
    "Xrotation",
    "Zposition",
    "Hips",
    "LeftUpLeg",
)


@pytest.mark.parametrize(
    "kind, suffix", [("deepmimic", ".txt"), ("bvh", ".bvh"), ("amp_npy", ".npy"), ("amass", ".npz")]
)
def test_motion_loaders_refuse_cleanly(seeds, tmp_path, kind, suffix):
    structured = {
        "deepmimic": deepmimic_structured(seeds["deepmimic"]), "bvh": token_mutations(seeds["bvh"], BVH_WORDS),
        "amp_npy": amp_structured(), "amass": amass_structured(),
    }[kind]  # fmt: skip

    regression = {  # inputs that once escaped as another exception
        "amp_npy": npy_bytes({"skeleton_tree": {"node_names": [np.array([], dtype=np.float16)]}, "is_local": False}),
    }.get(kind, b"")

    @fuzz(120)
    @given(data=inputs(seeds[kind], structured))
    @example(data=regression)
    def check(data):
        path = tmp_path / f"motion{suffix}"
        path.write_bytes(data)
        m = accepts_or_refuses(load_motion, path, kind)
        if m is not None:
            valid_motion(m)

    check()


def npy_bytes(obj) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.array(obj, dtype=object) if isinstance(obj, dict) else obj, allow_pickle=True)
    return buf.getvalue()


def amp_structured():
    """Well-formed AMP pickles (only admitted types) holding random fields."""
    names = (
        "pelvis",
        "torso",
        "head",
        "right_upper_arm",
        "right_lower_arm",
        "right_hand",
        "left_upper_arm",
        "left_lower_arm",
        "left_hand",
        "right_thigh",
        "right_shin",
        "right_foot",
        "left_thigh",
        "left_shin",
        "left_foot",
    )
    leaf = st.one_of(st.none(), st.booleans(), st.integers(), FLOATS, st.text(max_size=8), arrays())
    value = st.recursive(
        leaf,
        lambda c: st.one_of(
            st.lists(c, max_size=3), st.dictionaries(st.sampled_from(["arr", "x", "node_names"]), c, max_size=3)
        ),
        max_leaves=8,
    )
    rot = hnp.arrays(
        np.float32,
        st.tuples(st.integers(0, 4), st.sampled_from([15, 14]), st.sampled_from([4, 3])),
        elements=st.floats(-2, 2, width=32),
    )
    motion_dict = st.fixed_dictionaries(
        {
            "rotation": st.one_of(rot.map(lambda a: {"arr": a}), value),
            "root_translation": st.one_of(
                hnp.arrays(np.float64, st.tuples(st.integers(0, 4), st.just(3))).map(lambda a: {"arr": a}), value
            ),
            "skeleton_tree": st.one_of(
                st.just({"node_names": list(names), "local_translation": {"arr": np.zeros((15, 3))}}), value
            ),
            "is_local": st.one_of(st.booleans(), value),
            "fps": st.one_of(st.integers(-5, 100), FLOATS, value),
        }
    )
    return st.one_of(motion_dict, value.map(lambda v: {"rotation": v})).map(npy_bytes)


def amass_structured():
    def npz(fields):
        buf = io.BytesIO()
        np.savez(buf, **fields)
        return buf.getvalue()

    return st.dictionaries(st.sampled_from(["poses", "trans", "mocap_framerate", "betas"]), arrays(), max_size=4).map(
        npz
    )


# -- motion database ---------------------------------------------------------------------------
def db_structured(fields):
    """The seed database with one to three fields replaced by random arrays (or removed)."""
    names = sorted(fields)

    def rebuild(changes):
        z = dict(fields)
        for name, new in changes:
            if new is None:
                z.pop(name, None)
            else:
                z[name] = new
        buf = io.BytesIO()
        np.savez(buf, **z)
        return buf.getvalue()

    edit = st.tuples(
        st.sampled_from(names), st.one_of(st.none(), arrays(), st.sampled_from(names).map(lambda n: fields[n]))
    )
    return st.lists(edit, min_size=1, max_size=3).map(rebuild)


def test_database_load_refuses_cleanly(seeds, tmp_path):
    @fuzz(150)
    @given(data=inputs(seeds["db"], db_structured(seeds["db_fields"])))
    def check(data):
        path = tmp_path / "db.npz"
        path.write_bytes(data)
        db = accepts_or_refuses(MotionDatabase.load, path, "database")
        if db is not None:
            db.validate("loaded")
            assert np.isfinite(db.key_std).all() and (db.key_std > 0).all()
            db.summary()

    check()


def test_compression_bomb_is_refused_before_it_is_inflated(tmp_path):
    path = tmp_path / "bomb.npz"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        with z.open("keys.npy", "w", force_zip64=True) as f:
            header = io.BytesIO()
            np.lib.format.write_array_header_1_0(header, {"descr": "<f4", "fortran_order": False, "shape": (1 << 32,)})
            f.write(header.getvalue())
            zeros = bytes(1 << 24)
            for _ in range(1):  # 16 MB of zeros, compressed to 16 KB; the header claims 16 GiB
                f.write(zeros)
    # refused by the 16 GiB its header declares against the 16 MB its member holds, before the data is read
    with pytest.raises(
        RaconError, match=r"declares an array of shape \(4294967296,\) \(17179869184 bytes\) but holds 16777216 bytes"
    ):
        MotionDatabase.load(path)


# -- checkpoints -------------------------------------------------------------------------------
def checkpoint_structured():
    """Well-formed checkpoints with one random leaf replaced (type, NaN, missing key)."""
    leaf = st.one_of(st.none(), st.integers(), FLOATS, st.text(max_size=4), st.lists(FLOATS, max_size=3),
                     st.builds(torch.tensor, st.lists(FLOATS, min_size=1, max_size=4)))  # fmt: skip

    def paths(tree, prefix=()):
        out = []
        for k, v in tree.items():
            out.append(prefix + (k,))
            if isinstance(v, dict):
                out += paths(v, prefix + (k,))
        return out

    all_paths = paths(fake_checkpoint())

    def build(edits):
        state = fake_checkpoint()
        for where, new, delete in edits:
            parent = state
            for k in where[:-1]:
                parent = parent.get(k) if isinstance(parent, dict) else None
            if isinstance(parent, dict):
                if delete:
                    parent.pop(where[-1], None)
                else:
                    parent[where[-1]] = new
        buf = io.BytesIO()
        torch.save(state, buf)
        return buf.getvalue()

    return st.lists(st.tuples(st.sampled_from(all_paths), leaf, st.booleans()), min_size=1, max_size=3).map(build)


def test_checkpoint_load_refuses_cleanly(seeds, tmp_path):
    regression = io.BytesIO()
    torch.save(fake_checkpoint(version=torch.zeros(2)), regression)  # once escaped as RuntimeError

    @fuzz(150)
    @given(data=inputs(seeds["checkpoint"], checkpoint_structured()))
    @example(data=regression.getvalue())
    def check(data):
        path = tmp_path / "model.pt"
        path.write_bytes(data)
        ckpt = accepts_or_refuses(load_checkpoint, path, "checkpoint")
        if ckpt is not None:
            assert isinstance(ckpt, dict) and ckpt["version"] == CHECKPOINT_VERSION

    check()


# -- the limits of a configuration and a play script (issue 34) ----------------------------------
EXTREMES = st.one_of(
    st.integers(-(2**70), 2**70), st.sampled_from([2**63 - 1, 2**64, 10**400, 14 * 10**9, 200_000, 0, -1]),
    FLOATS, st.sampled_from([1e300, 1e308, -1e308, 1e12, 1e5]), st.booleans(), st.lists(st.integers(-(2**40), 2**40), max_size=3),
)  # fmt: skip
"""Values the issue put where a size, count or duration belongs."""


def _config_leaves(tree, prefix=()):
    out = []
    for k, v in tree.items():
        out += _config_leaves(v, prefix + (k,)) if isinstance(v, dict) else [prefix + (k,)]
    return out


def test_a_configuration_is_refused_or_within_every_limit():
    """Any leaf of a checkpoint's configuration replaced by an absurd value: ``from_dict``
    refuses it (a ValueError or TypeError naming the key, what a checkpoint load turns into one
    line), or what it builds asks for no more than the limits allow."""
    from racon_warp.learning.configs import TrainConfig, get_config
    from racon_warp.limits import MAX_EPISODE_S, MAX_NETWORK_WIDTH, MAX_STEPS_PER_ITERATION

    base = get_config("racon").to_dict()
    leaves = _config_leaves(base)

    @fuzz(150)
    @given(edits=st.lists(st.tuples(st.sampled_from(leaves), EXTREMES), min_size=1, max_size=3))
    def check(edits):
        tree = json.loads(json.dumps(base))
        for where, value in edits:
            node = tree
            for k in where[:-1]:
                node = node[k]
            node[where[-1]] = value
        try:
            cfg = TrainConfig.from_dict(tree)
        except (ValueError, TypeError) as e:
            assert len(str(e)) <= MAX_MESSAGE_CHARS, str(e)[:300]
            return
        widths = [
            *cfg.controller.hidden_dims,
            *cfg.retriever.hidden_dims,
            *(cfg.discriminator.hidden_dims if cfg.discriminator else ()),
        ]
        assert max(widths) <= MAX_NETWORK_WIDTH.value and cfg.steps_per_iteration <= MAX_STEPS_PER_ITERATION.value
        assert 0 < cfg.env.episode_s <= MAX_EPISODE_S.value

    check()


SCRIPT_SEED = json.dumps(
    {
        "commands": [
            {"t": 0.0, "direction_deg": 0, "speed": 1.0},
            {"t": 3.0, "db": "locomotion"},
            {"t": 4.0, "direction_deg": 90, "speed": 1.2},
        ],
        "duration_s": 6.0,
    }
).encode()


def script_structured():
    """Scripts whose entries take absurd times, speeds, directions and durations."""
    entry = st.fixed_dictionaries({"t": EXTREMES}, optional={"speed": EXTREMES, "direction_deg": EXTREMES})
    return st.builds(
        lambda commands, duration: json.dumps({"commands": commands, **({} if duration is None else {"duration_s": duration})}).encode(),
        st.lists(entry, min_size=1, max_size=4), st.one_of(st.none(), EXTREMES),
    )  # fmt: skip


def test_play_scripts_refuse_cleanly(tmp_path):
    """Any script: refused with one line, or one whose samples are at most an hour of steps and
    whose commands are finite (what the environment is then given)."""
    from racon_warp.limits import MAX_SCRIPT_S
    from racon_warp.rollout.script import load_script

    @fuzz(150)
    @given(
        data=st.one_of(
            inputs(SCRIPT_SEED, token_mutations(SCRIPT_SEED, ("[", "]", "{}", "null", "true", '"x"', "1" + "0" * 400))),
            script_structured(),
        )
    )
    def check(data):
        path = tmp_path / "script.json"
        path.write_bytes(data)
        script = accepts_or_refuses(load_script, path, "script")
        if script is not None:
            assert script.duration_s <= MAX_SCRIPT_S.value
            track = script.track()
            assert (
                track.num_steps <= MAX_SCRIPT_S.value * 30 + 1
                and np.isfinite(track.direction).all()
                and np.isfinite(track.speed).all()
            )

    check()


# -- racon db build: no partial output ---------------------------------------------------------
def test_db_build_leaves_a_database_or_nothing(seeds, tmp_path, capsys):
    @fuzz(25)
    @given(data=inputs(seeds["deepmimic"], deepmimic_structured(seeds["deepmimic"])))
    def check(data):
        src = tmp_path / "in" / "motion.txt"
        src.parent.mkdir(exist_ok=True)
        src.write_bytes(data)
        out = tmp_path / "out"
        for p in out.glob("*"):
            p.unlink()
        TRIED["db build"] += 1
        with time_limit(HANG_S):
            code = main(["db", "build", "fuzz", "--from", str(src), "--out", str(out / "db.npz"), "--quiet"])
        err = capsys.readouterr().err
        if code == 0:
            assert sorted(p.name for p in out.iterdir()) == ["db.npz"]
            MotionDatabase.load(out / "db.npz")
        else:
            assert code == 2 and err.count("racon: error:") == 1 and "Traceback" not in err
            assert not out.exists() or not any(out.iterdir())

    check()


# -- the two pickle formats, mutated opcode by opcode (issue 27) --------------------------------
# Byte-level edits of a zip archive mostly break its CRC, and of a pickle mostly its framing; these
# edit the pickle's opcodes (integers: shapes, strides, offsets, sizes, memo indices; strings:
# dtype names, storage keys, devices, dict keys; names of globals; the opcodes themselves) and the
# checkpoint archive's records, then write a well-formed file around them, so that the readers'
# own checks are what the inputs meet.
INTS = (
    -1,
    0,
    1,
    2,
    3,
    7,
    15,
    255,
    256,
    65535,
    (1 << 31) - 1,
    1 << 31,
    1 << 32,
    1 << 40,
    1 << 62,
    1 << 63,
    1 << 64,
    -(1 << 63) - 1,
)
STRINGS = (
    "", "0", "1", "99", "../0", "storage", "cpu", "cuda:0", "evil", "f4", "f8", "<f4", "i8", "b1", "O8", "S8", "U2", "V8", "<", ">", "|",
    "_metadata", "version", "arr", "rotation", "fps", "numpy", "dtype", "ndarray", "posix", "system", "torch", "FloatStorage",
)  # fmt: skip
GLOBALS = (
    "collections OrderedDict", "torch._utils _rebuild_tensor_v2", "torch._utils _rebuild_parameter", "torch FloatStorage", "torch HalfStorage",
    "torch LongStorage", "torch BoolStorage", "torch ByteStorage", "numpy dtype", "numpy._core.multiarray _reconstruct", "posix system", "builtins eval",
)  # fmt: skip
BARE_OPS = (
    b"0",
    b"2",
    b"(",
    b"t",
    b"R",
    b"b",
    b"s",
    b"u",
    b"a",
    b"e",
    b"}",
    b"]",
    b")",
    b"N",
    b"\x88",
    b"\x89",
    b"Q",
    b"\x94",
    b"\x85",
    b"\x86",
    b"\x87",
    b".",
)
"""Opcodes without an argument (POP, DUP, MARK, TUPLE, REDUCE, BUILD, SETITEM(S), APPEND(S), ...)."""
_INT_OPS = ("INT", "BININT", "BININT1", "BININT2", "LONG", "LONG1", "LONG4")


def _int_op(n: int) -> bytes:
    if 0 <= n < 1 << 16:
        return (b"K" + bytes([n])) if n < 256 else b"M" + n.to_bytes(2, "little")
    if -(1 << 31) <= n < 1 << 31:
        return b"J" + n.to_bytes(4, "little", signed=True)
    raw = n.to_bytes(n.bit_length() // 8 + 1, "little", signed=True)
    return b"\x8a" + bytes([len(raw)]) + raw  # LONG1


def _str_op(s: str) -> bytes:
    data = s.encode()
    return b"X" + len(data).to_bytes(4, "little") + data  # BINUNICODE


def pickle_ops(body: bytes) -> list[tuple[str, object, bytes]]:
    """(opcode name, argument, the opcode's bytes) for each opcode of ``body``."""
    ops = list(pickletools.genops(body))
    ends = [pos for _, _, pos in ops[1:]] + [len(body)]
    return [(op.name, arg, body[pos:end]) for (op, arg, pos), end in zip(ops, ends, strict=True)]


def apply_edits(ops: list[tuple[str, object, bytes]], edits) -> bytes:
    """The pickle of ``ops`` (:func:`pickle_ops`) with ``edits`` made (see :func:`opcode_mutations`)."""
    pieces = [raw for _, _, raw in ops]
    for kind, i, arg in sorted(
        edits, key=lambda e: e[0] in ("drop", "repeat", "insert")
    ):  # arguments first, on the original positions
        if i is None:
            continue
        name, value, _ = ops[i] if kind not in ("drop", "repeat", "insert") else (None, None, None)
        if kind == "int":
            pieces[i] = _int_op(arg)
        elif kind == "str":
            pieces[i] = _str_op(arg)
        elif kind == "global":
            pieces[i] = b"c" + arg.replace(" ", "\n").encode() + b"\n"
        elif kind == "bytes":
            data = value[:arg] if arg < 0 else value + bytes(range(arg))
            pieces[i] = b"B" + len(data).to_bytes(4, "little") + data
        elif kind == "memo":
            pieces[i] = (b"j" if "GET" in name else b"r") + arg.to_bytes(4, "little")
        else:
            i %= len(pieces)
            if kind == "drop":
                del pieces[i]
            elif kind == "repeat":
                pieces.insert(i, pieces[i])
            else:
                pieces.insert(i, arg)
    return b"".join(pieces)


def opcode_mutations(body: bytes, max_edits: int = 3):
    """``body`` with one to ``max_edits`` opcodes changed: an integer or string argument replaced
    (:data:`INTS`, :data:`STRINGS`), a global renamed (:data:`GLOBALS`), a byte string cut or
    grown, a memo index moved, or an opcode dropped, repeated or inserted (:data:`BARE_OPS`)."""
    ops = pickle_ops(body)
    where = {
        "int": [i for i, (name, _, _) in enumerate(ops) if name in _INT_OPS],
        "str": [i for i, (name, _, _) in enumerate(ops) if name in ("BINUNICODE", "SHORT_BINUNICODE", "UNICODE")],
        "global": [i for i, (name, _, _) in enumerate(ops) if name == "GLOBAL"],
        "bytes": [i for i, (name, _, _) in enumerate(ops) if name in ("SHORT_BINBYTES", "BINBYTES", "BINBYTES8")],
        "memo": [i for i, (name, _, _) in enumerate(ops) if name in ("BINGET", "LONG_BINGET", "BINPUT", "LONG_BINPUT")],
    }

    def pick(kind):
        return st.sampled_from(where[kind]) if where[kind] else st.just(None)

    edit = st.one_of(
        st.tuples(st.just("int"), pick("int"), st.one_of(st.sampled_from(INTS), st.integers(-(1 << 70), 1 << 70))),
        st.tuples(st.just("str"), pick("str"), st.one_of(st.sampled_from(STRINGS), st.text(max_size=6))),
        st.tuples(st.just("global"), pick("global"), st.sampled_from(GLOBALS)),
        st.tuples(st.just("bytes"), pick("bytes"), st.integers(-64, 64)),
        st.tuples(st.just("memo"), pick("memo"), st.integers(0, 300)),
        st.tuples(st.sampled_from(["drop", "repeat"]), st.integers(0, len(ops) - 1), st.none()),
        st.tuples(st.just("insert"), st.integers(0, len(ops) - 1), st.sampled_from(BARE_OPS)),
    )

    return st.lists(edit, min_size=1, max_size=max_edits).map(lambda edits: apply_edits(ops, edits))


def test_amp_opcode_mutations_are_data_or_our_error(seeds, tmp_path):
    header_end = seeds["amp_npy"].index(b"\n") + 1  # np.save's header: one line
    header, body = seeds["amp_npy"][:header_end], seeds["amp_npy"][header_end:]

    @fuzz(100)
    @given(data=opcode_mutations(body))
    def check(data):
        path = tmp_path / "motion.npy"
        path.write_bytes(header + data)
        m, peak = traced_peak(lambda: accepts_or_refuses(load_motion, path, "amp opcodes"))
        assert peak < MEMORY_BASE + MEMORY_PER_INPUT_BYTE * len(data), peak
        if m is not None:
            valid_motion(m)

    check()


@pytest.fixture(scope="module")
def full_checkpoint():
    """A small checkpoint holding every kind of value a full one does: generator states (uint8),
    environment state (int64, int32, float views of one storage), replay, state dicts."""
    from racon_warp.learning.checkpoint import rng_state

    body = torch.randn(4, 7)
    state = fake_checkpoint(
        rng=rng_state({"env": torch.Generator().manual_seed(0)}), replay={"data": torch.randn(8, 3), "size": 8, "head": 2}, commands_advanced=True,
        env={"world": {"body_q": body, "root": body[:, :3]}, "episode_length": torch.arange(4), "env_clip": torch.zeros(4, dtype=torch.int32)},
    )  # fmt: skip
    buf = io.BytesIO()
    torch.save(state, buf)
    return buf.getvalue()


def rezip(seed: bytes, data_pkl: bytes | None = None, record_edits=()) -> bytes:
    """The torch archive ``seed`` with ``data_pkl`` in place of its pickle and its records edited:
    ``(kind, record index, value)`` drop, cut (to ``value`` bytes), grow, rename (to ``value``),
    duplicate; CRCs and sizes stay consistent, so the reader sees what the edit made."""
    src = zipfile.ZipFile(io.BytesIO(seed))
    entries = [[i.filename, src.read(i)] for i in src.infolist()]
    if data_pkl is not None:
        next(e for e in entries if e[0].endswith("data.pkl"))[1] = data_pkl
    records = [e for e in entries if "/data/" in e[0]]
    for kind, k, value in record_edits:
        entry = records[k % len(records)]
        if kind == "drop" and entry in entries:
            entries.remove(entry)
        elif kind == "cut":
            entry[1] = entry[1][: value % (len(entry[1]) + 1)]
        elif kind == "grow":
            entry[1] = entry[1] + bytes(value % 64 + 1)
        elif kind == "rename":
            entry[0] = value
        elif kind == "duplicate":
            entries.append(list(entry))
    out = io.BytesIO()
    with warnings.catch_warnings(), zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as z:
        warnings.simplefilter("ignore")  # zipfile warns of a duplicate name, which is the point
        for name, data in entries:
            z.writestr(name, data)
    return out.getvalue()


def checkpoint_mutations(seed: bytes, *, records: bool):
    """``seed`` with its pickle mutated (:func:`opcode_mutations`), or with one or two records
    edited (:func:`rezip`) and its pickle maybe mutated too."""
    body = zipfile.ZipFile(io.BytesIO(seed)).read("archive/data.pkl")
    if not records:
        return opcode_mutations(body).map(lambda pkl: rezip(seed, pkl))
    record = st.one_of(
        st.tuples(st.sampled_from(["drop", "duplicate"]), st.integers(0, 1000), st.none()),
        st.tuples(st.sampled_from(["cut", "grow"]), st.integers(0, 1000), st.integers(0, 10_000)),
        st.tuples(
            st.just("rename"),
            st.integers(0, 1000),
            st.sampled_from(["archive/data/99", "archive/data.pkl", "archive/byteorder", "x/data/0", "archive/data/0"]),
        ),
    )

    def build(parts):
        pkl, edits = parts
        return rezip(seed, pkl, edits)

    return st.tuples(st.one_of(st.none(), opcode_mutations(body)), st.lists(record, min_size=1, max_size=2)).map(build)


def test_checkpoint_opcode_and_record_mutations_are_data_or_our_error(full_checkpoint, tmp_path, monkeypatch):
    """A mutated checkpoint is refused with a CheckpointError, or loads as a valid checkpoint whose
    tensors hold no more than the file's bytes and are finite; the reader's memory stays within a
    bound of the file's size. The copy budget is lowered to 1 MiB, so that a mutated size at
    stride 0 (a view of gigabytes, refused by MAX_CHECKPOINT_TENSOR_BYTES) costs nothing here."""
    from racon_warp.learning import checkpoint as ckpt_module

    monkeypatch.setattr(ckpt_module, "MAX_CHECKPOINT_TENSOR_BYTES", 1 << 20)
    load_checkpoint_ok = load_checkpoint(_write(tmp_path / "seed.pt", full_checkpoint))  # the seed itself is valid
    assert load_checkpoint_ok["rng"]["torch"].dtype == torch.uint8

    def check(data):
        path = _write(tmp_path / "model.pt", data)
        ckpt, peak = traced_peak(lambda: accepts_or_refuses(load_checkpoint, path, "checkpoint"))
        assert peak < MEMORY_BASE + MEMORY_PER_INPUT_BYTE * len(data), peak
        if ckpt is not None:
            tensors = [v for v in tree_leaves(ckpt) if isinstance(v, torch.Tensor)]
            assert sum({t.untyped_storage().data_ptr(): t.untyped_storage().nbytes() for t in tensors}.values()) <= len(
                data
            )
            assert all(bool(torch.isfinite(t).all()) for t in tensors if t.is_floating_point())

    fuzz(100)(given(data=checkpoint_mutations(full_checkpoint, records=False))(check))()
    fuzz(40)(given(data=checkpoint_mutations(full_checkpoint, records=True))(check))()


def _write(path, data: bytes):
    path.write_bytes(data)
    return path


@pytest.mark.slow
def test_mutated_files_on_the_command_line_are_one_error_line(seeds, full_checkpoint, tmp_path):
    """Four mutated files through ``racon db build`` and ``racon eval``, each in a child process
    (a crash shows as a signal): exit 2, one ``racon: error:`` line naming the file, no traceback,
    and the children's peak memory that of the program, not of the files."""
    header_end = seeds["amp_npy"].index(b"\n") + 1
    header, amp = seeds["amp_npy"][:header_end], pickle_ops(seeds["amp_npy"][header_end:])
    f8 = next(i for i, (name, arg, _) in enumerate(amp) if arg == "f8")
    fifteen = next(i for i, (name, arg, _) in enumerate(amp) if name in _INT_OPS and arg == 15)
    ckpt = pickle_ops(zipfile.ZipFile(io.BytesIO(full_checkpoint)).read("archive/data.pkl"))
    persid = next(i for i, (name, _, _) in enumerate(ckpt) if name == "BINPERSID")
    numel = max(i for i, (name, _, _) in enumerate(ckpt[:persid]) if name in _INT_OPS)
    cases = [
        (
            "db",
            "dtype.npy",
            header + apply_edits(amp, [("str", f8, "S8")]),
            "AMP motion file refused: numpy dtype called with ('S8'",
        ),
        ("db", "shape.npy", header + apply_edits(amp, [("int", fifteen, 1 << 62)]), "does not match its"),
        ("eval", "numel.pt", rezip(full_checkpoint, apply_edits(ckpt, [("int", numel, 1 << 33)])), "declares"),
        ("eval", "cut.pt", rezip(full_checkpoint, record_edits=[("cut", 0, 3)]), "declares"),
    ]
    peaks = {}
    for command, name, data, needle in cases:
        path = _write(tmp_path / name, data)
        if command == "db":
            done, peaks[name] = _racon_with_peak(
                tmp_path, "db", "build", "x", "--from", path, "--out", tmp_path / "out" / "db.npz", "--quiet"
            )
        else:
            done, peaks[name] = _racon_with_peak(tmp_path, "eval", path, "--num-envs", "2")
        lines = done.stderr.strip().splitlines()
        assert done.returncode == 2 and len(lines) == 1, (name, done.returncode, done.stderr[-2000:])
        assert lines[0].startswith(f"racon: error: {path}: ") and needle in lines[0], lines
    assert not (tmp_path / "out").exists()
    assert all(0 < peak < 2 << 30 for peak in peaks.values()), {
        name: f"{peak >> 20} MiB" for name, peak in peaks.items()
    }


_PEAK_LAUNCHER = (
    "import atexit, os, sys\n"
    "def peak():\n"
    "    hwm = next(line for line in open('/proc/self/status') if line.startswith('VmHWM:'))\n"
    "    open(os.environ['RACON_TEST_PEAK'], 'w').write(hwm.split()[1])\n"
    "atexit.register(peak)\n"
    "from racon_warp.cli import main\n"
    "sys.exit(main(sys.argv[1:]))"
)
"""``racon`` that writes its own peak resident memory [KiB] to the file RACON_TEST_PEAK names at
exit: VmHWM, the high-water mark of this process's own memory since its exec. Neither
RUSAGE_CHILDREN (the largest child this test process ever waited for, other tests' training runs
included) nor the child's RUSAGE_SELF can give it: Linux carries the parent's resident size at
the fork into the child's ``ru_maxrss`` across the exec (at the end of the whole suite, 2.4 GiB
for every child)."""


def _racon_with_peak(tmp_path, *argv) -> tuple[subprocess.CompletedProcess, int]:
    """``racon ARGV`` in a child process; its outcome and its peak resident memory [bytes]."""
    peak_file = tmp_path / "peak.txt"
    env = dict(
        os.environ,
        PYTHONPATH=os.pathsep.join([str(Path(__file__).resolve().parents[2]), *sys.path]),
        RACON_TEST_PEAK=str(peak_file),
    )
    done = subprocess.run(
        [sys.executable, "-c", _PEAK_LAUNCHER, *map(str, argv)], capture_output=True, text=True, env=env, timeout=300
    )
    return done, int(peak_file.read_text()) << 10  # KiB on Linux
