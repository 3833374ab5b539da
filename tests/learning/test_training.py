"""End-to-end training on CPU: every configuration, checkpoints, export, two gloo processes."""

import json
import math
import os
import re
import subprocess
import sys

import pytest
import torch

from racon_warp.learning.checkpoint import load_checkpoint
from racon_warp.learning.configs import CONFIGS, get_config
from racon_warp.learning.learners import policy_obs
from racon_warp.learning.policy import export_policies, load_policy
from racon_warp.motion import load_motion
from racon_warp.motion.database import MotionDatabase
from racon_warp.task.config import DatabaseConfig
from racon_warp.task.env import RaconEnv

from .. import reference as ref
from ..conftest import CUDA, init_from, motion_file, resume_from, trainer_of

pytestmark = pytest.mark.slow  # builds worlds and trains, plays or evaluates through them

STEPS = 28  # two retriever decisions per iteration keeps the CPU test short


@pytest.fixture(scope="module")
def db_files(tmp_path_factory):
    out = tmp_path_factory.mktemp("dbs")
    paths = []
    for name, files in (
        ("locomotion", ("deepmimic/humanoid3d_walk.txt", "deepmimic/humanoid3d_run.txt")),
        ("cartwheel", ("deepmimic/humanoid3d_cartwheel.txt",)),
    ):
        contacts = "hands" if name == "cartwheel" else "feet"
        db = MotionDatabase.build(
            name, [load_motion(motion_file(f)).resampled(30).ground_aligned() for f in files], contacts=contacts
        )
        paths.append(str(db.save(out / f"{name}.npz")))
    return paths


def databases(paths):
    return {os.path.basename(p)[:-4]: MotionDatabase.load(p) for p in paths}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_each_config_trains_two_iterations(name, db_files, tmp_path):
    cfg = get_config(name).replace(steps_per_iteration=STEPS)
    runner = trainer_of(cfg, RaconEnv(cfg.env, databases(db_files), 8), tmp_path)
    for _ in range(2):
        stats = runner.run_iteration()
    assert all(math.isfinite(v) for v in stats.values())
    assert any(k.startswith("controller/") for k in stats) == cfg.learn_controller  # ase steers a frozen controller
    assert (runner.retriever is not None) == cfg.learn_retriever
    assert (runner.discriminator is not None) == (cfg.discriminator is not None)
    if cfg.discriminator is not None:
        assert runner.discriminator.input_dim == cfg.discriminator.history * runner.env.state_dim


@CUDA
@pytest.mark.parametrize("name", list(CONFIGS))
def test_each_config_trains_on_cuda(name, db_files, tmp_path):
    """Every tensor the environment and runner create must live on the environment's device."""
    cfg = get_config(name).replace(steps_per_iteration=STEPS)
    runner = trainer_of(cfg, RaconEnv(cfg.env, databases(db_files), 64, "cuda:0"), tmp_path, device="cuda:0")
    for _ in range(2):
        stats = runner.run_iteration()
    assert all(math.isfinite(v) for v in stats.values())


@pytest.fixture(scope="module")
def shared_runner(db_files):
    cfg = get_config("racon").replace(steps_per_iteration=STEPS)
    return trainer_of(cfg, RaconEnv(cfg.env, databases(db_files), 8), None)


@pytest.fixture
def racon_runner(shared_runner):
    """The module's runner with empty rollout storages (tests call ``rollout`` without updates)."""
    shared_runner.controller.storage.clear()
    shared_runner.retriever.storage.clear()
    return shared_runner


