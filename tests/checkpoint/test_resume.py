"""Resume: random-generator state through checkpoints, and the split-vs-whole exactness check."""

from __future__ import annotations

import re

import pytest
import torch

from racon_warp.learning.checkpoint import (
    CheckpointError,
    load_checkpoint,
    restore_rng_state,
    rng_state,
    save_checkpoint,
)

from ..cli.test_user_errors import fake_checkpoint
from ..conftest import motion_file, resume_from, trainer_of

pytestmark = pytest.mark.slow  # builds worlds and trains, plays or evaluates through them


def test_rng_state_round_trips_through_a_checkpoint(tmp_path):
    env_gen = torch.Generator().manual_seed(3)
    torch.manual_seed(1)
    torch.rand(5), torch.rand(5, generator=env_gen)  # advance both
    path = save_checkpoint(fake_checkpoint(rng=rng_state({"env": env_gen})), tmp_path / "model_1.pt")
    expected = torch.rand(4), torch.rand(4, generator=env_gen)
    torch.manual_seed(99)
    fresh = torch.Generator().manual_seed(42)
    restore_rng_state(load_checkpoint(path)["rng"], {"env": fresh}, str(path))
    assert torch.equal(torch.rand(4), expected[0]) and torch.equal(torch.rand(4, generator=fresh), expected[1])
    with pytest.raises(CheckpointError, match="key 'rng.generators' lacks commands"):
        restore_rng_state(load_checkpoint(path)["rng"], {"env": fresh, "commands": torch.Generator()}, str(path))
    bad = fake_checkpoint(rng={"torch": torch.zeros(3), "cuda": [], "generators": {}})
    with pytest.raises(CheckpointError, match="key 'rng' must be"):
        save_checkpoint(bad, tmp_path / "model_2.pt")


def test_split_run_with_resume_equals_one_run(tmp_path):
    """Two iterations in one run and 1 + resume + 1 give bit-identical networks on CPU: the full
    checkpoint holds the environment's state, every generator and the discriminator's replay."""
    from racon_warp.learning.configs import get_config
    from racon_warp.motion import load_motion
    from racon_warp.motion.database import MotionDatabase
    from racon_warp.task.env import RaconEnv

    files = ("deepmimic/humanoid3d_walk.txt", "deepmimic/humanoid3d_run.txt")
    dbs = {
        "loco": MotionDatabase.build(
            "loco", [load_motion(motion_file(f)).resampled(30).ground_aligned() for f in files]
        )
    }
    cfg = get_config("racon").replace(steps_per_iteration=14)

    def runner(out, seed=0):
        torch.manual_seed(seed)
        return trainer_of(cfg, RaconEnv(cfg.env, dbs, 4, seed=0), tmp_path / out)

    def parameters(r):
        return [
            p.detach()
            for m in (r.controller.get_policy(), r.retriever.get_policy(), r.discriminator)
            for p in m.parameters()
        ]

    whole = runner("whole")
    whole.run_iteration(), whole.run_iteration()
    first = runner("first")
    first.run_iteration()
    path = first.checkpoints.save(tmp_path / "first" / "model_1.pt")
    second = runner("second", seed=5)  # a new process: its generators are anywhere
    resume_from(second, path)
    second.run_iteration()
    assert second.iteration == whole.iteration == 2
    for a, b in zip(parameters(whole), parameters(second), strict=True):
        assert torch.equal(a, b)


# -- what a checkpoint's environment state and replay may hold (issue 27, item 2) ---------------
@pytest.fixture(scope="module")
def resumable(tmp_path_factory):
    """A runner of 4 environments on one walk database, and its full checkpoint at iteration 0
    (no training: the state at construction is what any full checkpoint holds)."""
    from racon_warp.learning.configs import get_config
    from racon_warp.motion import load_motion
    from racon_warp.motion.database import MotionDatabase
    from racon_warp.motion.registry import resolve_databases
    from racon_warp.task.config import DatabaseConfig
    from racon_warp.task.env import RaconEnv

    tmp = tmp_path_factory.mktemp("resume")
    walk = load_motion(motion_file("deepmimic/humanoid3d_walk.txt")).resampled(30).ground_aligned()
    db = MotionDatabase.build("walk", [walk]).save(tmp / "walk.npz")
    cfg = get_config("racon").with_env(databases=DatabaseConfig(names=(str(db),)))
    runner = trainer_of(cfg, RaconEnv(cfg.env, resolve_databases(cfg.env.databases.names), 4, seed=0), tmp / "run")
    return runner, runner.checkpoints.save(tmp / "run" / "model_0.pt"), db


