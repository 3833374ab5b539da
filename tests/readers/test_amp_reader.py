"""AMP ``.npy`` files are parsed as data: the opcode reader of ``amp_npy`` builds every value
itself, so no state a file chooses reaches numpy (issue 27, item 1). The hostile files are
assembled here, opcode by opcode; none is committed."""

from __future__ import annotations

import os
import pickle
import re
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from racon_warp.motion import MotionError, load_motion
from racon_warp.motion.formats import amp_npy

from ..conftest import motion_file
from ..motion_writers import write_amp_npy

ROOT = Path(__file__).resolve().parents[2]


def npy_file(path: Path, body: bytes) -> Path:
    """``body`` (a pickle) behind the ``.npy`` header numpy writes for an object array of shape ()."""
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "|O", "fortran_order": False, "shape": ()})
        f.write(body)
    return path


class Ops:
    """A pickle written opcode by opcode (protocol 4), as an attacker would write it."""

    def __init__(self):
        self.out = bytearray(b"\x80\x04")

    def __call__(self, *parts) -> Ops:
        for p in parts:
            self.out += p
        return self

    @staticmethod
    def str(s: str) -> bytes:
        return b"\x8c" + bytes([len(s)]) + s.encode()

    @staticmethod
    def bytes(b: bytes) -> bytes:
        return b"C" + bytes([len(b)]) + b

    @staticmethod
    def int(n: int) -> bytes:
        return b"J" + struct.pack("<i", n)

    @classmethod
    def name(cls, module: str, attr: str) -> bytes:
        return cls.str(module) + cls.str(attr) + b"\x93"  # STACK_GLOBAL

    @staticmethod
    def get(i: int) -> bytes:
        return b"h" + bytes([i])

    MEMOIZE, MARK, TUPLE, TUPLE1, TUPLE3, REDUCE, BUILD, SETITEM, APPEND, POP, STOP = (
        b"\x94",
        b"(",
        b"t",
        b"\x85",
        b"\x87",
        b"R",
        b"b",
        b"s",
        b"a",
        b"0",
        b".",
    )
    NONE, FALSE, TRUE, EMPTY_DICT, EMPTY_LIST, EMPTY_TUPLE = b"N", b"\x89", b"\x88", b"}", b"]", b")"

    def dtype_state(self, order: str, elsize: int, alignment: int, flags: int) -> Ops:
        o = self
        return o(
            o.MARK,
            o.int(3),
            o.str(order),
            o.NONE,
            o.NONE,
            o.NONE,
            o.int(elsize),
            o.int(alignment),
            o.int(flags),
            o.TUPLE,
        )


def dtype_attack(
    name: str = "S8", *, order: str = "|", elsize: int = 8, alignment: int = 1, rewritten_elsize: int = 0x7FFFFFFF
) -> bytes:
    """The issue's crash (381 bytes): one array built with dtype ``name`` (state ``order, elsize,
    alignment``), then a second BUILD on that dtype, shared through the memo, rewrites its item
    size; SETITEMs hand the array on, and the loader's error message reads its items far beyond
    its 8 bytes (SIGSEGV before the opcode reader)."""
    o = Ops()
    o(
        o.name("numpy._core.multiarray", "_reconstruct"),
        o.MEMOIZE,
        o.name("numpy", "ndarray"),
        o.MEMOIZE,
        o.name("numpy", "dtype"),
        o.MEMOIZE,
    )  # memo 0-2
    # the outer object array of shape ()
    o(o.get(0), o.get(1), b"K\x00", o.TUPLE1, o.bytes(b"b"), o.TUPLE3, o.REDUCE)
    o(o.MARK, b"K\x01", o.EMPTY_TUPLE, o.get(2), o.str("O8"), o.FALSE, o.TRUE, o.TUPLE3, o.REDUCE).dtype_state(
        "|", -1, -1, 63
    )(o.BUILD, o.FALSE, o.EMPTY_LIST)
    o(o.EMPTY_DICT, o.str("skeleton_tree"), o.EMPTY_DICT, o.str("node_names"))
    # one element of the dtype (memo 3), 8 bytes of data
    o(o.get(0), o.get(1), b"K\x00", o.TUPLE1, o.bytes(b"b"), o.TUPLE3, o.REDUCE)
    o(
        o.MARK, b"K\x01", b"K\x01", o.TUPLE1, o.get(2), o.str(name), o.FALSE, o.TRUE, o.TUPLE3, o.REDUCE, o.MEMOIZE
    ).dtype_state(order, elsize, alignment, 0)(o.BUILD)
    o(o.FALSE, o.bytes(b"A" * 8), o.TUPLE, o.BUILD)
    # the dtype's state rewritten after the array holds it
    o(o.get(3)).dtype_state(order, rewritten_elsize, 1, 0)(o.BUILD, o.POP)
    o(o.SETITEM, o.SETITEM, o.APPEND, o.TUPLE, o.BUILD, o.STOP)
    return bytes(o.out)


