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
import re
import signal
import zipfile
from contextlib import contextmanager

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from racon_warp.cli import main
from racon_warp.errors import RaconError
from racon_warp.learning.checkpoint import CHECKPOINT_VERSION, load_checkpoint
from racon_warp.motion import Motion, load_motion
from racon_warp.motion.database import MotionDatabase
from racon_warp.motion.formats import read_text

from .conftest import motion_file
from .motion_writers import write_amp_npy, write_cmu_bvh
from .test_security import fake_checkpoint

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
        print("\nfuzz inputs tried:", dict(TRIED), "total", sum(v for k, v in TRIED.items() if not k.endswith("accepted")))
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


def accepts_or_refuses(read, path, kind: str):
    """``read(path)``: our error or a result; anything else propagates and fails the test."""
    TRIED[kind] += 1
    with time_limit(HANG_S):
        try:
            result = read(path)
        except RaconError as e:
            if os.environ.get("RACON_FUZZ_REPORT"):
                message = re.sub(r"[-+]?\d[\w.+-]*", "#", str(e).replace(str(path), "FILE"))
                REFUSALS[kind, message[:70]] += 1
            return None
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
    number = st.one_of(FLOATS.map(repr), st.integers(-(10**20), 10**20).map(str), st.sampled_from(["nan", "-inf", "1e999", "0", "-1"]))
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


FLOATS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, 1.0, -1.0, 1e300, 1e-300, 0.0333]))


def arrays():
    """Random numeric/str numpy arrays of small random shapes, including NaN and extremes."""
    dtypes = st.one_of(hnp.floating_dtypes(), hnp.integer_dtypes(), hnp.boolean_dtypes(), hnp.unicode_string_dtypes(max_len=4))
    return hnp.arrays(dtypes, hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=5))


# -- real seed files, made small ---------------------------------------------------------------
@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    out = {}
    walk = json.loads(read_text(motion_file("deepmimic/humanoid3d_walk.txt")))
    out["deepmimic"] = json.dumps({"Loop": "wrap", "Frames": walk["Frames"][:20]}, separators=(", ", ": ")).encode()
    # no third-party BVH or AMP files are in the repository: written from its own clips
    written = tmp_path_factory.mktemp("written")
    write_cmu_bvh(load_motion(motion_file("deepmimic/humanoid3d_walk.txt")).resampled(30).ground_aligned().slice(0, 20), written / "walk.bvh")
    out["bvh"] = (written / "walk.bvh").read_bytes()
    write_amp_npy(load_motion(motion_file("deepmimic/humanoid3d_run.txt")).resampled(30).ground_aligned(), written / "run.npy")
    out["amp_npy"] = (written / "run.npy").read_bytes()
    buf = io.BytesIO()
    rng = np.random.default_rng(0)
    np.savez(buf, poses=rng.normal(0, 0.2, (20, 156)), trans=np.zeros((20, 3)) + [0, 0, 0.9], mocap_framerate=np.array(30.0), gender=np.array("neutral"))
    out["amass"] = buf.getvalue()
    motion = load_motion(motion_file("deepmimic/humanoid3d_walk.txt")).resampled(30).ground_aligned()
    db = MotionDatabase.build("walk", [motion.slice(0, 20)])
    out["db_fields"] = {f: np.asarray(v) for f, v in np.load(db.save(tmp_path_factory.mktemp("seed") / "db.npz")).items()}
    buf = io.BytesIO()
    np.savez(buf, **out["db_fields"])
    out["db"] = buf.getvalue()
    buf = io.BytesIO()
    torch.save(fake_checkpoint(), buf)
    out["checkpoint"] = buf.getvalue()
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


BVH_WORDS = ("ROOT", "JOINT", "End", "Site", "{", "}", "OFFSET", "CHANNELS", "MOTION", "Frames:", "Frame", "Time:", "Xrotation", "Zposition", "Hips", "LeftUpLeg")


@pytest.mark.parametrize("kind, suffix", [("deepmimic", ".txt"), ("bvh", ".bvh"), ("amp_npy", ".npy"), ("amass", ".npz")])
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
    names = ("pelvis", "torso", "head", "right_upper_arm", "right_lower_arm", "right_hand", "left_upper_arm", "left_lower_arm", "left_hand", "right_thigh", "right_shin", "right_foot", "left_thigh", "left_shin", "left_foot")
    leaf = st.one_of(st.none(), st.booleans(), st.integers(), FLOATS, st.text(max_size=8), arrays())
    value = st.recursive(leaf, lambda c: st.one_of(st.lists(c, max_size=3), st.dictionaries(st.sampled_from(["arr", "x", "node_names"]), c, max_size=3)), max_leaves=8)
    rot = hnp.arrays(np.float32, st.tuples(st.integers(0, 4), st.sampled_from([15, 14]), st.sampled_from([4, 3])), elements=st.floats(-2, 2, width=32))
    motion_dict = st.fixed_dictionaries(
        {
            "rotation": st.one_of(rot.map(lambda a: {"arr": a}), value),
            "root_translation": st.one_of(hnp.arrays(np.float64, st.tuples(st.integers(0, 4), st.just(3))).map(lambda a: {"arr": a}), value),
            "skeleton_tree": st.one_of(st.just({"node_names": list(names), "local_translation": {"arr": np.zeros((15, 3))}}), value),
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

    return st.dictionaries(st.sampled_from(["poses", "trans", "mocap_framerate", "betas"]), arrays(), max_size=4).map(npz)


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

    edit = st.tuples(st.sampled_from(names), st.one_of(st.none(), arrays(), st.sampled_from(names).map(lambda n: fields[n])))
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
    # refused by its 1000-fold expansion (MAX_NPZ_EXPANSION) before the header's shape is read
    with pytest.raises(RaconError, match="expansion accepted"):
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
