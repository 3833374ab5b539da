"""Seeded command suites: each suite asks for what its name promises."""

import math

import numpy as np
import pytest
import torch

from racon_warp.evaluation import SuiteConfig, clip_speeds, make_schedule

from ..conftest import motion_file

INTERVAL = 14
STEPS = 900  # 30 s: many segments per character


def pools():
    """Two made-up databases' clip speeds: a walk around 1 m/s and a run around 3 m/s."""
    rng = np.random.default_rng(3)
    return [rng.normal(1.0, 0.2, 500).clip(0.0), rng.normal(3.0, 0.3, 200).clip(0.0)]


def schedule(suite, seed=0, n=40, **kw):
    return make_schedule(
        suite, num_steps=STEPS, speed_pools=pools(), env_database=np.arange(n) % 2, interval=INTERVAL, seed=seed, **kw
    )


def turns(s):
    """Turn angles [deg] at every command change, and the steps where they happen."""
    d = np.rad2deg(np.remainder(np.diff(s.angle, axis=0) + math.pi, 2 * math.pi) - math.pi)
    return d


def change_steps(s):
    return np.flatnonzero((np.diff(s.angle, axis=0) != 0).any(1) | (np.diff(s.speed, axis=0) != 0).any(1)) + 1


@pytest.mark.parametrize("suite", ["in-range", "turns", "speed-changes", "paper"])
def test_seeded_and_aligned_to_decisions(suite):
    a, b, c = schedule(suite), schedule(suite), schedule(suite, seed=1)
    assert np.array_equal(a.angle, b.angle) and np.array_equal(a.speed, b.speed)
    assert not (np.array_equal(a.angle, c.angle) and np.array_equal(a.speed, c.speed))
    steps = change_steps(a)
    assert len(steps) > 0 and (steps % INTERVAL == 0).all()
    assert (a.angle[0] == 0).all()  # every suite starts straight ahead
    first = np.flatnonzero((np.diff(a.angle[:, 0]) != 0) | (np.diff(a.speed[:, 0]) != 0)) + 1
    held = np.diff(np.concatenate([[0], first]))
    assert len(held) >= 5
    assert (held >= 4 * INTERVAL).all()  # 2-3 s holds: 4-6 decisions


def test_in_range_speeds_come_from_the_database_and_turns_stay_within_90_degrees():
    s = schedule("in-range")
    p = pools()
    for d in (0, 1):
        lo, hi = np.quantile(p[d], [0.05, 0.95])
        v = s.speed[:, d::2]
        assert v.min() >= lo - 1e-9 and v.max() <= hi + 1e-9
    t = np.abs(turns(s))
    assert t.max() <= 90 + 1e-9 and t.max() > 45  # turns happen, none sharper than 90 deg
    changes = (np.diff(s.angle, axis=0) != 0).sum() / (np.diff(s.speed, axis=0) != 0).sum()
    assert 0.3 < changes < 0.7  # about half the segments turn


def test_turns_reverse_by_135_to_180_degrees():
    s = schedule("turns")
    t = np.abs(turns(s))
    t = t[t > 0]
    assert len(t) > 40 and t.min() >= 135 - 1e-6 and t.max() <= 180 + 1e-6
    assert (np.ptp(s.speed, axis=0) == 0).all()  # one speed per character


def test_speed_changes_alternate_slow_and_fast_straight_ahead():
    s = schedule("speed-changes")
    assert (s.angle == 0).all()
    p = pools()
    for env in range(4):
        pool = p[env % 2]
        q25, q75 = np.quantile(pool, [0.25, 0.75])
        segments = s.speed[np.concatenate([[0], change_steps(s)]), env]
        segments = segments[np.concatenate([[True], np.diff(segments) != 0])]
        slow = segments <= q25 + 1e-9
        assert ((segments >= q75 - 1e-9) | slow).all()
        assert (slow[1:] != slow[:-1]).all()  # strictly alternating


def test_paper_suite_opens_with_the_1_8_1_switch_then_random_gamepad():
    s = schedule("paper")
    for env in range(s.num_envs):
        v = s.speed[:, env]
        firsts = v[np.concatenate([[0], np.flatnonzero(np.diff(v) != 0) + 1])]
        assert list(firsts[:3]) == [1.0, 8.0, 1.0]
    assert s.speed.max() > 6 and np.abs(turns(s)).max() > 135


def test_commands_are_unit_and_anchored_to_the_initial_heading():
    s = schedule("turns", n=2)
    direction, speed = s.commands(torch.tensor([0.0, math.pi / 2]))
    assert direction.shape == (STEPS, 2, 2) and speed.shape == (STEPS, 2)
    torch.testing.assert_close(direction.norm(dim=-1), torch.ones(STEPS, 2))
    torch.testing.assert_close(direction[0], torch.tensor([[1.0, 0.0], [0.0, 1.0]]), atol=1e-6, rtol=0)


def test_bad_suite_arguments():
    with pytest.raises(ValueError, match="unknown suite 'circles'"):
        schedule("circles")
    with pytest.raises(ValueError, match=r"SuiteConfig.hold_s must satisfy 0 < low <= high, got \(3.0, 2.0\)"):
        SuiteConfig(hold_s=(3.0, 2.0))
    with pytest.raises(ValueError, match="env_database indexes 2 speed pools"):
        make_schedule("in-range", num_steps=10, speed_pools=pools(), env_database=np.array([0, 2]), interval=INTERVAL)


def test_clip_speeds_of_a_real_walk():
    from racon_warp.motion import load_motion
    from racon_warp.motion.database import MotionDatabase

    db = MotionDatabase.build(
        "walk", [load_motion(motion_file("deepmimic/humanoid3d_walk.txt")).resampled(30).ground_aligned()]
    )
    v = clip_speeds(db)
    assert v.shape == (db.num_clips,)
    assert 0.8 < np.median(v) < 1.8  # DeepMimic's walk moves at about 1.3 m/s


def test_evaluation_configs_name_the_bad_field_and_value():
    from racon_warp.evaluation import DatabaseSet, DistanceConfig, EvalConfig, WindowConfig

    for make, message in [
        (
            lambda: EvalConfig(suite="zigzag"),
            "EvalConfig.suite must be one of in-range, turns, speed-changes, paper, got 'zigzag'",
        ),
        (lambda: EvalConfig(seconds=0.0), r"EvalConfig.seconds must be > 0, got 0.0"),
        (lambda: WindowConfig(window_frames=2), "WindowConfig.window_frames must be >= 3, got 2"),
        (lambda: DistanceConfig(speed_bin=-1.0), r"DistanceConfig.speed_bin must be > 0, got -1.0"),
        (
            lambda: DatabaseSet(sources=("a.npz", "b/a.npz"), databases=(None, None)),
            "database names must be distinct, got a, a",
        ),
    ]:
        with pytest.raises(ValueError, match=message):
            make()
