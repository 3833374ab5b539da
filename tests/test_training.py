"""End-to-end training on CPU: every configuration, checkpoints, export, two gloo processes."""

import json
import math
import os
import subprocess
import sys

import pytest
import torch

from racon_warp.learning.configs import CONFIGS, get_config
from racon_warp.learning.env import RaconEnv
from racon_warp.learning.runner import HierarchicalRunner, export_policies, load_checkpoint
from racon_warp.motion import load_motion
from racon_warp.motion.database import MotionDatabase

from .conftest import motion_file

STEPS = 28  # two retriever decisions per iteration keeps the CPU test short


@pytest.fixture(scope="module")
def db_files(tmp_path_factory):
    out = tmp_path_factory.mktemp("dbs")
    paths = []
    for name, files in (("locomotion", ("deepmimic/humanoid3d_walk.txt", "deepmimic/humanoid3d_run.txt")), ("cartwheel", ("deepmimic/humanoid3d_cartwheel.txt",))):
        db = MotionDatabase.build(name, [load_motion(motion_file(f)).resampled(30).ground_aligned() for f in files])
        paths.append(str(db.save(out / f"{name}.npz")))
    return paths


def databases(paths):
    return {os.path.basename(p)[:-4]: MotionDatabase.load(p) for p in paths}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_each_config_trains_two_iterations(name, db_files, tmp_path):
    cfg = get_config(name).replace(steps_per_iteration=STEPS)
    runner = HierarchicalRunner(cfg, RaconEnv(cfg, databases(db_files), 8), tmp_path)
    for _ in range(2):
        stats = runner.run_iteration()
    assert all(math.isfinite(v) for v in stats.values())
    assert any(k.startswith("controller/") for k in stats)
    assert (runner.retriever is not None) == cfg.learn_retriever
    assert (runner.discriminator is not None) == (cfg.discriminator is not None)
    if cfg.discriminator is not None:
        assert runner.discriminator.input_dim == cfg.discriminator.history * runner.env.state_dim


def test_checkpoint_save_load_resume_export(db_files, tmp_path):
    cfg = get_config("racon").replace(steps_per_iteration=STEPS)
    runner = HierarchicalRunner(cfg, RaconEnv(cfg, databases(db_files), 8), tmp_path / "run")
    runner.run_iteration()
    path = runner.save(tmp_path / "ckpt.pt")
    again = HierarchicalRunner(cfg, RaconEnv(cfg, databases(db_files), 8, seed=5), tmp_path / "run2")
    again.load(path)
    assert again.iteration == 1
    for a, b in zip(runner.controller.get_policy().state_dict().values(), again.controller.get_policy().state_dict().values()):
        assert torch.equal(a, b)
    again.run_iteration()
    assert again.iteration == 2
    files = export_policies(path, tmp_path / "exported")
    assert {f.name for f in files} == {"controller.pt", "controller.onnx", "retriever.pt", "retriever.onnx"}
    policy = torch.jit.load(str(tmp_path / "exported" / "controller.pt"))
    obs = runner.env.controller_obs()["policy"]
    expected = runner.controller.get_policy()(runner.env.controller_obs())
    torch.testing.assert_close(policy(obs), expected)


def run_cli(*args, env=None, timeout=900):
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=timeout, env=env)


def test_cli_train_resume_and_bad_input(db_files, tmp_path):
    out = tmp_path / "run"
    base = ("racon_warp.cli", "train", "--config", "racon-fixed-retriever", "--num-envs", "4", "--out", str(out), "--databases", *db_files, "--steps-per-iteration", str(STEPS), "--quiet")
    r = run_cli(*base, "--iterations", "1")
    assert r.returncode == 0, r.stderr
    r = run_cli(*base, "--iterations", "1", "--resume", str(out / "model_last.pt"))
    assert r.returncode == 0 and "iterations 2-2" in r.stdout, r.stderr
    assert load_checkpoint(out / "model_last.pt")["iteration"] == 2
    for args, needle in [
        (("--config", "nope"), "unknown config 'nope'"),
        (("--resume", str(out / "model_last.pt"), "--config", "amp"), "checkpoint of config 'racon-fixed-retriever', not 'amp'"),
        (("--databases", str(tmp_path / "missing.npz")), "training database not found on disk"),
    ]:
        cmd = ["racon_warp.cli", "train", "--num-envs", "2", "--iterations", "1", "--out", str(tmp_path / "bad"), "--quiet", *args]
        r = run_cli(*cmd)
        assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr, r.stderr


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
