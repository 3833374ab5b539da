"""Window embeddings, FID and MultiModality: closed forms, invariances, and real motion capture."""

import math

import numpy as np
import pytest
import torch

from racon_warp.character import load_skeleton
from racon_warp.evaluation import (
    WINDOW_FEATURE_NAMES,
    DatabaseSet,
    DistanceConfig,
    EvalConfig,
    RealReference,
    Standardiser,
    WindowConfig,
    embedding,
    fid,
    fid_floor,
    frechet_distance,
    motion_windows,
    multimodality,
    trajectory_windows,
    window_embedding,
)
from racon_warp.evaluation.embedding import database_windows, motion_segments
from racon_warp.motion import load_motion
from racon_warp.motion.database import MotionDatabase
from racon_warp.quat import from_yaw, mul, rotate

from ..conftest import DEVICES, motion_file
from ..evaluation.test_eval_metrics import make_trajectory

LOCOMOTION_FILES = (
    "deepmimic/humanoid3d_walk.txt", "deepmimic/humanoid3d_run.txt", "deepmimic/long/humanoid3d_long_walk1.txt",
    "pybullet_walker/turn_left0.txt", "pybullet_walker/turn_right0.txt",
)  # fmt: skip


@pytest.fixture(scope="module")
def locomotion():
    return MotionDatabase.build(
        "locomotion", [load_motion(motion_file(f)).resampled(30).ground_aligned() for f in LOCOMOTION_FILES]
    )


def feature(name):
    return WINDOW_FEATURE_NAMES.index(name)


def test_a_straight_walk_and_a_turn_have_the_hand_computed_embedding():
    w, fps, v, h = 30, 30.0, 1.2, 0.9
    t = np.arange(w) / fps
    heading = np.full(w, 0.7)  # facing 0.7 rad, moving along the heading
    pos = np.stack([v * t * np.cos(0.7), v * t * np.sin(0.7), np.full(w, h)], -1)
    hand = pos + rotate(from_yaw(heading), np.array([0.1, -0.2, 0.3]))  # fixed offset in the heading frame
    keys = np.repeat(hand[:, None], 5, axis=1)
    f = lambda x: torch.tensor(np.array(x), dtype=torch.float32)[None]  # noqa: E731
    emb, speed = window_embedding(f(pos), f(from_yaw(heading)), f(keys), fps)
    e = emb[0].double()
    assert e[feature("mean_root_vel_fwd")] == pytest.approx(v, abs=1e-4)
    assert e[feature("mean_root_vel_lat")] == pytest.approx(0.0, abs=1e-4)
    assert e[feature("mean_root_height")] == pytest.approx(h, abs=1e-6)
    assert e[feature("mean_right_hand_x")] == pytest.approx(0.1, abs=1e-5)
    assert e[feature("mean_right_hand_y")] == pytest.approx(-0.2, abs=1e-5)
    assert e[feature("std_root_vel_fwd")] == pytest.approx(0.0, abs=1e-4)
    assert e[feature("mean_speed_head")] == pytest.approx(0.0, abs=1e-3)
    assert float(speed[0]) == pytest.approx(v, abs=1e-4)
    # turning on the spot at 1 rad/s (crossing +-pi): yaw rate 1, hands sweep at radius |(0.1, -0.2)|
    heading = np.remainder(3.0 + t + math.pi, 2 * math.pi) - math.pi
    pos = np.broadcast_to([0.0, 0.0, h], (w, 3))
    hand = pos + rotate(from_yaw(heading), np.array([0.1, -0.2, 0.3]))
    emb, _ = window_embedding(f(pos), f(from_yaw(heading)), f(np.repeat(hand[:, None], 5, axis=1)), fps)
    assert float(emb[0, feature("mean_yaw_rate")]) == pytest.approx(1.0, abs=1e-3)
    assert float(emb[0, feature("mean_speed_right_hand")]) == pytest.approx(0.0, abs=1e-3)  # still in the heading frame


