"""Motion loading, derived quantities and transforms on the repository's real motion capture."""

import numpy as np
import pytest

from racon_warp import quat
from racon_warp.motion import MotionError, load_motion
from racon_warp.motion.formats import read_text
from racon_warp.motion.motion import mirror_body_permutation

from ..conftest import extra_motion_file, motion_file
from ..motion_writers import write_amp_npy


def loaded(rel):
    return load_motion(motion_file(rel)).resampled(30.0).ground_aligned()


def test_walk_feet_touch_the_ground_every_step():
    m = loaded("deepmimic/humanoid3d_walk.txt")
    feet = m.foot_heights()
    assert feet.min() > -0.02
    # every 0.4 s window (shorter than one step) has a foot within 3 cm of the ground
    w = 12
    for s in range(0, m.num_frames - w, w):
        assert feet[s : s + w].min() < 0.03


def test_run_speed():
    m = loaded("deepmimic/humanoid3d_run.txt")
    speed = np.linalg.norm(m.root_lin_vel[:, :2], axis=1).mean()
    assert 2.5 < speed < 4.5


def hands_ahead(m):
    skel = m.skeleton
    hands = m.body_pos[:, skel.body_indices(["right_hand", "left_hand"])].mean(axis=1) - m.body_pos[:, 0]
    heading = quat.yaw(m.root_rot)
    return np.mean(hands[:, 0] * np.cos(heading) + hands[:, 1] * np.sin(heading))


def test_zombie_hands_are_ahead_of_the_pelvis():
    assert hands_ahead(loaded("deepmimic/humanoid3d_zombie_walk.txt")) > 0.3
    assert hands_ahead(loaded("deepmimic/humanoid3d_walk.txt")) < 0.15


@pytest.fixture(scope="module")
def amp_walk(tmp_path_factory):
    """The IsaacGymEnvs AMP walk when it is beside the checkout, else the DeepMimic walk written
    in the AMP layout (global rotations, so the loader's local-rotation path is exercised too)."""
    real = extra_motion_file("amp_npy/amp_humanoid_walk.npy")
    if real is not None:
        return real
    path = tmp_path_factory.mktemp("amp") / "amp_humanoid_walk.npy"
    write_amp_npy(load_motion(motion_file("deepmimic/humanoid3d_walk.txt")), path, is_local=False)
    return path


def test_amp_and_deepmimic_walks_have_the_same_body_lengths(amp_walk):
    def lengths(m):
        skel = m.skeleton
        d = m.body_pos[:, 1:] - m.body_pos[:, skel.parents[1:]]
        return np.linalg.norm(d, axis=-1).mean(axis=0)

    a = load_motion(amp_walk).resampled(30.0).ground_aligned()
    b = loaded("deepmimic/humanoid3d_walk.txt")
    np.testing.assert_allclose(lengths(a), lengths(b), atol=0.01)


@pytest.mark.parametrize("is_local", [True, False])
def test_amp_layout_round_trip(tmp_path, is_local):
    walk = load_motion(motion_file("deepmimic/humanoid3d_walk.txt"))
    path = tmp_path / "walk.npy"
    write_amp_npy(walk, path, is_local=is_local)
    m = load_motion(path)
    assert m.num_frames == walk.num_frames and m.fps == walk.fps and m.label == "walk"
    np.testing.assert_allclose(m.body_pos, walk.body_pos, atol=1e-5)


def test_resampling_keeps_duration_and_poses():
    m = load_motion(motion_file("deepmimic/long/humanoid3d_long_walk3.txt"))  # 120 fps
    r = m.resampled(30.0)
    assert r.fps == 30.0 and r.duration == pytest.approx(m.duration, abs=1 / 30)
    # the file stores dt = 0.008333 s, so 30 fps samples fall slightly off its frames
    np.testing.assert_allclose(r.body_pos, m.body_pos[::4][: r.num_frames], atol=5e-3)


