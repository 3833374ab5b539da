"""Issue 34, motion files and databases: every value they give is checked before it is used.

Each hostile input is generated here (none is committed) in the shape the issue found it, at a
size that keeps the suite fast; each ends in one ``racon: error:`` line naming the file, exit
status 2, no traceback, and a traced peak of Python and numpy memory under
:data:`PEAK_BYTES`. Legitimate inputs that were refused (protocol-2 pickles are in
``test_amp_reader.py``; a compressed AMASS file of zeros here) load. The issue's own sizes
(an 80 MB DeepMimic file, a 224 MB BVH, six links to a 500k-frame AMP file) are run with
``RACON_SLOW=1``, each in its own process, measuring its peak resident memory.
"""

from __future__ import annotations

import gzip
import json
import os
import subprocess
import sys
import time
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pytest

from racon_warp.cli import main
from racon_warp.limits import MAX_MESSAGE_CHARS

from ..cli.test_user_errors import assert_one_error
from ..conftest import ROOT, motion_file

pytestmark = pytest.mark.usefixtures("fresh_log_handlers")

PEAK_BYTES = 512 << 20
"""Most memory [bytes] any fast hostile case may trace (Python objects and numpy arrays)."""
SLOW = pytest.mark.skipif(not os.environ.get("RACON_SLOW"), reason="the issue's full-size files: set RACON_SLOW=1")


def refused(capsys, needle: str, *argv) -> int:
    """Run ``racon ARGV`` traced; assert one short error line holding ``needle``; the peak."""
    capsys.readouterr()
    tracemalloc.start()
    try:
        code = main([str(a) for a in argv])
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    err = capsys.readouterr().err.strip().splitlines()
    assert_one_error(code, err, needle)
    assert len(err[-1]) <= len("racon: error: ") + MAX_MESSAGE_CHARS, err[-1][:200]
    assert peak < PEAK_BYTES, peak
    if os.environ.get("RACON_FUZZ_REPORT"):
        with capsys.disabled():
            print(f"\n  traced peak {peak / 2**20:.1f} MiB: {err[-1][:110]}")
    return peak


def refused_build(capsys, tmp_path, path, needle: str) -> int:
    """``racon db build x --from PATH --out TMP/x.npz`` refused as :func:`refused` asserts."""
    return refused(capsys, needle, "db", "build", "x", "--from", path, "--out", tmp_path / "x.npz")


# -- motion files -------------------------------------------------------------------------------
def test_a_gzip_of_empty_deepmimic_frames_is_refused_before_parsing(tmp_path, capsys):
    """The issue's 233 KB gzip parsed into millions of empty lists (6.25 GB); the brackets are
    counted first, so it is refused holding only its text."""
    path = tmp_path / "empty.txt.gz"
    path.write_bytes(gzip.compress(b'{"Loop": "none", "Frames": [' + b"[]," * 10_000_000 + b"[]]}", 9))
    assert path.stat().st_size < 300_000
    refused_build(
        capsys,
        tmp_path,
        path,
        f"{path}: 10000001 frames is more than the 500000 accepted for one motion (MAX_MOTION_FRAMES)",
    )


def test_deepmimic_rows_of_few_characters_are_refused_before_parsing(tmp_path, capsys):
    """Values beyond what the frame budget can hold (the issue's 80 MB of ``[0,0,...]`` rows)."""
    path = tmp_path / "zeros.txt"
    path.write_text('{"Frames": [[' + "0," * 30_000_000 + "0]]}")
    refused_build(
        capsys,
        tmp_path,
        path,
        f"{path}: 30000000 values or more, beyond 500000 frames of 44 numbers (MAX_MOTION_FRAMES)",
    )


@pytest.mark.parametrize("value, shown", [(True, "True"), ("1", "'1'"), (None, "None")])
def test_deepmimic_values_are_numbers(tmp_path, capsys, value, shown):
    """numpy took ``true`` and ``"1"`` for 1.0; a frame's values are JSON numbers only."""
    from racon_warp.motion.formats import read_text

    frames = json.loads(read_text(motion_file("deepmimic/humanoid3d_walk.txt")))
    frames["Frames"][3][7] = value
    path = tmp_path / "walk.txt"
    path.write_text(json.dumps(frames))
    refused_build(capsys, tmp_path, path, f"{path}: frame 3: value 7 must be a number, got {shown}")