def edited(path, tmp_path, edit, name="bad.pt"):
    """The checkpoint at ``path`` with ``edit(ckpt)`` applied, written around save_checkpoint."""
    ckpt = torch.load(path, weights_only=True)
    edit(ckpt)
    out = tmp_path / name
    torch.save(ckpt, out)
    return out


def set_entry(*keys_and_value):
    *keys, index, value = keys_and_value

    def edit(ckpt):
        t = ckpt
        for k in keys:
            t = t[k]
        t[index] = value

    return edit


def state_copy(runner):
    env = runner.env.state_dict()
    return [
        t.clone()
        for part in ("world", "retrieval", "commands")
        for t in env[part].values()
        if isinstance(t, torch.Tensor)
    ]


@pytest.mark.parametrize(
    "edit, needle",
    [
        (
            set_entry("env", "retrieval", "env_clip", 2, 10**6),
            r"key 'env.retrieval.env_clip': environment 2 holds clip 1000000, outside its database 0 \(walk: clips 0 to \d+\)",
        ),
        (
            set_entry("env", "retrieval", "env_db", 1, 1),
            r"key 'env.retrieval.env_db': environment 1 holds database 1; this run has 1 \(walk\)",
        ),
        (
            set_entry("env", "retrieval", "pending_db", 0, -1),
            r"key 'env.retrieval.pending_db': environment 0 holds database -1",
        ),
        (
            set_entry("env", "retrieval", "env_phase", 3, 29),
            r"key 'env.retrieval.env_phase': environment 3 holds frame 29, outside its clip's 0 to \d+",
        ),
        (
            set_entry("env", "commands", "steps_since_change", 0, -5),
            r"key 'env.commands.steps_since_change': environment 0 holds -5, a count of steps must be >= 0",
        ),
        (set_entry("env", "episode_length", 1, -1), r"key 'env.episode_length': environment 1 holds -1"),
        (
            set_entry("env", "retrieval", "env_clip", torch.zeros(4)),
            r"key 'env.retrieval.env_clip' is torch.float32 of shape \(4,\); this run's is torch.int32 of shape \(4,\)",
        ),
        (
            set_entry("env", "world", "body_q", torch.zeros(3, 7)),
            r"key 'env.world.body_q' is torch.float32 of shape \(3, 7\); this run's is torch.float32 of shape \(60, 7\)",
        ),
        (set_entry("env", "commands", "held", torch.tensor(1)), r"key 'env.commands.held' must be True or False"),
        (
            set_entry("env", "episode_length", torch.zeros(8, dtype=torch.long)),
            r"key 'env' holds the state of 8 environments, this run has 4: resume with --num-envs 8, or from the compact checkpoint",
        ),
        (
            set_entry("rng", "generators", "env", torch.zeros(3, dtype=torch.uint8)),
            r"key 'rng.generators.env' holds 3 bytes, a generator state of this torch has \d+",
        ),
    ],
)
def test_environment_state_is_checked_against_the_run_before_anything_loads(resumable, tmp_path, edit, needle):
    runner, path, _ = resumable
    bad = edited(path, tmp_path, edit)
    before = state_copy(runner)
    with pytest.raises(CheckpointError, match=f"^{re.escape(str(bad))}: {needle}"):
        resume_from(runner, bad)
    assert all(torch.equal(a, b) for a, b in zip(before, state_copy(runner), strict=True))  # refused before any copy


