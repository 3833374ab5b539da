"""BVH and AMASS loaders. The repository holds no file of either format: the tests write the real
DeepMimic walk in each layout (tests/motion_writers.py) and check that loading gives the walk
back; the BVH test also reads the real CMU take when one is beside the checkout."""

import json

import numpy as np
import pytest

from racon_warp import quat
from racon_warp.motion import MotionError, load_motion
from racon_warp.motion.formats import amass
from racon_warp.motion.formats import bvh as bvh_format
from racon_warp.motion.retarget import Z_UP_FROM_Y_UP_FACING_Z

from ..conftest import extra_motion_file, motion_file
from ..motion_writers import write_amass_like, write_cmu_bvh

POSE_TOL = 1e-4  # [m] round trip through a text format written with 6 decimals


@pytest.fixture(scope="module")
def walk():
    return load_motion(motion_file("deepmimic/humanoid3d_walk.txt"))


@pytest.fixture(scope="module")
def bvh_file(walk, tmp_path_factory):
    """The real CMU take (subject 1, 120 fps) when it is beside the checkout, else the walk written as CMU BVH."""
    real = extra_motion_file("bvh_cmu/01_01.bvh")
    if real is not None:
        return real
    path = tmp_path_factory.mktemp("bvh") / "walk.bvh"
    write_cmu_bvh(walk, path)
    return path


def test_bvh_round_trip(walk, tmp_path):
    path = tmp_path / "walk.bvh"
    write_cmu_bvh(walk, path)
    m = load_motion(path)
    assert m.num_frames == walk.num_frames and m.fps == pytest.approx(walk.fps, rel=1e-6)
    np.testing.assert_allclose(m.body_pos, walk.body_pos, atol=POSE_TOL)


def test_bvh_bone_directions_follow_the_source(bvh_file):
    m = load_motion(bvh_file)
    src, data, frame_time = bvh_format._parse(bvh_file)
    assert m.fps == pytest.approx(1.0 / frame_time) and m.num_frames == len(data)
    glob, root = bvh_format._global_rotations(src, data)
    t = len(data)
    pos = np.zeros((t, len(src.names), 3))
    for j, p in enumerate(src.parents):
        pos[:, j] = root if p < 0 else pos[:, p] + quat.rotate(glob[:, p], np.broadcast_to(src.offsets[j], (t, 3)))
    c = np.broadcast_to(Z_UP_FROM_Y_UP_FACING_Z, (t, 4))
    skel = m.skeleton
    for body, a, b in [
        ("right_upper_arm", "RightArm", "RightForeArm"),
        ("left_upper_arm", "LeftArm", "LeftForeArm"),
        ("right_thigh", "RightUpLeg", "RightLeg"),
        ("left_thigh", "LeftUpLeg", "LeftLeg"),
    ]:
        want = quat.rotate(c, pos[:, src.index(b)] - pos[:, src.index(a)])
        child = int(np.flatnonzero(skel.parents == skel.body_index(body))[0])
        got = m.body_pos[:, child] - m.body_pos[:, skel.body_index(body)]
        cos = np.sum(want * got, 1) / np.linalg.norm(want, axis=1) / np.linalg.norm(got, axis=1)
        assert cos.min() > 0.999, body
    # metres: the pelvis stands about 1 m high
    assert 0.7 < np.median(m.root_pos[:, 2]) < 1.2


def test_truncated_bvh(bvh_file, tmp_path):
    text = bvh_file.read_text()
    cut = tmp_path / "cut.bvh"
    cut.write_text(text[: len(text) // 2])
    with pytest.raises(MotionError, match=r"cut.bvh: frame \d+: file ends early"):
        load_motion(cut)
    (tmp_path / "nohier.bvh").write_text("MOTION\nFrames: 1\n")
    with pytest.raises(MotionError, match="not a BVH file"):
        load_motion(tmp_path / "nohier.bvh")
    # cut right after the header (a download that stopped there): no values at all
    header_end = text.index("Frame Time:")
    header_end = text.index("\n", header_end) + 1
    for rest in ("", "\n\n", "\r\n"):
        cut.write_text(text[:header_end] + rest)
        with pytest.raises(MotionError, match=r"cut.bvh: frame 0: file ends early"):
            load_motion(cut)


def test_bvh_values_must_be_numbers_up_to_the_last_announced_one(bvh_file, tmp_path):
    """Text stuck to the last announced value is refused like any other (the values after the
    announced frames are not parsed, but the one right after is tried); a joint name holding a
    UTF-8 character whose bytes latin-1 calls whitespace (à: C3 A0) is a name, not a break."""
    text = bvh_file.read_text().rstrip()
    bad = tmp_path / "stuck.bvh"
    bad.write_text(text + "x\n")
    with pytest.raises(MotionError, match=r"stuck.bvh: non-numeric channel values in MOTION"):
        load_motion(bad)
    bad.write_text(text + "\n1 2 3\n")  # more values than announced: ignored
    assert load_motion(bad).num_frames == load_motion(bvh_file).num_frames
    named = tmp_path / "named.bvh"
    named.write_bytes(bvh_file.read_bytes().replace(b"JOINT Head", "JOINT HeadàMOTION".encode(), 1))
    with pytest.raises(MotionError, match=r"CMU joints \['Head'\] are missing"):
        load_motion(named)  # read to the end of its HIERARCHY: only the renamed joint is missing


def test_amass_layout_round_trip(walk, tmp_path):
    path = tmp_path / "walk_poses.npz"
    write_amass_like(walk, path, walk.fps)
    m = load_motion(path)
    assert m.num_frames == walk.num_frames and m.fps == pytest.approx(walk.fps)
    np.testing.assert_allclose(m.body_pos, walk.body_pos, atol=2e-3)


def test_amass_babel_segments(walk, tmp_path):
    path = tmp_path / "take.npz"
    write_amass_like(walk, path, 30.0)
    labels = tmp_path / "babel.json"
    labels.write_text(
        json.dumps(
            {
                "take": [
                    {"start_t": 0.0, "end_t": 0.6, "act_cat": ["walk"]},
                    {"start_t": 0.6, "end_t": 1.2, "act_cat": ["wave"]},
                ]
            }
        )
    )
    segs = amass.load_amass_segments(path, labels, {"walk", "run"})
    assert len(segs) == 1 and segs[0].label == "walk" and segs[0].num_frames == 19


def test_amass_missing_field(tmp_path):
    np.savez(tmp_path / "x.npz", poses=np.zeros((3, 156)))
    with pytest.raises(MotionError, match="x.npz: field 'trans' is missing"):
        load_motion(tmp_path / "x.npz")
