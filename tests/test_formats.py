"""BVH and AMASS loaders. No AMASS data exists here: the AMASS test writes a small file in the
AMASS SMPL-H layout from the real DeepMimic walk and checks that loading it gives the walk back."""

import json

import numpy as np
import pytest

from racon_warp import quat
from racon_warp.motion import MotionError, load_motion
from racon_warp.motion.formats import amass
from racon_warp.motion.formats import bvh as bvh_format
from racon_warp.motion.retarget import Z_UP_FROM_Y_UP_FACING_Z, align, rest_bone_directions

from .conftest import motion_file


def test_bvh_bone_directions_follow_the_source():
    path = motion_file("bvh_cmu/01_01.bvh")
    m = load_motion(path)
    assert m.fps == pytest.approx(120.0, rel=1e-3) and m.num_frames == 2752
    src, data, _ = bvh_format._parse(path)
    glob, root = bvh_format._global_rotations(src, data)
    t = len(data)
    pos = np.zeros((t, len(src.names), 3))
    for j, p in enumerate(src.parents):
        pos[:, j] = root if p < 0 else pos[:, p] + quat.rotate(glob[:, p], np.broadcast_to(src.offsets[j], (t, 3)))
    c = np.broadcast_to(Z_UP_FROM_Y_UP_FACING_Z, (t, 4))
    skel = m.skeleton
    for body, a, b in [("right_upper_arm", "RightArm", "RightForeArm"), ("left_upper_arm", "LeftArm", "LeftForeArm"), ("right_thigh", "RightUpLeg", "RightLeg"), ("left_thigh", "LeftUpLeg", "LeftLeg")]:
        want = quat.rotate(c, pos[:, src.index(b)] - pos[:, src.index(a)])
        child = int(np.flatnonzero(skel.parents == skel.body_index(body))[0])
        got = m.body_pos[:, child] - m.body_pos[:, skel.body_index(body)]
        cos = np.sum(want * got, 1) / np.linalg.norm(want, axis=1) / np.linalg.norm(got, axis=1)
        assert cos.min() > 0.999, body
    # metres: the subject's hips move a few metres, the pelvis stands about 1 m high
    assert 0.7 < np.median(m.root_pos[:, 2]) < 1.2


def test_truncated_bvh(tmp_path):
    text = motion_file("bvh_cmu/01_01.bvh").read_text()
    cut = tmp_path / "cut.bvh"
    cut.write_text(text[: len(text) // 2])
    with pytest.raises(MotionError, match=r"cut.bvh: frame \d+: file ends early"):
        load_motion(cut)
    (tmp_path / "nohier.bvh").write_text("MOTION\nFrames: 1\n")
    with pytest.raises(MotionError, match="not a BVH file"):
        load_motion(tmp_path / "nohier.bvh")


def write_amass_like(motion, path, fps):
    """Invert the SMPL transfer: SMPL globals G_j = ours_b * A_b^-1 * C for mapped joints."""
    skel = motion.skeleton
    t = motion.num_frames
    c = Z_UP_FROM_Y_UP_FACING_Z
    ours = rest_bone_directions(skel)
    glob = np.zeros((t, len(amass.SMPL_BODY_JOINTS), 4))
    glob[..., 3] = 1.0
    body_glob = motion.body_rot
    for b, name in enumerate(skel.body_names):
        a = np.array([0.0, 0, 0, 1])
        if name in amass.SMPL_REST_DIRS:
            a = align(ours[b], quat.rotate(c, np.array(amass.SMPL_REST_DIRS[name])))
        g = quat.mul(quat.mul(body_glob[:, b], np.broadcast_to(quat.conj(a), (t, 4))), np.broadcast_to(c, (t, 4)))
        glob[:, amass.SMPL_MAP[name]] = g
    # unmapped joints (spine1/2, neck, collars) carry their parent's rotation (identity local)
    for j, p in enumerate(amass.SMPL_PARENTS):
        if j not in amass.SMPL_MAP.values() and p >= 0:
            glob[:, j] = glob[:, p]
    local = np.zeros_like(glob)
    for j, p in enumerate(amass.SMPL_PARENTS):
        local[:, j] = glob[:, j] if p < 0 else quat.mul(quat.conj(glob[:, p]), glob[:, j])
    poses = np.zeros((t, 156))
    poses[:, :66] = quat.to_rotvec(local).reshape(t, -1)
    trans = motion.root_pos - quat.rotate(glob[:, 0], np.broadcast_to(amass.SMPL_PELVIS_OFFSET, (t, 3)))
    np.savez(path, poses=poses, trans=trans, mocap_framerate=np.array(fps), betas=np.zeros(16), gender="neutral")


def test_amass_layout_round_trip(tmp_path):
    walk = load_motion(motion_file("deepmimic/humanoid3d_walk.txt"))
    path = tmp_path / "walk_poses.npz"
    write_amass_like(walk, path, walk.fps)
    m = load_motion(path)
    assert m.num_frames == walk.num_frames and m.fps == pytest.approx(walk.fps)
    np.testing.assert_allclose(m.body_pos, walk.body_pos, atol=2e-3)


def test_amass_babel_segments(tmp_path):
    walk = load_motion(motion_file("deepmimic/humanoid3d_walk.txt"))
    path = tmp_path / "take.npz"
    write_amass_like(walk, path, 30.0)
    labels = tmp_path / "babel.json"
    labels.write_text(json.dumps({"take": [{"start_t": 0.0, "end_t": 0.6, "act_cat": ["walk"]}, {"start_t": 0.6, "end_t": 1.2, "act_cat": ["wave"]}]}))
    segs = amass.load_amass_segments(path, labels, {"walk", "run"})
    assert len(segs) == 1 and segs[0].label == "walk" and segs[0].num_frames == 19


def test_amass_missing_field(tmp_path):
    np.savez(tmp_path / "x.npz", poses=np.zeros((3, 156)))
    with pytest.raises(MotionError, match="x.npz: field 'trans' is missing"):
        load_motion(tmp_path / "x.npz")
