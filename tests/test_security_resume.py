"""Resume: random-generator state through checkpoints, and the split-vs-whole exactness check."""

from __future__ import annotations

import pytest
import torch

from racon_warp.learning.checkpoint import CheckpointError, load_checkpoint, restore_rng_state, rng_state, save_checkpoint

from .conftest import motion_file
from .test_security import fake_checkpoint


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
    from racon_warp.sim.env import RaconEnv
    from racon_warp.learning.runner import HierarchicalRunner
    from racon_warp.motion import load_motion
    from racon_warp.motion.database import MotionDatabase

    files = ("deepmimic/humanoid3d_walk.txt", "deepmimic/humanoid3d_run.txt")
    dbs = {"loco": MotionDatabase.build("loco", [load_motion(motion_file(f)).resampled(30).ground_aligned() for f in files])}
    cfg = get_config("racon").replace(steps_per_iteration=14)

    def runner(out, seed=0):
        torch.manual_seed(seed)
        return HierarchicalRunner(cfg, RaconEnv(cfg.env, dbs, 4, seed=0), tmp_path / out)

    def parameters(r):
        return [p.detach() for m in (r.controller.get_policy(), r.retriever.get_policy(), r.discriminator) for p in m.parameters()]

    whole = runner("whole")
    whole.run_iteration(), whole.run_iteration()
    first = runner("first")
    first.run_iteration()
    path = first.save(tmp_path / "first" / "model_1.pt")
    second = runner("second", seed=5)  # a new process: its generators are anywhere
    second.load(path)
    second.run_iteration()
    assert second.iteration == whole.iteration == 2
    for a, b in zip(parameters(whole), parameters(second), strict=True):
        assert torch.equal(a, b)
