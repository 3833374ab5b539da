import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from racon_warp.motion import MotionError, load_motion
from racon_warp.motion.database import MotionDatabase
from racon_warp.motion.features import FEATURE_DIM, retrieval_features
from racon_warp.motion.registry import build_database, resolve_database

from .conftest import motion_file


def test_locomotion_database_from_the_shared_clips(motions_dir, tmp_path):
    out = tmp_path / "loco.npz"
    r = subprocess.run([sys.executable, "-m", "racon_warp.cli", "db", "build", "locomotion", "--from", str(motions_dir), "--out", str(out), "--quiet"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    info = subprocess.run([sys.executable, "-m", "racon_warp.cli", "db", "info", str(out), "--json"], capture_output=True, text=True, timeout=600)
    summary = json.loads(info.stdout)
    assert summary["clips"] >= 4000 and summary["key_dim"] == FEATURE_DIM
    assert "run" in summary["labels"] and "long_walk1" in summary["labels"]
    assert "zombie_walk" not in summary["labels"] and "cartwheel" not in summary["labels"]
    db = MotionDatabase.load(out)
    db.save(tmp_path / "again.npz")
    again = MotionDatabase.load(tmp_path / "again.npz")
    for name in ("keys", "clip_start", "root_pos", "root_rot", "dofs", "body_pos", "frame_motion"):
        assert np.array_equal(getattr(db, name), getattr(again, name)), name
        assert getattr(db, name).dtype == getattr(again, name).dtype
    assert db.summary() == again.summary()


def test_keys_equal_the_runtime_feature_function():
    walk = load_motion(motion_file("deepmimic/humanoid3d_walk.txt")).resampled(30).ground_aligned()
    db = MotionDatabase.build("walk", [walk], stride=2)
    k = 3
    s = db.clip_start[k]
    key_ids = walk.skeleton.key_body_ids
    t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float64))[None]  # noqa: E731
    q = retrieval_features(t(walk.root_pos[s]), t(walk.root_rot[s]), t(walk.root_lin_vel[s]), t(walk.root_ang_vel[s]), t(walk.body_pos[s][key_ids]), t(walk.root_lin_vel[s : s + 15].mean(0)))
    np.testing.assert_allclose(db.keys[k], q[0].numpy(), atol=1e-5)
    assert db.num_clips == len(range(0, walk.num_frames - 15, 2))


def test_bad_database_files(tmp_path):
    walk = load_motion(motion_file("deepmimic/humanoid3d_walk.txt"))
    db = MotionDatabase.build("walk", [walk])
    path = db.save(tmp_path / "walk.npz")
    z = dict(np.load(path))
    z["schema_version"] = np.array(99)
    np.savez(tmp_path / "old.npz", **z)
    with pytest.raises(MotionError, match="schema version 99"):
        MotionDatabase.load(tmp_path / "old.npz")
    z = dict(np.load(path))
    z["skeleton"] = np.array("0123456789abcdef")
    np.savez(tmp_path / "other.npz", **z)
    with pytest.raises(MotionError, match="another skeleton"):
        MotionDatabase.load(tmp_path / "other.npz")
    with pytest.raises(KeyError, match="unknown database 'dragons'"):
        resolve_database("dragons")


def test_failed_build_leaves_no_file(tmp_path):
    bad = tmp_path / "broken.txt"
    bad.write_text('{"Frames": [[0.03, 1, 2]]}')
    out = tmp_path / "db.npz"
    r = subprocess.run([sys.executable, "-m", "racon_warp.cli", "db", "build", "mine", "--from", str(bad), "--out", str(out), "--quiet"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 2 and "broken.txt: frame 0: expected 44 numbers" in r.stderr
    assert list(tmp_path.iterdir()) == [bad]


def test_zombie_plugin_needs_user_files():
    with pytest.raises(ValueError, match="no public default source"):
        build_database("zombie")
    db = build_database("zombie", [motion_file("deepmimic/humanoid3d_zombie_walk.txt")])
    assert set(db.clip_labels) == {"zombie_walk"}