def _bvh_hierarchy() -> str:
    return "HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n End Site\n {\n  OFFSET 0 1 0\n }\n}\n"


def test_a_bvh_is_parsed_without_a_python_object_per_value(tmp_path, capsys):
    """A BVH's frames are parsed by numpy from the text: 3 M values traced as 24 MB of floats
    and the text, not 3 M Python strings (a 224 MB file took 6.8 GB as words)."""
    path = tmp_path / "short.bvh"
    path.write_text(_bvh_hierarchy() + "MOTION\nFrames: 500000\nFrame Time: 0.01\n" + "0 0 0 0 0 0\n" * 499_000)
    peak = refused_build(
        capsys, tmp_path, path, f"{path}: frame 499000: file ends early (500000 frames of 6 channels announced)"
    )
    assert peak < 120 << 20, peak
    path.write_text(_bvh_hierarchy() + "MOTION\nFrames: 100000000\nFrame Time: 0.01\n0 0 0 0 0 0\n")
    refused_build(capsys, tmp_path, path, f"{path}: 100000000 frames is more than the 500000 accepted")


def test_a_compressed_amass_file_of_zeros_loads(tmp_path):
    """A still pose at the origin compresses a thousand-fold: legitimate, and read (it was
    refused as a compression bomb); the budget is on what it expands to."""
    from racon_warp.motion import load_motion

    path = tmp_path / "still.npz"
    np.savez_compressed(
        path,
        poses=np.zeros((20_000, 156)),
        trans=np.zeros((20_000, 3)),
        mocap_framerate=np.array(60.0),
        betas=np.zeros(16),
    )
    assert path.stat().st_size * 100 < 20_000 * 159 * 8
    m = load_motion(path)
    assert m.num_frames == 20_000 and m.fps == 60.0


def test_a_small_npz_declaring_gigabytes_is_refused_before_inflating(tmp_path, capsys, monkeypatch):
    from racon_warp.fileio import files as io_module

    path = tmp_path / "bomb.npz"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z, z.open("keys.npy", "w", force_zip64=True) as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "<f4", "fortran_order": False, "shape": (9 << 22,)})
        for _ in range(9 << 4):  # 144 MiB of zeros declared, about 150 kB on disk
            f.write(bytes(1 << 20))
    assert path.stat().st_size < 1 << 20
    monkeypatch.setattr(io_module, "MAX_ARRAY_FILE_BYTES", 128 << 20)  # 8 GiB in the product: the case at 1/64 scale
    monkeypatch.setattr(io_module, "read_npy", lambda *a: pytest.fail("a member was inflated"))
    refused(
        capsys,
        f"{path}: declares 150995072 bytes of arrays, more than the 134217728 accepted for a motion database (MAX_ARRAY_FILE_BYTES)",
        "db",
        "info",
        path,
    )


def _zero_database(path: Path, frames: int, clips: int) -> Path:
    """A database file in racon's layout whose arrays are all zeros (its rotations are no
    rotations), compressed: what a small file expanding many-fold looks like."""
    from racon_warp.character import load_skeleton, skeleton_fingerprint
    from racon_warp.motion.database import _ARRAYS, DATABASE_MARK, SCHEMA_VERSION
    from racon_warp.motion.features import FEATURE_NAMES

    skel = load_skeleton()
    dims = {"dofs": skel.num_dofs, "bodies": skel.num_bodies}
    counts = {"F": frames, "M": clips, "N": 1}
    arrays = {
        name: np.zeros((counts[lead], *(dims.get(d, d) for d in rest)), dtype)
        for name, (dtype, lead, rest) in _ARRAYS.items()
        if dtype is not np.str_
    }
    scalars = dict(
        name=np.array("zeros"),
        fps=np.array(30.0),
        clip_frames=np.array(15),
        skeleton=np.array(skeleton_fingerprint(skel)),
        contacts=np.array("feet"),
    )
    np.savez_compressed(
        path, **arrays, **scalars, motion_sources=np.array(["z"]), motion_labels=np.array(["z"]), feature_names=np.array(FEATURE_NAMES),
        schema_version=np.array(SCHEMA_VERSION), racon_warp_database=np.array(DATABASE_MARK),
    )  # fmt: skip
    return path


