import numpy as np
import pytest
import torch

from racon_warp import quat
from racon_warp.motion import load_motion
from racon_warp.motion.database import MotionDatabase
from racon_warp.retrieval import ReferenceClips, nearest_clip_numpy

from ..conftest import DEVICES, motion_file


@pytest.fixture(scope="module")
def databases():
    def db(name, files):
        return MotionDatabase.build(
            name, [load_motion(motion_file(f)).resampled(30).ground_aligned() for f in files], stride=2
        )

    return {
        "locomotion": db(
            "locomotion",
            ["deepmimic/humanoid3d_walk.txt", "deepmimic/humanoid3d_run.txt", "pybullet_walker/turn_left0.txt"],
        ),
        "cartwheel": db("cartwheel", ["deepmimic/humanoid3d_cartwheel.txt"]),
    }


def random_characters(n, rng):
    pos = torch.tensor(rng.uniform(-5, 5, size=(n, 3)), dtype=torch.float32)
    pos[:, 2] = 0.9
    yaw = rng.uniform(-np.pi, np.pi, size=n)
    rot = torch.tensor(quat.from_yaw(yaw), dtype=torch.float32)
    return pos, rot


@pytest.mark.parametrize("device", DEVICES)
def test_retrieval_matches_reference_and_stitches(databases, device):
    rng = np.random.default_rng(0)
    n = 32
    env = ReferenceClips(databases, n, device)
    db = databases["locomotion"]
    query = torch.tensor(
        db.keys[rng.integers(0, db.num_clips, n)] + rng.normal(0, 0.1, (n, db.key_dim)), dtype=torch.float32
    )
    weights = torch.tensor(rng.uniform(0.2, 2.0, (n, db.key_dim)), dtype=torch.float32)
    pos, rot = random_characters(n, rng)
    env.retrieve(query, weights, torch.ones(n, dtype=torch.int32), pos, rot)
    # the same argmin as the numpy reference over normalised keys of the env's database
    keys_n = (db.keys - env.key_mean) / env.key_std
    q_n = (query.numpy() - env.key_mean) / env.key_std
    ref, _ = nearest_clip_numpy(q_n, weights.numpy(), keys_n)
    np.testing.assert_array_equal(env.clip.cpu().numpy(), ref)
    # the first reference frame has the character's yaw and horizontal position
    r0 = env.ref_root_pos[0].cpu().numpy()
    np.testing.assert_allclose(r0[:, :2], pos[:, :2].numpy(), atol=1e-5)
    yaw_ref = quat.yaw(env.ref_root_rot[0].cpu().numpy().astype(np.float64))
    np.testing.assert_allclose(
        np.angle(np.exp(1j * (yaw_ref - quat.yaw(rot.numpy().astype(np.float64))))), 0, atol=1e-5
    )
    # the clip's height is kept
    starts = db.clip_start[ref]
    np.testing.assert_allclose(r0[:, 2], db.root_pos[starts, 2], atol=1e-6)


@pytest.mark.parametrize("device", DEVICES)
def test_stepping_reproduces_the_clip_relative_motion(databases, device):
    rng = np.random.default_rng(1)
    n = 8
    env = ReferenceClips(databases, n, device)
    db = databases["locomotion"]
    pos, rot = random_characters(n, rng)
    query = torch.tensor(db.keys[rng.integers(0, db.num_clips, n)], dtype=torch.float32)
    env.retrieve(query, torch.ones(n, db.key_dim), torch.ones(n, dtype=torch.int32), pos, rot)
    clips = env.clip.cpu().numpy().copy()
    track = [env.ref_body_pos[0].cpu().numpy().copy()]  # copies: on CPU the view shares memory
    for _ in range(db.clip_frames - 2):
        env.step()
        track.append(env.ref_body_pos[0].cpu().numpy().copy())
    assert (env.phase == db.clip_frames - 2).all()
    env.step()  # a consumed clip holds its last frames (s~(t+2) stays inside the clip)
    assert (env.phase == db.clip_frames - 2).all()
    np.testing.assert_array_equal(env.ref_body_pos[0].cpu().numpy(), track[-1])
    track = np.stack(track)  # (14, n, 15, 3)
    for e in range(n):
        f = db.clip_start[clips[e]]
        src = db.body_pos[f : f + db.clip_frames - 1]

        # compare motion relative to the clip's first-frame root, in each one's heading frame
        def rel(frames, root0, yaw0):
            d = frames - np.array([root0[0], root0[1], 0.0])
            return quat.rotate(np.broadcast_to(quat.from_yaw(-yaw0), d.shape[:-1] + (4,)), d)

        ours = rel(track[:, e], pos[e].numpy(), quat.yaw(rot[e].numpy().astype(np.float64)))
        theirs = rel(src, db.root_pos[f], quat.yaw(db.root_rot[f].astype(np.float64)))
        np.testing.assert_allclose(ours, theirs, atol=1e-4)