def test_embedding_ignores_where_the_motion_is_and_which_way_it_faces(locomotion):
    db = locomotion
    ids = load_skeleton().key_body_ids
    seg = motion_segments(db.frame_motion)
    base = motion_windows(db.root_pos, db.root_rot, db.body_pos[:, ids], seg)
    turn = from_yaw(np.array(2.1))
    moved = lambda p: rotate(turn, p) + np.array([5.0, -3.0, 0.0])  # noqa: E731
    other = motion_windows(
        moved(db.root_pos), mul(np.broadcast_to(turn, db.root_rot.shape), db.root_rot), moved(db.body_pos[:, ids]), seg
    )
    np.testing.assert_allclose(other.embedding.numpy(), base.embedding.numpy(), atol=2e-3)


def test_frechet_distance_matches_the_closed_form_for_diagonal_gaussians():
    rng = np.random.default_rng(0)
    d = 6
    mu_a, mu_b = rng.normal(size=d), rng.normal(size=d)
    sd_a, sd_b = rng.uniform(0.2, 2.0, d), rng.uniform(0.2, 2.0, d)
    expected = np.sum((mu_a - mu_b) ** 2) + np.sum((sd_a - sd_b) ** 2)
    q, _ = np.linalg.qr(rng.normal(size=(d, d)))  # the same rotation of both: FID is unchanged
    t = lambda x: torch.as_tensor(x, dtype=torch.float64)  # noqa: E731
    got = frechet_distance(t(q @ mu_a), t(q @ np.diag(sd_a**2) @ q.T), t(q @ mu_b), t(q @ np.diag(sd_b**2) @ q.T))
    assert float(got) == pytest.approx(expected, rel=1e-9)
    same = frechet_distance(t(mu_a), t(np.diag(sd_a**2)), t(mu_a), t(np.diag(sd_a**2)))
    assert float(same) == pytest.approx(0.0, abs=1e-9)


def numpy_frechet(a: np.ndarray, b: np.ndarray) -> float:
    """Fréchet distance of Gaussians fitted to samples a (n, D), b (m, D), covariances over n."""
    ma, mb = a.mean(0), b.mean(0)
    ca, cb = np.cov(a.T, bias=True), np.cov(b.T, bias=True)

    def sqrtm(c):
        evals, evecs = np.linalg.eigh(c)
        return (evecs * np.sqrt(np.clip(evals, 0, None))) @ evecs.T

    root_a = sqrtm(ca)
    return float(np.sum((ma - mb) ** 2) + np.trace(ca) + np.trace(cb) - 2 * np.trace(sqrtm(root_a @ cb @ root_a)))


def test_fid_in_a_given_space_matches_numpy():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(30, 5)), rng.normal(0.5, 2.0, size=(40, 5))
    scale = rng.uniform(0.5, 3.0, 5)
    space = Standardiser(mean=torch.zeros(5, dtype=torch.float64), std=torch.as_tensor(scale))
    got = fid(torch.as_tensor(a), torch.as_tensor(b), standardiser=space)
    assert float(got) == pytest.approx(numpy_frechet(a / scale, b / scale), rel=1e-9)
    own = fid(torch.as_tensor(a), torch.as_tensor(b))  # default: b's own space
    assert float(own) == pytest.approx(numpy_frechet((a - b.mean(0)) / b.std(0), (b - b.mean(0)) / b.std(0)), rel=1e-9)


def test_fid_floor_is_the_fid_of_stratified_bootstrap_resamples():
    """Each draw resamples every stratum with replacement to its own size; the FID of the drawn
    samples (materialised here, weights there) against the whole set, in the whole set's space."""
    rng = np.random.default_rng(2)
    x = np.concatenate([rng.normal(size=(25, 4)), rng.normal(3.0, 0.5, size=(15, 4))])
    strata = np.repeat([0, 1], [25, 15])
    config = DistanceConfig(floor_draws=6)
    got = fid_floor(torch.as_tensor(x), strata=torch.as_tensor(strata), seed=7, config=config).numpy()
    generator = torch.Generator().manual_seed(7)  # the documented draws: one torch.randint per stratum, in order
    picks = [
        np.flatnonzero(strata == s)[
            torch.randint(
                int((strata == s).sum()), (config.floor_draws, int((strata == s).sum())), generator=generator
            ).numpy()
        ]
        for s in (0, 1)
    ]
    z = (x - x.mean(0)) / x.std(0)
    expected = [numpy_frechet(z[np.concatenate([p[k] for p in picks])], z) for k in range(config.floor_draws)]
    np.testing.assert_allclose(got, expected, rtol=1e-9)
    assert (got > 0).all() and len(set(got.round(9))) == config.floor_draws  # distinct draws, all above 0