def test_replay_must_be_finite_and_its_counters_inside_it(resumable, tmp_path):
    """NaN in the replay once resumed into NaN losses and endless rollbacks, and was written back."""
    _, path, _ = resumable
    for edit, needle in [
        (set_entry("replay", "data", (5, 7), float("nan")), "key 'replay.data' holds non-finite values"),
        (
            set_entry("replay", "size", 10**6),
            r"key 'replay.size' must be an int in \[0, 896\] for 896 rows, got 1000000",
        ),
        (set_entry("replay", "head", -1), r"key 'replay.head' must be an int in \[0, 895\]"),
        (set_entry("replay", "data", torch.zeros(3, 2, 2)), "key 'replay' must be"),
        (set_entry("commands_advanced", "yes"), "key 'commands_advanced' must be True or False, got str"),
    ]:
        bad = edited(path, tmp_path, edit)
        with pytest.raises(CheckpointError, match=f"^{re.escape(str(bad))}: {needle}"):
            load_checkpoint(bad)
        state = torch.load(bad, weights_only=True)
        with pytest.raises(CheckpointError, match="replay|commands_advanced"):
            save_checkpoint(state, tmp_path / "model_9.pt")  # nor is such a state ever written
    assert not (tmp_path / "model_9.pt").exists()


def test_resume_with_an_out_of_range_clip_is_one_error_line_not_a_crash(resumable, tmp_path):
    """``racon train --resume``, in a child process: before the checks, the reference kernel read
    the motion table at clip 10^6 (SIGSEGV)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    _, path, db = resumable
    bad = edited(path, tmp_path, set_entry("env", "retrieval", "env_clip", 0, 10**6))
    root = str(Path(__file__).resolve().parents[2])
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, *sys.path]))
    argv = [
        "train",
        "--resume",
        bad,
        "--databases",
        db,
        "--num-envs",
        "4",
        "--iterations",
        "1",
        "--out",
        tmp_path / "run",
        "--quiet",
    ]
    done = subprocess.run(
        [sys.executable, "-m", "racon_warp.cli", *map(str, argv)], capture_output=True, text=True, env=env, timeout=600
    )
    errors = [line for line in done.stderr.splitlines() if line.startswith("racon: error:")]
    assert done.returncode == 2 and len(errors) == 1, (done.returncode, done.stderr[-3000:])
    assert errors[0].startswith(
        f"racon: error: {bad}: key 'env.retrieval.env_clip': environment 0 holds clip 1000000"
    ), errors
    assert "Traceback" not in done.stderr


def _integer_entries(tree, prefix=()):
    """(key path, tensor) of every integer or bool tensor in an environment state."""
    for k, v in tree.items():
        if isinstance(v, dict):
            yield from _integer_entries(v, (*prefix, k))
        elif isinstance(v, torch.Tensor) and not v.is_floating_point() and v.numel():
            yield (*prefix, k), v


def test_any_index_in_the_environment_state_is_refused_or_safe(resumable):
    """Property (hypothesis): whatever value any single integer entry of a checkpoint's
    environment state holds, resuming either refuses it with a CheckpointError (nothing loaded)
    or loads a state that steps without a fault."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    runner, path, _ = resumable
    base = torch.load(path, weights_only=True)
    entries = list(_integer_entries(base["env"]))
    assert len(entries) >= 8
    actions = torch.zeros(runner.env.num_envs, runner.env.num_actions)

    @settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
    @given(
        which=st.integers(0, len(entries) - 1),
        flat=st.integers(0, 1 << 20),
        value=st.integers(-(1 << 31), (1 << 31) - 1),
    )
    def check(which, flat, value):
        keys, tensor = entries[which]
        state = {k: v for k, v in base.items()}
        state["env"] = torch.load(path, weights_only=True)["env"]
        node = state["env"]
        for k in keys[:-1]:
            node = node[k]
        t = node[keys[-1]].clone()
        t.view(-1)[flat % t.numel()] = bool(value & 1) if t.dtype == torch.bool else value
        node[keys[-1]] = t
        try:
            runner.checkpoints.load_state(state, where="mutated.pt")
        except CheckpointError:
            return
        _, _, _, extras = runner.env.step(actions)
        assert not extras["faulted"].any(), (keys, value)

    check()
    runner.checkpoints.load_state(base, where=str(path))  # the module's fixture back as it was