@pytest.mark.parametrize("device", DEVICES)
def test_switching_to_a_plugin_database(databases, tmp_path, device):
    zombie = MotionDatabase.build(
        "zombie", [load_motion(motion_file("deepmimic/humanoid3d_zombie_walk.txt")).resampled(30).ground_aligned()]
    )
    path = zombie.save(tmp_path / "zombie.npz")
    n = 16
    env = ReferenceClips(databases, n, device)
    rng = np.random.default_rng(2)
    loco = databases["locomotion"]
    pos, rot = random_characters(n, rng)
    weights = torch.ones(n, loco.key_dim)
    env.retrieve(torch.tensor(loco.keys[:n]), weights, torch.ones(n, dtype=torch.int32), pos, rot)
    zombie_index = env.database_index(str(path))  # a plug-in joins the table, known by its stem
    assert env.database_names[zombie_index] == "zombie"
    pending = torch.zeros(n, dtype=torch.long)
    pending[::2] = zombie_index
    env.set_pending_databases(pending)
    # before the next retrieval nothing changes
    assert not (env.database.cpu() == zombie_index).any()
    for _ in range(3):
        env.retrieve(
            torch.tensor(loco.keys[rng.integers(0, loco.num_clips, n)]),
            weights,
            torch.ones(n, dtype=torch.int32),
            pos,
            rot,
        )
        labels = env.clip_labels[env.clip.cpu().numpy()]
        dbs = env.clip_database[env.clip.cpu().numpy()]
        assert set(labels[::2]) == {"zombie_walk"} and (dbs[::2] == zombie_index).all()
        assert "zombie_walk" not in set(labels[1::2]) and (dbs[1::2] == 0).all()


def test_masked_retrieval_keeps_other_envs(databases):
    n = 6
    env = ReferenceClips(databases, n)
    db = databases["locomotion"]
    pos, rot = random_characters(n, np.random.default_rng(3))
    env.retrieve(torch.tensor(db.keys[:n]), torch.ones(n, db.key_dim), torch.ones(n, dtype=torch.int32), pos, rot)
    before = env.clip.clone()
    mask = torch.tensor([0, 1, 0, 1, 0, 0], dtype=torch.int32)
    env.retrieve(torch.tensor(db.keys[10 : 10 + n]), torch.ones(n, db.key_dim), mask, pos, rot)
    assert torch.equal(env.clip[mask == 0], before[mask == 0])


def test_policy_weights_are_clamped_not_trusted(databases):
    n = 4
    env = ReferenceClips(databases, n)
    db = databases["locomotion"]
    pos, rot = random_characters(n, np.random.default_rng(4))
    w = torch.full((n, db.key_dim), float("nan"))
    env.retrieve(torch.tensor(db.keys[:n]), w, torch.ones(n, dtype=torch.int32), pos, rot)
    assert (env.clip >= 0).all() and (env.clip < db.num_clips).all()
    with pytest.raises(ValueError, match=r"query must have shape \(4, 21\)"):
        env.retrieve(torch.zeros(4, 20), w, torch.ones(n, dtype=torch.int32), pos, rot)
    with pytest.raises(KeyError, match="not loaded"):
        env.database_index("dragons")