def test_mirror_reflects_body_positions():
    m = loaded("deepmimic/humanoid3d_walk.txt")
    mm = m.mirrored()
    perm = mirror_body_permutation(m.skeleton)
    np.testing.assert_allclose(mm.body_pos[:, perm], m.body_pos * np.array([1, -1, 1]), atol=1e-5)


def test_velocities_match_positions():
    m = loaded("deepmimic/humanoid3d_run.txt")
    disp = m.root_pos[-1] - m.root_pos[0]
    np.testing.assert_allclose(np.trapezoid(m.root_lin_vel, dx=m.dt, axis=0), disp, atol=0.02)


def corrupt(tmp_path, rel, edit):
    import json

    data = json.loads(read_text(motion_file(rel)))
    edit(data)
    out = tmp_path / "bad.txt"
    out.write_text(json.dumps(data))
    return out


def test_malformed_deepmimic_names_file_frame_field(tmp_path):
    trunc = tmp_path / "trunc.txt"
    trunc.write_text(read_text(motion_file("deepmimic/humanoid3d_walk.txt"))[:5000])
    with pytest.raises(MotionError, match="trunc.txt: not valid DeepMimic JSON"):
        load_motion(trunc)

    def short_frame(d):
        d["Frames"][7] = d["Frames"][7][:40]

    with pytest.raises(MotionError, match="bad.txt: frame 7: expected 44 numbers, got 40"):
        load_motion(corrupt(tmp_path, "deepmimic/humanoid3d_walk.txt", short_frame))

    def nan(d):
        d["Frames"][3][1] = float("nan")

    with pytest.raises(MotionError, match="bad.txt: frame 3: root_pos is not finite"):
        load_motion(corrupt(tmp_path, "deepmimic/humanoid3d_walk.txt", nan))

    def teleport(d):
        d["Frames"][10][1] += 5.0

    with pytest.raises(MotionError, match="bad.txt: frame 10: root moves .* teleport"):
        load_motion(corrupt(tmp_path, "deepmimic/humanoid3d_walk.txt", teleport))

    def knee(d):
        d["Frames"][5][20] = 2.5  # right knee angle [rad], bends forwards

    with pytest.raises(MotionError, match="bad.txt: frame 5: joint right_knee"):
        load_motion(corrupt(tmp_path, "deepmimic/humanoid3d_walk.txt", knee))


def test_wrong_skeleton_npy(amp_walk, tmp_path):
    d = np.load(amp_walk, allow_pickle=True).item()
    d["skeleton_tree"]["node_names"] = list(reversed(d["skeleton_tree"]["node_names"]))
    out = tmp_path / "other.npy"
    np.save(out, d, allow_pickle=True)
    with pytest.raises(MotionError, match="other.npy: wrong skeleton"):
        load_motion(out)


def test_gzip_clip_equals_its_original(tmp_path):
    """The repository stores clips as gzipped originals; reading one equals reading it unpacked,
    and a damaged archive is reported as such."""
    import gzip

    gz = motion_file("deepmimic/humanoid3d_run.txt")
    plain = tmp_path / "humanoid3d_run.txt"
    plain.write_bytes(gzip.decompress(gz.read_bytes()))
    a, b = load_motion(gz), load_motion(plain)
    assert a.label == b.label == "run"
    np.testing.assert_array_equal(a.dofs, b.dofs)
    np.testing.assert_array_equal(a.root_pos, b.root_pos)
    cut = tmp_path / "cut.txt.gz"
    cut.write_bytes(gz.read_bytes()[:200])
    with pytest.raises(MotionError, match="cut.txt.gz: not a valid gzip file"):
        load_motion(cut)
    (tmp_path / "walk.bvh.gz").write_bytes(gzip.compress(b"HIERARCHY"))
    with pytest.raises(MotionError, match="compressed bvh files are not read"):
        load_motion(tmp_path / "walk.bvh.gz")
