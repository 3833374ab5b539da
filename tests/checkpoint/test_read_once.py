"""``racon eval RUN_DIR`` reads each checkpoint file once: the run folder's newest is chosen by
name (nothing read to choose it), then opened once, and everything after takes what was read."""

import builtins
import collections
import os
import zipfile

import pytest
import torch

from racon_warp.cli import main
from racon_warp.learning.configs import get_config
from racon_warp.motion import load_motion
from racon_warp.motion.database import MotionDatabase
from racon_warp.task.config import DatabaseConfig
from racon_warp.task.env import RaconEnv

from ..conftest import motion_file, trainer_of

pytestmark = pytest.mark.slow


def test_eval_of_a_run_folder_reads_its_newest_checkpoint_once(tmp_path, monkeypatch, capsys):
    db = MotionDatabase.build(
        "locomotion", [load_motion(motion_file("deepmimic/humanoid3d_walk.txt")).resampled(30).ground_aligned()]
    )
    db.save(tmp_path / "locomotion.npz")
    cfg = get_config("amp").with_env(databases=DatabaseConfig(names=(str(tmp_path / "locomotion.npz"),)))
    trainer = trainer_of(cfg, RaconEnv(cfg.env, {"locomotion": db}, 2), None)
    run = tmp_path / "run"
    for it in (10, 20):  # three checkpoints in the folder, the newest written last
        trainer.iteration = it
        trainer.checkpoints.save(run / f"model_{it}.pt", optimizers=False)
    trainer.checkpoints.save(run / "model_last.pt", optimizers=False)

    reads = collections.Counter()
    real_open, real_zip_init, real_torch_load = builtins.open, zipfile.ZipFile.__init__, torch.load

    def counted(path):
        if str(path).endswith(".pt"):
            reads[os.path.basename(str(path))] += 1

    def opening(file, *args, **kwargs):
        counted(file)
        return real_open(file, *args, **kwargs)

    def zip_init(self, file, *args, **kwargs):
        counted(file)
        return real_zip_init(self, file, *args, **kwargs)

    def torch_load(f, *args, **kwargs):
        counted(f)
        return real_torch_load(f, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", opening)
    monkeypatch.setattr(zipfile.ZipFile, "__init__", zip_init)
    monkeypatch.setattr(torch, "load", torch_load)
    code = main(["eval", str(run), "--num-envs", "2", "--seconds", "0.5", "--device", "cpu"])
    assert code == 0, capsys.readouterr().err
    assert dict(reads) == {"model_last.pt": 1}  # the newest, once; the older two never opened