def test_a_database_is_refused_by_its_small_fields_before_its_bulk_is_inflated(tmp_path, capsys, monkeypatch):
    """Fields are read smallest first and checked as they are read: a database of zeros (the
    issue's 92 MB file expanded 47-fold, to 4.6 GB) is refused at its root rotations, before the
    body positions and rotations (four fifths of its bytes) are inflated."""
    from racon_warp.fileio import files as io_module

    path = _zero_database(tmp_path / "zeros.npz", 200_000, 1000)
    read, inflated = io_module.read_npy, []
    monkeypatch.setattr(
        io_module,
        "read_npy",
        lambda f, size, where, **k: inflated.append(where.rsplit("'", 2)[1]) or read(f, size, where, **k),
    )
    refused(capsys, f"{path}: frame 0: field 'root_rot' is not a unit quaternion (norm 0.000)", "db", "info", path)
    assert "root_rot" in inflated and not {"body_pos", "body_rot", "dofs", "dof_vel"} & set(inflated), inflated


def test_links_to_one_motion_file_count_once(tmp_path, monkeypatch):
    """Six links to one file (the issue's six links to a 500k-frame AMP file took 7.2 GB) are one
    motion of the database: each file is read once, whatever names it has."""
    from racon_warp.motion import formats
    from racon_warp.motion.registry import build_database

    src = motion_file("deepmimic/humanoid3d_walk.txt")
    folder = tmp_path / "motions"
    folder.mkdir()
    walk = folder / f"walk{''.join(src.suffixes)}"
    walk.write_bytes(src.read_bytes())
    for i in range(3):
        (folder / f"soft{i}{''.join(src.suffixes)}").symlink_to(walk)
        os.link(walk, folder / f"hard{i}{''.join(src.suffixes)}")
    loads, load = [], formats.load_motion
    monkeypatch.setattr(formats, "load_motion", lambda p, **k: loads.append(p) or load(p, **k))
    db = build_database("walks", [folder])
    assert len(loads) == 1 and db.motion_sources.shape == (1,)


def test_a_database_build_is_checked_against_memory_as_its_motions_load(tmp_path, capsys, monkeypatch):
    """Each file within its own budget, the database as a whole beyond what the machine has
    left: refused naming the file that crossed it, before the database's arrays are made."""
    from racon_warp.motion import database
    from racon_warp.motion.database import MotionDatabase

    monkeypatch.setattr(database, "BUILD_BYTES_PER_FRAME", 1 << 40)  # a machine far too small for this database
    monkeypatch.setattr(MotionDatabase, "build", lambda *a, **k: pytest.fail("the database was built"))
    path = motion_file("deepmimic/humanoid3d_run.txt")
    refused_build(capsys, tmp_path, path, f"{path}: a database of")


@pytest.mark.parametrize("folder", ["/", "/usr", "/etc", "~"])
def test_system_folders_are_refused_before_any_walk(capsys, folder):
    """A database of ``/`` walked the filesystem for 39 s, parsing whatever JSON it met."""
    start = time.perf_counter()
    refused(
        capsys, "is a system or home folder, not a folder of motion files", "db", "info", os.path.expanduser(folder)
    )
    assert time.perf_counter() - start < 5.0


def test_walks_are_bounded_in_depth_and_count(tmp_path, monkeypatch, capsys):
    from racon_warp.motion import registry

    deep = tmp_path / "deep"
    (deep / "/".join("abcdefghij")).mkdir(parents=True)
    refused(capsys, "is more than 8 folders below", "db", "info", deep)
    wide = tmp_path / "wide"
    wide.mkdir()
    for i in range(60):
        (wide / f"note{i}.json").write_text("{}")
    monkeypatch.setattr(registry, "MAX_WALK_ENTRIES", 50)
    refused(capsys, f"{wide} holds more than 50 files and folders (MAX_WALK_ENTRIES)", "db", "info", wide)


# -- messages and memory errors -----------------------------------------------------------------
def test_a_memory_error_while_reading_is_one_line_naming_the_file(tmp_path, capsys, monkeypatch):
    from racon_warp.motion.formats import deepmimic

    def exhausted(*a, **k):
        raise MemoryError

    monkeypatch.setattr(deepmimic, "local_rotations_to_dofs", exhausted)
    path = motion_file("deepmimic/humanoid3d_walk.txt")
    refused_build(
        capsys, tmp_path, path, f"{path}: out of memory (the machine could not allocate what this file asks for)"
    )