def test_policies_act_on_what_they_are_scored_on(racon_runner):
    """At a decision the commands advance first, the retriever observes them, the clip is
    retrieved, and only then does the controller observe (the reference of the new clip); the
    command the retriever saw is the one the step is scored on."""
    runner, env = racon_runner, racon_runner.env
    seen = {}
    ctrl_act, retr_act, step = runner.controller.act, runner.retriever.act, env.step

    def record_ctrl(obs):
        seen["ctrl"] = obs["policy"].clone()
        return ctrl_act(obs)

    def record_retr(obs):
        seen["retr"] = obs["policy"].clone()
        seen["retr_goal"] = (env.commands.direction.clone(), env.commands.speed.clone())
        return retr_act(obs)

    checked = {"steps": 0, "decisions": 0}

    def checking_step(actions, invalid=None):
        now = env.controller_obs()
        torch.testing.assert_close(seen["ctrl"], now, msg="the controller acted on a stale observation")
        if "retr" in seen:
            direction, speed = seen.pop("retr_goal")
            assert torch.equal(direction, env.commands.direction) and torch.equal(speed, env.commands.speed), (
                "scored on another goal"
            )
            goal = seen.pop("retr")[:, env.state_dim : env.state_dim + 3]
            torch.testing.assert_close(goal, env.goal_and_reference()[0], msg="the retriever saw another goal")
            checked["decisions"] += 1
        checked["steps"] += 1
        return step(actions, invalid)

    runner.controller.act, runner.retriever.act, env.step = record_ctrl, record_retr, checking_step
    try:
        runner.rollout()
    finally:
        runner.controller.act, runner.retriever.act, env.step = ctrl_act, retr_act, step
    assert checked == {"steps": STEPS, "decisions": STEPS // env.interval}


def test_retriever_transitions_are_interval_sums(racon_runner):
    """The retriever's stored rewards are the discounted interval sums of r_retr up to the first
    episode end, plus gamma^(k+1) V(terminal) after a time-out (recomputed here by hand)."""
    runner, env = racon_runner, racon_runner.env
    gamma = runner.config.retriever.gamma
    log = []
    step, critic = env.step, runner.retriever.critic

    rewards = []

    def logging_step(actions, invalid=None):
        obs, task, dones, extras = out = step(actions, invalid)
        value = critic(policy_obs(obs["retriever"])).squeeze(-1)  # the critic is fixed during a rollout
        log.append((dones.clone(), extras["time_outs"].clone(), value.clone()))
        # r_retr = w~_g r~_g + w_prior r_prior, by hand from the step's terms (a faulted step pays 0)
        w = runner.config.env.rewards
        r_retr = w.w_g_retr * task["r_g_retr"] + w.w_prior * runner.learned_terms(obs)["r_prior"]
        rewards.append(torch.where(extras["faulted"], 0.0, r_retr))
        return out

    env.step = logging_step
    try:
        runner.rollout()
    finally:
        env.step = step
    stored = runner.retriever.storage.rewards[:, :, 0]
    dones_stored = runner.retriever.storage.dones[:, :, 0].bool()
    n = env.num_envs
    for d in range(STEPS // env.interval):
        want = torch.zeros(n)
        alive = torch.ones(n, dtype=torch.bool)
        ended = torch.zeros(n, dtype=torch.bool)
        for k in range(env.interval):
            t = d * env.interval + k
            dones, time_outs, value = log[t]
            want += alive * gamma**k * rewards[t]
            want += alive * time_outs * gamma ** (k + 1) * value
            ended |= dones & alive
            alive &= ~dones
        torch.testing.assert_close(stored[d], want, rtol=1e-5, atol=1e-5)
        assert torch.equal(dones_stored[d], ended)


def test_logged_and_paid_prior_are_this_step_s(racon_runner):
    """The prior the controller is paid, and the one logged (the mean over environments that did
    not fault), is the discriminator's on the sample of the step just taken (the observation group
    ``discriminator``), not the previous step's."""
    runner, env = racon_runner, racon_runner.env
    cfg, disc = runner.config, runner.discriminator
    w = cfg.env.rewards
    step, process = env.step, runner.controller.process_env_step
    last, checked, logged = {}, [], torch.zeros(())

    def spying_step(actions, invalid=None):
        last["out"] = out = step(actions, invalid)
        return out

    def checking_process(obs, rewards, dones, extras):
        nonlocal logged
        o, task, _, ex = last["out"]
        sample = o["discriminator"][:, : cfg.discriminator.history * env.state_dim]
        prior = ref.prior_reward(disc(sample).double(), w.prior_alpha, w.prior_eps, cfg.discriminator.loss).float()
        kept = ~ex["faulted"]
        want = w.w_g * task["r_g"] + w.w_ref * task["r_ref"] + w.w_prior * prior
        torch.testing.assert_close(rewards[kept], want[kept], rtol=1e-5, atol=1e-6)
        logged = logged + prior[kept].mean()
        checked.append(float(prior.std()))
        return process(obs, rewards, dones, extras)

    env.step, runner.controller.process_env_step = spying_step, checking_process
    try:
        rollout = runner.rollout()
    finally:
        env.step, runner.controller.process_env_step = step, process
    assert (
        len(checked) == STEPS and max(checked) > 0
    )  # the prior differs between environments: a lagged one would not match
    torch.testing.assert_close(rollout["sums"]["r_prior"], logged, rtol=1e-5, atol=1e-5)


def test_contact_rules_follow_each_environment_s_database(db_files):
    """Hands may touch the ground exactly in the environments that use a database whose rule
    says so (cartwheel), whatever the databases are called."""
    dbs = databases(db_files)
    renamed = {"a": dbs["locomotion"], "b": dbs["cartwheel"]}
    assert renamed["b"].contacts == "hands" and renamed["a"].contacts == "feet"
    cfg = get_config("racon").replace(steps_per_iteration=STEPS)
    env = RaconEnv(cfg.env, renamed, 16, seed=3)
    for _ in range(3):
        env.reset(torch.ones(16, dtype=torch.bool))
        want = (env.retrieval.database == 1).int()
        assert 0 < int(want.sum()) < 16
        assert torch.equal(env.world.hands_allowed, want)


def test_reset_assignment_follows_the_database_weights(db_files):
    cfg = get_config("racon").replace(steps_per_iteration=STEPS).with_env(databases=DatabaseConfig(weights=(3.0, 1.0)))
    env = RaconEnv(cfg.env, databases(db_files), 16, seed=4)
    counts = torch.zeros(2)
    for _ in range(60):
        env.reset(torch.ones(16, dtype=torch.bool))
        counts += torch.bincount(env.retrieval.database.long(), minlength=2)
    share = counts[1] / counts.sum()
    assert abs(float(share) - 0.25) < 0.05, share
    torch.testing.assert_close(env.database_probs, torch.tensor([0.75, 0.25]))


def test_observations_targets_and_episode_starts(racon_runner):
    env = racon_runner.env
    obs = env.controller_obs()
    torch.testing.assert_close(obs[:, -1], env.retrieval.phase.float() / env.interval)
    robs = env.retriever_obs()
    torch.testing.assert_close(robs[:, -1], env.commands.seconds_since_change())
    targets = env.pd_targets(torch.full((env.num_envs, env.num_actions), 100.0))
    assert torch.all(targets <= env.dof_upper + 1e-6) and torch.equal(targets, env.dof_upper.expand_as(targets))
    targets = env.pd_targets(torch.full((env.num_envs, env.num_actions), -100.0))
    assert torch.equal(targets, env.dof_lower.expand_as(targets))
    cfg = env.config  # the environment's own (EnvConfig)
    fresh = RaconEnv(cfg, env.databases, 8, seed=9)
    assert len(set(fresh.episode_length.tolist())) > 1 and int(fresh.episode_length.max()) < fresh.max_episode_length
    still = RaconEnv(cfg.replace(randomize_episode_start=False), env.databases, 8, seed=9)
    assert int(still.episode_length.abs().max()) == 0


def test_checkpoint_carries_what_play_needs(db_files, tmp_path):
    """A checkpoint holds the retrieval statistics; played with a plug-in database of other
    statistics, the environment normalises queries with the checkpoint's."""
    cfg = get_config("racon").replace(steps_per_iteration=STEPS)
    runner = trainer_of(cfg, RaconEnv(cfg.env, databases(db_files), 4), None)
    path = runner.checkpoints.save(tmp_path / "ckpt.pt", optimizers=False)
    ckpt = load_checkpoint(path)
    assert ckpt["databases"] == {"locomotion": {"contacts": "feet"}, "cartwheel": {"contacts": "hands"}}
    assert "optimizer_state_dict" not in ckpt["controller"]
    plug = MotionDatabase.build(
        "zombie", [load_motion(motion_file("deepmimic/humanoid3d_zombie_walk.txt")).resampled(30).ground_aligned()]
    )
    plug_path = plug.save(tmp_path / "zombie.npz")
    assert not torch.allclose(
        torch.as_tensor(plug.key_mean).float(), torch.as_tensor(runner.env.retrieval.key_mean).float(), atol=1e-2
    )
    played = load_policy(path).open(4, databases=[str(plug_path)])
    assert played.env.database_names == ("zombie",)
    assert (
        runner.env.config.reference_termination_m > 0 and played.env.config.reference_termination_m == 0
    )  # TRate counts falls only
    torch.testing.assert_close(
        torch.as_tensor(played.env.retrieval.key_mean), torch.as_tensor(runner.env.retrieval.key_mean)
    )
    torch.testing.assert_close(
        torch.as_tensor(played.env.retrieval.key_std), torch.as_tensor(runner.env.retrieval.key_std)
    )
    played.env.set_commands(torch.tensor([[1.0, 0.0]]).expand(4, 2), torch.full((4,), 1.0))
    for t in range(16):
        extras = played.play_step()
        assert bool(extras["retrieved"].all()) == (t % played.env.interval == 0)
    assert extras["body_pos"].shape == (4, 15, 3) and extras["ref_root_lin_vel"].shape == (4, 3)
    assert torch.equal(played.env.commands.speed, torch.full((4,), 1.0))  # held: never redrawn


def test_checkpoint_save_load_resume_export(db_files, tmp_path):
    cfg = get_config("racon").replace(steps_per_iteration=STEPS)
    runner = trainer_of(cfg, RaconEnv(cfg.env, databases(db_files), 8), tmp_path / "run")
    runner.run_iteration()
    path = runner.checkpoints.save(tmp_path / "ckpt.pt")
    again = trainer_of(cfg, RaconEnv(cfg.env, databases(db_files), 8, seed=5), tmp_path / "run2")
    resume_from(again, path)
    assert again.iteration == 1
    for a, b in zip(
        runner.controller.get_policy().state_dict().values(), again.controller.get_policy().state_dict().values()
    ):
        assert torch.equal(a, b)
    again.run_iteration()
    assert again.iteration == 2
    (tmp_path / "exported").mkdir()
    (tmp_path / "exported" / "controller.pt").write_text("mine")
    from racon_warp.cli import main

    assert main(["export", "policy", str(path), "--out", str(tmp_path / "exported")]) == 2  # refused, nothing written
    assert (tmp_path / "exported" / "controller.pt").read_text() == "mine"
    assert main(["export", "policy", str(path), "--out", str(tmp_path / "exported"), "--overwrite", "--no-onnx"]) == 0
    files = export_policies(load_policy(path), tmp_path / "exported")
    assert {f.name for f in files} == {"controller.pt", "controller.onnx", "retriever.pt", "retriever.onnx"}
    assert sorted(p.name for p in (tmp_path / "exported").iterdir()) == sorted(
        f.name for f in files
    )  # no .onnx.data beside
    policy = torch.jit.load(str(tmp_path / "exported" / "controller.pt"))
    obs = runner.env.controller_obs()
    expected = runner.controller.get_policy()(runner.controller_obs())
    torch.testing.assert_close(policy(obs), expected)
    # the ONNX file alone, at another batch size than the export's: same actions
    from onnx.reference import ReferenceEvaluator

    onnx_policy = ReferenceEvaluator(str(tmp_path / "exported" / "controller.onnx"))
    (actions,) = onnx_policy.run(None, {"obs": obs[:3].numpy()})
    torch.testing.assert_close(torch.as_tensor(actions), expected[:3], rtol=1e-4, atol=1e-5)


def test_compact_checkpoint_keeps_the_policies_and_resumes(db_files, tmp_path):
    """The campaign's committed form: no optimiser moments, environment state, generators or
    replay; the same networks and normalisers (bit for bit); a run resumes from it."""
    from racon_warp.learning.checkpoint import RESUME_ONLY_KEYS, compact_checkpoint, save_checkpoint

    cfg = get_config("racon").replace(steps_per_iteration=STEPS)
    runner = trainer_of(cfg, RaconEnv(cfg.env, databases(db_files), 8), None)
    runner.run_iteration()
    full = load_checkpoint(runner.checkpoints.save(tmp_path / "full.pt"))
    assert all(k in full for k in ("env", "rng")) and "optimizer_state_dict" in full["controller"]
    path = save_checkpoint(compact_checkpoint(full), tmp_path / "compact.pt", keep_last=None)
    small = load_checkpoint(path)
    assert not any(k in small for k in RESUME_ONLY_KEYS) and small["disc_optimizer"] is None
    assert "optimizer_state_dict" not in small["controller"] and "optimizer_state_dict" not in small["retriever"]
    assert path.stat().st_size < 0.5 * (tmp_path / "full.pt").stat().st_size
    for name in ("controller", "retriever"):
        for key in ("actor_state_dict", "critic_state_dict"):
            for k, v in full[name][key].items():
                assert torch.equal(v, small[name][key][k]), (name, key, k)
    again = trainer_of(cfg, RaconEnv(cfg.env, databases(db_files), 8, seed=5), None)
    resume_from(again, path)
    assert again.iteration == 1
    stats = again.run_iteration()
    assert again.iteration == 2 and math.isfinite(stats["controller/surrogate"]) and math.isfinite(stats["disc/loss"])


def run_cli(*args, env=None, timeout=900):
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=timeout, env=env)


def test_cli_train_resume_and_bad_input(db_files, tmp_path):
    out = tmp_path / "run"
    base = (
        "racon_warp.cli",
        "train",
        "--config",
        "racon-fixed-retriever",
        "--num-envs",
        "4",
        "--out",
        str(out),
        "--databases",
        *db_files,
        "--steps-per-iteration",
        str(STEPS),
        "--quiet",
    )
    r = run_cli(
        *base, "--iterations", "1", "--resume", str(out)
    )  # --resume OUT with no run in OUT yet: it starts (the README tour, run twice)
    assert r.returncode == 0 and f"--resume {out}: no run there yet, starting one" in r.stderr, r.stderr
    # where the start-up time went, in parts that add up to the whole
    setup = re.search(
        r"set up in ([\d.]+) s: imports and devices ([\d.]+) s, databases ([\d.]+) s, environment ([\d.]+) s .*learners ([\d.]+) s",
        r.stderr,
    )
    assert setup, r.stderr
    total, *parts = map(float, setup.groups())
    assert sum(parts) == pytest.approx(total, abs=0.25)
    r = run_cli(*base, "--iterations", "1", "--resume", str(out / "model_last.pt"))
    assert r.returncode == 0 and "iterations 2-2" in r.stdout, r.stderr
    assert load_checkpoint(out / "model_last.pt")["iteration"] == 2
    # a new run into that folder is refused (it would replace model_last.pt and prune model_*.pt)
    r = run_cli(*base, "--iterations", "1")
    assert r.returncode == 2 and "holds another run" in r.stderr and "--resume" in r.stderr, r.stderr
    # --overwrite with a mistake elsewhere on the line: refused, and the old run is still there
    r = run_cli(*base, "--iterations", "1", "--overwrite", "--databases", str(tmp_path / "missing.npz"))
    assert r.returncode == 2 and "database file not found" in r.stderr, r.stderr
    assert load_checkpoint(out / "model_last.pt")["iteration"] == 2
    for args, needle in [
        (("--config", "nope"), "unknown config 'nope'"),
        (
            ("--resume", str(out / "model_last.pt"), "--config", "amp"),
            "checkpoint of config 'racon-fixed-retriever', not 'amp'",
        ),
        (("--databases", str(tmp_path / "missing.npz")), "--databases: database file not found"),
    ]:
        cmd = [
            "racon_warp.cli",
            "train",
            "--num-envs",
            "2",
            "--iterations",
            "1",
            "--out",
            str(tmp_path / "bad"),
            "--quiet",
            *args,
        ]
        r = run_cli(*cmd)
        assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_learning_stops_between_iterations_when_asked_or_out_of_time(racon_runner):
    """``learn`` reads the time limit and the stop request before each iteration, never inside
    one, and says which ended it (None: all iterations ran)."""
    start = racon_runner.iteration
    assert racon_runner.learn(3, time_limit_s=0.0) == "time limit" and racon_runner.iteration == start
    stopped = racon_runner.learn(3, should_stop=lambda: racon_runner.iteration > start)
    assert stopped == "stop requested" and racon_runner.iteration == start + 1
    assert racon_runner.learn(1, should_stop=lambda: racon_runner.iteration > start + 1) is None  # asked after the last
    assert racon_runner.iteration == start + 2


_VOTE = """
import sys
from types import SimpleNamespace

import torch.distributed as dist

from racon_warp.learning.trainer import Trainer

rank = int(sys.argv[1])
dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{sys.argv[2]}", rank=rank, world_size=2)
me = SimpleNamespace(world_size=2, device="cpu")
print([Trainer._stop_reason(me, False, False), Trainer._stop_reason(me, rank == 0, False), Trainer._stop_reason(me, rank == 0, rank == 1)])
dist.destroy_process_group()
"""


def test_ranks_stop_together_when_only_one_was_asked(tmp_path):
    """Under torchrun the stop is one vote of every rank (gloo, two processes): a time limit seen
    by rank 0 alone, or a signal that reached rank 1 alone, stops both after the same iteration
    (one rank stopping alone would leave the other waiting in a collective)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ranks = [
        subprocess.Popen([sys.executable, "-c", _VOTE, str(rank), str(port)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for rank in (0, 1)
    ]  # fmt: skip
    for rank in ranks:
        out, err = rank.communicate(timeout=180)
        assert rank.returncode == 0, err[-2000:]
        assert out.strip() == "[None, 'time limit', 'stop requested']", out


def test_sigterm_stops_training_after_its_iteration_and_saves_a_run_to_resume(
    db_files, tmp_path, monkeypatch, capsys, signals_as_at_a_terminal
):
    """SIGTERM (a scheduler's notice, a preempted machine) or Ctrl-C during an iteration: that
    iteration ends, model_last.pt holds it, the line says how to go on, and the exit status is
    the shell's for the signal (143); the run then resumes from there."""
    import signal

    from racon_warp.cli import main
    from racon_warp.learning.trainer import Trainer

    real = Trainer.run_iteration

    def run_iteration(self):
        if self.iteration == 1:
            signal.raise_signal(signal.SIGTERM)  # in the middle of the second iteration
        return real(self)

    monkeypatch.setattr(Trainer, "run_iteration", run_iteration)
    out = tmp_path / "run"
    base = ["train", "--config", "racon-fixed-retriever", "--num-envs", "4", "--out", str(out), "--databases", *db_files,
            "--steps-per-iteration", str(STEPS), "--quiet"]  # fmt: skip
    assert main([*base, "--iterations", "5"]) == 128 + signal.SIGTERM
    err = capsys.readouterr().err
    assert f"SIGTERM: stopped after iteration 2; continue with --resume {out / 'model_last.pt'}" in err, err
    assert "racon: SIGTERM: the iteration in progress ends, then model_last.pt is saved" in err, err  # said at once
    assert load_checkpoint(out / "model_last.pt")["iteration"] == 2
    assert len((out / "metrics.jsonl").read_text().splitlines()) == 2
    monkeypatch.setattr(Trainer, "run_iteration", real)
    assert main([*base, "--iterations", "1", "--resume", str(out / "model_last.pt")]) == 0
    assert load_checkpoint(out / "model_last.pt")["iteration"] == 3


def test_a_run_folder_is_claimed_only_by_its_own_run(tmp_path):
    """Another run's checkpoints are never pruned or replaced: --out into their folder is refused
    unless --resume continues that run; --overwrite deletes exactly the run's files."""
    from racon_warp.cli.train import _claim_run_folder, _clear_run_folder
    from racon_warp.learning.checkpoint import checkpoint_file, run_files

    out = tmp_path / "run"
    out.mkdir()
    assert _claim_run_folder(out, None, False) == []  # an empty folder is free
    theirs = [out / f"model_{i}.pt" for i in range(100, 1000, 100)] + [out / "model_last.pt", out / "metrics.jsonl"]
    for p in theirs:
        p.write_bytes(b"x")
    notes, events = out / "notes.txt", out / "tensorboard" / "events.out.tfevents.1"
    notes.write_text("mine")
    events.parent.mkdir()
    events.write_bytes(b"e")
    assert run_files(out) == sorted(theirs)
    with pytest.raises(
        ValueError,
        match=r"holds another run \(metrics.jsonl, model_100.pt, model_200.pt, model_300.pt, ...\); pass --resume",
    ):
        _claim_run_folder(out, None, False)
    with pytest.raises(ValueError, match="holds another run"):
        _claim_run_folder(out, str(tmp_path / "elsewhere.pt"), False)
    assert _claim_run_folder(out, str(out), False) == []  # continuing it
    assert _claim_run_folder(out, str(out / "model_900.pt"), False) == []
    assert _claim_run_folder(out, str(out / "model_last.pt"), False) == []
    with pytest.raises(ValueError, match=r"--resume .*model_100.pt is older than model_200.pt, model_300.pt"):
        _claim_run_folder(out, str(out / "model_100.pt"), False)  # its later checkpoints would be pruned
    assert _claim_run_folder(out, str(out / "model_100.pt"), True) == []
    assert all(p.exists() for p in theirs)
    replaced = _claim_run_folder(out, None, True)
    assert all(p.exists() for p in theirs) and events.exists()  # nothing is deleted before every check passed
    assert replaced == sorted(theirs) + [events]
    _clear_run_folder(out, replaced, rank=1, world=1)  # only rank 0 deletes
    assert all(p.exists() for p in theirs)
    _clear_run_folder(out, replaced, rank=0, world=1)
    assert run_files(out) == [] and not events.exists() and notes.read_text() == "mine"
    with pytest.raises(ValueError, match="not a folder"):
        _claim_run_folder(notes, None, True)
    assert notes.read_text() == "mine"
    with pytest.raises(Exception, match="no checkpoint in"):
        checkpoint_file(out)
    assert checkpoint_file(notes) == notes


def test_same_seed_same_run_in_another_process(db_files, tmp_path):
    """--seed fixes everything random, the networks' initial weights and the action noise too."""

    def metrics(out, seed):
        r = run_cli("racon_warp.cli", "train", "--config", "racon", "--num-envs", "4", "--out", str(out), "--databases", *db_files,
                    "--steps-per-iteration", str(STEPS), "--iterations", "1", "--quiet", "--seed", str(seed))  # fmt: skip
        assert r.returncode == 0, r.stderr
        line = json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])
        return {k: v for k, v in line.items() if not k.startswith("perf/")}

    first = metrics(tmp_path / "a", 5)
    assert metrics(tmp_path / "b", 5) == first
    assert metrics(tmp_path / "c", 6) != first