def test_fid_of_real_halves_is_at_least_10x_below_fid_of_time_shuffled_frames(locomotion):
    """The acceptance test: the embedding must see motion, not just poses."""
    db = locomotion
    reference = RealReference(DatabaseSet(sources=("locomotion",), databases=(db,)), np.ones(1), EvalConfig())
    real_split = reference.real_motion_row()["locomotion"]["fid_held_out"]
    rng = np.random.default_rng(0)
    seg = motion_segments(db.frame_motion)
    perm = np.concatenate(
        [first + rng.permutation(end - first) for first, end in seg]
    )  # frames shuffled within each motion
    ids = load_skeleton().key_body_ids
    shuffled = motion_windows(db.root_pos[perm], db.root_rot[perm], db.body_pos[perm][:, ids], seg)
    real = database_windows(db)
    shuffled_fid = float(fid(shuffled.embedding, real.embedding))
    assert math.isfinite(real_split) and real_split > 0
    assert shuffled_fid >= 10 * real_split, (real_split, shuffled_fid)


def test_real_halves_are_disjoint_blocks():
    seg = np.array([[0, 200], [200, 250]])  # 200 frames: blocks of 60; 50 frames: too short to split
    frames = np.zeros((250, 3))
    rot = np.tile([0.0, 0.0, 0.0, 1.0], (250, 1))
    w = motion_windows(frames, rot, np.zeros((250, 5, 3)), seg, WindowConfig(window_frames=30, real_stride_frames=1))
    starts = np.concatenate([np.arange(0, 171), 200 + np.arange(0, 21)])
    assert w.count == len(starts)
    half = w.group.numpy()
    for h in (0, 1):
        covered = {f for s in starts[half == h] for f in range(s, s + 30)}
        other = {f for s in starts[half == 1 - h] for f in range(s, s + 30)}
        assert not covered & other
    assert (half[starts >= 200] == -1).all()  # a 50-frame motion cannot hold two 30-frame blocks
    assert set(starts[half == 0] // 60) == {0, 2} and set(starts[half == 1] // 60) == {1}


@pytest.mark.parametrize("device", DEVICES)
def test_rollout_windows_stop_at_the_first_episode(device, monkeypatch):
    t = 100
    angle, speed = np.zeros((t, 2)), np.ones((t, 2))
    v = np.zeros((t, 2, 3))
    v[..., 0] = 1.0
    traj = make_trajectory(angle, speed, v, falls=[(49, 0)], device=device)
    w = trajectory_windows(traj, WindowConfig(window_frames=30, stride_frames=5))
    assert w.embedding.device.type == torch.device(device).type
    assert (w.group == 0).sum() == 5  # starts 0, 5, ..., 20 end by step 50
    assert (w.group == 1).sum() == 15  # starts 0, 5, ..., 70
    assert torch.allclose(w.speed, torch.ones_like(w.speed), atol=1e-4)
    monkeypatch.setattr(embedding, "WINDOW_CHUNK", 3)  # embedded in batches: the same windows
    chunked = trajectory_windows(traj, WindowConfig(window_frames=30, stride_frames=5))
    assert torch.equal(chunked.group, w.group) and torch.allclose(chunked.embedding, w.embedding)


def test_multimodality_compares_windows_of_the_same_speed_only():
    # bin [0, 0.5): two windows 3 apart; bin [1.0, 1.5): three windows on a line at 0, 1, 2; far apart bins
    emb = torch.zeros(5, 2, dtype=torch.float64)
    emb[0, 0], emb[1, 0] = 100.0, 103.0
    emb[2:, 1] = torch.tensor([0.0, 1.0, 2.0])
    speed = torch.tensor([0.1, 0.2, 1.1, 1.2, 1.3])
    unit = Standardiser(mean=torch.zeros(2, dtype=torch.float64), std=torch.ones(2, dtype=torch.float64))
    got = float(multimodality(emb, speed, unit))
    pair_means = {2: 3.0, 3: (1 + 2 + 1) / 3}  # mean over pairs within each bin
    assert got == pytest.approx((2 * pair_means[2] + 3 * pair_means[3]) / 5)
