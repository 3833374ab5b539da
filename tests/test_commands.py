import math

import pytest
import torch

from racon_warp.sim.commands import CommandConfig, Commands


def test_resampling_respects_ranges_and_masks():
    c = Commands(256, CommandConfig(speed_range=(0.5, 2.0), interval_decisions=(2, 3), stand_probability=0.0), "cpu", seed=1)
    c.resample(torch.ones(256, dtype=torch.bool))
    assert torch.all((c.speed >= 0.5) & (c.speed <= 2.0))
    torch.testing.assert_close(c.direction.norm(dim=1), torch.ones(256))
    assert set(c.countdown.tolist()) <= {2, 3}
    before = (c.direction.clone(), c.speed.clone())
    c.on_decision()  # countdown 2 -> 1 or 3 -> 2: nothing expires yet
    assert torch.equal(c.speed, before[1]) and not c.changed.any()
    c.on_decision()
    expired = c.changed.bool()
    assert expired.any() and torch.equal(c.speed[~expired], before[1][~expired])


def test_heading_frame_goal():
    c = Commands(2, CommandConfig(), "cpu")
    c.direction = torch.tensor([[0.0, 1.0], [1.0, 0.0]])
    c.speed = torch.tensor([1.5, 0.0])
    yaw = torch.tensor([math.pi / 2, 0.0])
    rot = torch.stack([torch.zeros(2), torch.zeros(2), torch.sin(yaw / 2), torch.cos(yaw / 2)], 1)
    goal = c.heading_frame(rot)
    torch.testing.assert_close(goal, torch.tensor([[1.0, 0.0, 1.5], [1.0, 0.0, 0.0]]), atol=1e-6, rtol=0)


def test_bad_config():
    with pytest.raises(ValueError, match="speed_range"):
        CommandConfig(speed_range=(2.0, 1.0))
    with pytest.raises(ValueError, match="interval_decisions"):
        CommandConfig(interval_decisions=(0, 2))