def test_two_gloo_processes_stay_identical(db_files, tmp_path):
    r = run_cli(
        "torch.distributed.run", "--nproc_per_node=2", "--master_port=29533", "-m", "racon_warp.cli", "train", "--config", "racon",
        "--num-envs", "4", "--iterations", "2", "--out", str(tmp_path / "ddp"), "--databases", *db_files,
        "--steps-per-iteration", str(STEPS), "--quiet", "--log-checksums",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    lines = [json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")]
    by_iter = {}
    for line in lines:
        by_iter.setdefault(line["iteration"], {})[line["rank"]] = line["checksums"]
    assert sorted(by_iter) == [1, 2]
    for ranks in by_iter.values():
        assert ranks[0] == ranks[1]
    assert "on 2 process(es)" in r.stdout


def test_planted_nan_is_reset_counted_and_training_continues(racon_runner):
    """A non-finite observation in one environment faults it: reset, counted, zero reward, and
    no NaN reaches the learners."""
    runner, env = racon_runner, racon_runner.env
    controller_obs = env.controller_obs
    calls = {"n": 0}

    def poisoned():
        obs = controller_obs()
        calls["n"] += 1
        if calls["n"] == 3:
            obs[1, 5] = float("nan")
            env.world.dof_vel[1, 0] = float("nan")  # the state too: physics must not spread it
        return obs

    env.controller_obs = poisoned
    try:
        stats = runner.run_iteration()
    finally:
        env.controller_obs = controller_obs
    assert stats["faults/envs_reset"] >= 1
    assert all(math.isfinite(v) for v in stats.values())
    assert torch.isfinite(env.world.root_lin_vel).all() and torch.isfinite(env.world.body_pos).all()
    for p in runner.controller.get_policy().parameters():
        assert torch.isfinite(p).all()


def test_non_finite_loss_rolls_back_with_lower_learning_rate(racon_runner, monkeypatch):
    runner = racon_runner
    before = [p.detach().clone() for p in runner.controller.get_policy().parameters()]
    lr = runner.controller.learning_rate
    update = runner.controller.update
    state = {"poisoned": False}

    def bad_update():
        out = update()
        if not state["poisoned"]:
            state["poisoned"] = True
            with torch.no_grad():
                for p in runner.controller.get_policy().parameters():
                    p.fill_(float("nan"))
            out["surrogate"] = float("nan")
        return out

    monkeypatch.setattr(runner.controller, "update", bad_update)
    start = runner.iteration
    runner.learn(1, checkpoint_every=1000)
    # the poisoned iteration was undone: parameters as before it, learning rate halved
    assert runner.iteration == start
    for a, b in zip(before, runner.controller.get_policy().parameters()):
        assert torch.equal(a, b.detach())
    assert runner.controller.learning_rate == pytest.approx(lr * 0.5)
    runner.learn(1, checkpoint_every=1000)  # and training goes on
    assert runner.iteration == start + 1


def test_a_character_far_from_its_reference_terminates(db_files):
    """Early termination on the reference: a character moved 1 m from the reference it tracks
    ends its episode at the next step (counted as reference_far), one moved 5 cm does not, and
    with the limit at 0 neither does; evaluation's runner turns it off."""
    cfg = get_config("racon").replace(steps_per_iteration=STEPS).with_env(randomize_episode_start=False)
    dbs = databases(db_files)
    for limit, want in ((0.5, [True, False]), (0.0, [False, False])):
        env = RaconEnv(cfg.with_env(reference_termination_m=limit).env, {"locomotion": dbs["locomotion"]}, 2, seed=1)
        # reference-state initialisation: the reference s_retr(t+1) is one frame ahead
        assert float(env.reference_distance().max()) < 0.05
        w, everyone = env.world, torch.ones(2, dtype=torch.bool)
        pos = w.root_pos.clone()
        pos[0, 0] += 1.0
        pos[1, 1] += 0.05
        w.reset(
            everyone,
            pos,
            w.root_rot.clone(),
            w.dof_pos.clone(),
            w.root_lin_vel.clone(),
            w.root_ang_vel.clone(),
            w.dof_vel.clone(),
        )
        env._state_changed()
        distance = env.reference_distance()
        assert 0.95 < float(distance[0]) < 1.05 and float(distance[1]) < 0.1
        # no retrieval in between: the reference stays where it was
        _, _, dones, extras = env.step(torch.zeros(2, env.num_actions))
        assert extras["reference_far"].tolist() == want
        assert extras["terminated"].tolist() == want and dones.tolist() == want
        assert not extras["fell"].any()  # a lost reference is not counted as a fall


def test_a_run_starts_from_another_configuration_s_networks(db_files, tmp_path):
    """The staged recipe: racon from a racon-fixed-retriever checkpoint takes its controller and
    discriminator bit for bit (the retriever, which that run has none of, stays new), counts
    iterations from 0 and trains; networks of another shape (amp's controller) are refused."""
    from racon_warp.learning.checkpoint import CheckpointError

    dbs = databases(db_files)
    fixed = get_config("racon-fixed-retriever").replace(steps_per_iteration=STEPS)
    first = trainer_of(fixed, RaconEnv(fixed.env, dbs, 4), None)
    first.run_iteration()
    path = first.checkpoints.save(tmp_path / "fixed.pt", optimizers=False)
    cfg = get_config("racon").replace(steps_per_iteration=STEPS)
    second = trainer_of(cfg, RaconEnv(cfg.env, dbs, 4, seed=3), None)
    retriever_before = {k: v.clone() for k, v in second.retriever.get_policy().state_dict().items()}
    assert init_from(second, path) == ["controller", "discriminator"] and second.iteration == 0
    for a, b in zip(
        first.controller.get_policy().state_dict().values(), second.controller.get_policy().state_dict().values()
    ):
        assert torch.equal(a, b)
    for a, b in zip(first.discriminator.state_dict().values(), second.discriminator.state_dict().values()):
        assert torch.equal(a, b)
    assert all(torch.equal(v, second.retriever.get_policy().state_dict()[k]) for k, v in retriever_before.items())
    assert math.isfinite(second.run_iteration()["controller/surrogate"]) and second.iteration == 1
    amp = get_config("amp").replace(steps_per_iteration=STEPS)
    amp_path = trainer_of(amp, RaconEnv(amp.env, dbs, 4), None).checkpoints.save(tmp_path / "amp.pt", optimizers=False)
    with pytest.raises(CheckpointError, match="the controller in it does not match this configuration's networks"):
        init_from(second, amp_path)