def run_racon(*argv) -> subprocess.CompletedProcess:
    """``racon ARGV`` in a child process, so that a crash shows as a signal, not a lost test run."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), *sys.path]))
    return subprocess.run(
        [sys.executable, "-m", "racon_warp.cli", *map(str, argv)], capture_output=True, text=True, env=env, timeout=300
    )


def test_flexible_dtype_rewritten_by_build_is_refused_not_a_crash(tmp_path):
    evil = npy_file(tmp_path / "evil.npy", dtype_attack())
    assert evil.stat().st_size < 400
    done = run_racon("db", "build", "x", "--from", evil, "--out", tmp_path / "out" / "db.npz", "--quiet")
    assert done.returncode == 2, (done.returncode, done.stderr[-2000:])  # -11 (SIGSEGV) before the opcode reader
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        f"racon: error: {evil}: AMP motion file refused: numpy dtype called with ('S8'"
    ), lines
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "attack, needle",
    [
        (
            dtype_attack("f8", order="<", elsize=-1, alignment=-1),
            "BUILD of a numpy dtype whose state is already set",
        ),  # admitted dtype, state set twice
        (
            dtype_attack("f8", order="<", elsize=1 << 20, alignment=-1),
            r"numpy dtype f8 with state \(3, '<', None, None, None, 1048576",
        ),
        (dtype_attack("V8"), r"numpy dtype called with \('V8'"),
        (dtype_attack("U2"), r"numpy dtype called with \('U2'"),
        (dtype_attack("f2", order="<", elsize=-1, alignment=-1), r"numpy dtype called with \('f2'"),
    ],
)
def test_only_listed_dtypes_and_only_numpy_s_own_dtype_state(tmp_path, attack, needle):
    with pytest.raises(MotionError, match=f"evil.npy: AMP motion file refused: {needle}"):
        load_motion(npy_file(tmp_path / "evil.npy", attack))


@pytest.fixture(scope="module")
def walk():
    return load_motion(motion_file("deepmimic/humanoid3d_walk.txt")).resampled(30).ground_aligned()


@pytest.fixture(scope="module")
def walk_fields(walk, tmp_path_factory):
    """The walk as poselib's dict, read back by numpy's own (trusting) reader."""
    path = tmp_path_factory.mktemp("amp") / "walk.npy"
    write_amp_npy(walk, path)
    return np.load(path, allow_pickle=True).item()


def pickled(fields, protocol: int = 4) -> bytes:
    return pickle.dumps(np.array(fields, dtype=object), protocol=protocol)


@pytest.mark.parametrize(
    "layout",
    [
        "protocol 2",
        "protocol 2, numpy 1 names",
        "protocol 3",
        "protocol 3, numpy 1 names",
        "protocol 4",
        "protocol 5",
        "big-endian, Fortran order, float32",
    ],
)
def test_every_numpy_layout_of_a_poselib_file_reads_the_same(walk, walk_fields, tmp_path, layout):
    fields = {**walk_fields, "skeleton_tree": dict(walk_fields["skeleton_tree"])}
    if layout.startswith("big-endian"):
        rot = fields["rotation"]["arr"]
        fields["rotation"] = {"arr": np.asfortranarray(rot.astype(">f4")), "context": {"dtype": "float32"}}
        fields["root_translation"] = {"arr": fields["root_translation"]["arr"].astype(">f8")}
        fields["skeleton_tree"]["parent_indices"] = {
            "arr": fields["skeleton_tree"]["parent_indices"]["arr"].astype(">i4")
        }
        fields["fps"] = np.float64(fields["fps"])  # a numpy scalar
    body = pickled(fields, protocol=int(layout.split()[1].rstrip(",")) if layout.startswith("protocol") else 4)
    if layout.startswith("protocol 2"):  # bytes as _codecs.encode(text, 'latin1'): plain data, read (issue 34)
        assert b"_codecs\nencode" in body
    if "numpy 1" in layout:
        assert b"numpy._core.multiarray\n_reconstruct" in body  # GLOBAL, as numpy 1 wrote it
        body = body.replace(b"numpy._core.", b"numpy.core.")
    m = load_motion(npy_file(tmp_path / "walk.npy", body))
    tol = 1e-6 if layout.startswith("big-endian") else 0.0
    np.testing.assert_allclose(m.root_pos, walk.root_pos, atol=tol)
    np.testing.assert_allclose(m.body_pos, walk.body_pos, atol=1e-5)
    assert m.fps == walk.fps and m.num_frames == walk.num_frames


def test_protocol_2_bytes_are_only_latin1_text_encoded(tmp_path):
    """_codecs.encode is interpreted, never called: only (text, 'latin1') makes bytes; another
    codec, or text beyond latin-1, is refused with one line."""

    class Encode:
        def __init__(self, *args):
            self.args = args

        def __reduce__(self):
            import _codecs

            return _codecs.encode, self.args

    for args, needle in [
        (("abc", "utf-8"), r"numpy encode called with \('abc', 'utf-8'\)"),
        (("\u0394", "latin1"), "beyond latin-1"),
    ]:
        path = npy_file(tmp_path / "x.npy", pickle.dumps(np.array({"x": Encode(*args)}, dtype=object), protocol=2))
        with pytest.raises(MotionError, match=needle):
            amp_npy._read_pickled_dict(path)


def test_arrays_are_new_writable_and_of_the_file_s_bytes(tmp_path):
    fields = {
        "x": {"arr": np.arange(6, dtype=">i8").reshape(2, 3)},
        "flags": np.array([True, False]),
        "n": [1, 2.5, None, "s", (1, 2)],
    }
    data = amp_npy._read_pickled_dict(npy_file(tmp_path / "x.npy", pickled(fields)))
    x = data["x"]["arr"]
    assert (
        type(x) is np.ndarray
        and x.dtype == np.dtype(">i8")
        and x.flags.writeable
        and x.tolist() == [[0, 1, 2], [3, 4, 5]]
    )
    assert data["flags"].tolist() == [True, False] and data["n"] == [1, 2.5, None, "s", (1, 2)]
    bad_bool = pickled({"flags": np.array([True, False])}).replace(b"C\x02\x01\x00", b"C\x02\x07\x00")
    with pytest.raises(
        MotionError, match="x.npy: AMP motion file refused: a numpy bool array holding bytes other than 0 and 1"
    ):
        amp_npy._read_pickled_dict(npy_file(tmp_path / "x.npy", bad_bool))


def test_a_frame_reused_by_reference_is_refused(walk_fields, tmp_path):
    """The issue's 8 MB file that names one frame 2 M times (6 GB, 4 min before): an array or a
    list referenced again through the memo, which poselib never writes."""
    frame = walk_fields["rotation"]["arr"][0]
    for name, rotation in [("array", [frame] * 2000), ("list", [frame.tolist()] * 2000)]:
        path = npy_file(tmp_path / f"{name}.npy", pickled({**walk_fields, "rotation": {"arr": rotation}}))
        assert path.stat().st_size < 20_000
        with pytest.raises(MotionError, match=f"{name}.npy: AMP motion file refused: a {name} referenced twice"):
            load_motion(path)


def test_budgets_name_their_limit_and_the_file(walk_fields, tmp_path, monkeypatch):
    deep: list = []
    for _ in range(amp_npy.MAX_PICKLE_DEPTH):
        deep = [deep]
    shared_tuple = [(1.0,) * 1000] * 1001  # 10 kB that would be a million floats
    for name, fields, needle in [
        ("deep", {"rotation": deep}, "nests containers deeper than the 32 levels accepted (MAX_PICKLE_DEPTH)"),
        ("tuples", {"rotation": shared_tuple}, "builds more than the 1000000 values accepted (MAX_PICKLE_ITEMS)"),
    ]:
        with pytest.raises(MotionError, match=rf"{name}.npy: AMP motion file refused: {re.escape(needle)}"):
            load_motion(npy_file(tmp_path / f"{name}.npy", pickled(fields)))
    path = npy_file(tmp_path / "walk.npy", pickled(walk_fields))
    load_motion(path)  # within the defaults
    monkeypatch.setattr(amp_npy, "MAX_PICKLE_ARRAY_BYTES", 1000)
    with pytest.raises(
        MotionError,
        match=r"walk.npy: AMP motion file refused: holds more than the 1000 bytes of arrays accepted \(MAX_PICKLE_ARRAY_BYTES\)",
    ):
        load_motion(path)