def test_long_messages_are_cut_keeping_the_file_and_the_end():
    from racon_warp.cli.main import user_message

    line = user_message(ValueError("/data/a.npz: field " + "x" * 100_000 + " must be finite"))
    assert (
        len(line) <= MAX_MESSAGE_CHARS and line.startswith("/data/a.npz: field xxx") and line.endswith("must be finite")
    )


# -- the issue's sizes, each in its own process ---------------------------------------------------
def _peak_rss(tmp_path, code: str) -> tuple[int, str, int]:
    """Run ``code`` in a fresh Python: its exit status, its stderr and its peak resident memory
    [bytes], read by the child itself (``VmHWM``) as it exits: the ``ru_maxrss`` that ``wait4``
    reports starts from the parent's resident size at the fork."""
    report = tmp_path / "vmhwm"
    probe = (
        f"import atexit; atexit.register(lambda: open({str(report)!r}, 'w').write(open('/proc/self/status').read())); "
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run(
        [sys.executable, "-c", probe + code],
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        env=env,
        cwd=tmp_path,
        text=True,
    )
    hwm = next(int(line.split()[1]) for line in report.read_text().splitlines() if line.startswith("VmHWM:"))
    return proc.returncode, proc.stderr, hwm * 1024


@SLOW
def test_the_issue_s_full_size_files_stay_under_3_gb(tmp_path):
    big_dm = tmp_path / "rows.txt"
    big_dm.write_text('{"Frames": [' + "[]," * 26_000_000 + "[]]}")  # 80 MB of empty rows
    big_bvh = tmp_path / "big.bvh"
    with open(big_bvh, "w") as f:
        f.write(_bvh_hierarchy() + "MOTION\nFrames: 500000\nFrame Time: 0.0083333\n")
        row = "0.1 0.2 0.3 0.4 0.5 0.6 " * 6 + "\n"
        for _ in range((224 << 20) // len(row)):
            f.write(row)
    from racon_warp.motion import Motion, load_motion

    from ..motion_writers import write_amp_npy

    walk = load_motion(motion_file("deepmimic/humanoid3d_walk.txt"))
    still = [
        np.repeat(a[:1], 500_000, axis=0) for a in (walk.root_pos, walk.root_rot, walk.dofs)
    ]  # its first pose held: no seam to teleport over
    tiled = Motion(fps=walk.fps, root_pos=still[0], root_rot=still[1], dofs=still[2])
    links = tmp_path / "amp"
    links.mkdir()
    write_amp_npy(tiled, links / "long.npy")  # 500k frames: the most one motion may hold
    del tiled
    for i in range(5):
        (links / f"link{i}.npy").symlink_to(links / "long.npy")
    small_gzip = tmp_path / "empty.txt.gz"
    small_gzip.write_bytes(
        gzip.compress(b'{"Frames": [' + b"[]," * 85_000_000 + b"[]]}", 9)
    )  # the issue's 233 KB gzip: 255 MB of empty frames
    zeros = _zero_database(tmp_path / "zeros.npz", 6_000_000, 10_000)  # about 4.2 GB of zeros in a small file
    peaks = {}
    cases = [
        ("233 KB gzip of empty DeepMimic frames", ["db", "build", "x", "--from", small_gzip], 2), ("80 MB DeepMimic of empty rows", ["db", "build", "x", "--from", big_dm], 2),
        ("224 MB BVH", ["db", "build", "x", "--from", big_bvh], 2), ("six links to a 500k-frame AMP file", ["db", "build", "x", "--from", links], 0),
        (f"{zeros.stat().st_size >> 20} MB npz of a 4.2 GB database of zeros", ["db", "info", zeros], 2),
    ]  # fmt: skip
    for name, argv, status in cases:
        argv = [str(a) for a in argv] + (["--out", "x.npz", "--quiet", "--overwrite"] if argv[1] == "build" else [])
        code, err, peak = _peak_rss(tmp_path, f"import sys; from racon_warp.cli import main; sys.exit(main({argv!r}))")
        peaks[name] = peak
        print(name, f"peak RSS {peak / 2**20:.0f} MiB", err.strip().splitlines()[-1:] if err.strip() else "")
        assert code == status and err.count("racon: error:") == (status == 2) and "Traceback" not in err, err[-2000:]
        assert peak < 3 << 30, (name, peak)
    print({k: f"{v / 2**20:.0f} MiB" for k, v in peaks.items()})
