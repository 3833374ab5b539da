import math

import pytest
import torch

from racon_warp.retrieval.table import FrameTable
from racon_warp.task.commands import CommandConfig, Commands

from ..conftest import DEVICES
from ..reference import draw_commands


def table(speeds, angles, counts):
    """A motion table that holds only clips moving at ``speeds`` [m/s] towards ``angles`` [rad]
    (heading frame), ``counts`` clips per database."""
    return FrameTable(
        frames={}, clip_start=torch.zeros(len(speeds), dtype=torch.long), clip_speed=torch.tensor(speeds), clip_angle=torch.tensor(angles),
        db_clip_offset=torch.tensor([sum(counts[:i]) for i in range(len(counts))]), db_clip_count=torch.tensor(counts),
    )  # fmt: skip


def test_commands_follow_each_environment_s_database():
    """In-range commands take a clip's speed and its direction of travel relative to the
    character's heading: database 0 walks forward at 1 m/s, database 1 moves sideways at 0.5 m/s."""
    t = table([1.0, 1.0, 0.5], [0.0, 0.0, math.pi / 2], [2, 1])
    cfg = CommandConfig(out_of_range_share=0.0, turn_share=0.0, speed_jitter=0.0, direction_jitter_deg=0.0)
    n = 512
    c = Commands(n, cfg, "cpu", seed=2, table=t)
    db = torch.arange(n) % 2
    heading = torch.rand(n) * 6.0
    c.resample(torch.ones(n, dtype=torch.bool), db, heading)
    torch.testing.assert_close(c.speed, torch.where(db == 0, 1.0, 0.5))
    want = heading + torch.where(db == 0, 0.0, math.pi / 2)
    torch.testing.assert_close(c.direction, torch.stack([torch.cos(want), torch.sin(want)], 1), atol=1e-5, rtol=0)


def test_shares_of_turns_and_out_of_range_commands():
    t = table([1.0], [0.0], [1])
    cfg = CommandConfig(
        out_of_range_share=0.2,
        turn_share=0.3,
        max_turn_deg=90.0,
        speed_range=(2.0, 3.0),
        speed_jitter=0.0,
        direction_jitter_deg=0.0,
    )
    n = 20000
    c = Commands(n, cfg, "cpu", seed=3, table=t)
    c.resample(torch.ones(n, dtype=torch.bool), torch.zeros(n, dtype=torch.long), torch.zeros(n))
    out_of_range = c.speed >= 2.0
    assert abs(out_of_range.float().mean().item() - 0.2) < 0.02
    angle = torch.atan2(c.direction[:, 1], c.direction[:, 0])
    in_range = ~out_of_range
    turning = in_range & (angle.abs() > 1e-4)
    assert abs(turning.float().mean().item() - 0.3) < 0.02
    assert angle[in_range].abs().max() <= math.pi / 2 + 1e-5


def test_hold_and_countdown():
    t = table([1.0], [0.0], [1])
    c = Commands(64, CommandConfig(hold_decisions=(2, 3)), "cpu", seed=1, table=t)
    db, heading = torch.zeros(64, dtype=torch.long), torch.zeros(64)
    c.resample(torch.ones(64, dtype=torch.bool), db, heading)
    assert set(c.countdown.tolist()) <= {2, 3}
    before = c.speed.clone()
    c.on_decision(db, heading)  # 2 -> 1 or 3 -> 2: nothing expires yet
    assert torch.equal(c.speed, before)
    for _ in range(5):
        c.tick()
    assert torch.all(c.seconds_since_change() == 5 / 30)
    c.on_decision(db, heading)
    expired = c.steps_since_change == 0
    assert expired.any() and not expired.all()
    c.hold(torch.tensor([[0.0, 2.0]]).expand(64, 2), torch.full((64,), 1.2))
    torch.testing.assert_close(c.direction, torch.tensor([[0.0, 1.0]]).expand(64, 2))
    for _ in range(20):
        c.on_decision(db, heading)
    assert torch.all(c.speed == 1.2)  # held commands are never redrawn
    with pytest.raises(ValueError, match="non-zero direction"):
        c.hold(torch.zeros(64, 2), torch.ones(64))


def test_goal_is_the_command_in_the_heading_frame():
    """Hand-computed: a character facing +y sees a +y command straight ahead (+x)."""
    import warp as wp

    from racon_warp.task import kernels as env_kernels

    direction = torch.tensor([[0.0, 1.0], [1.0, 0.0]])
    speed = torch.tensor([1.5, 0.0])
    yaw = torch.tensor([math.pi / 2, 0.0])
    rot = torch.stack([torch.zeros(2), torch.zeros(2), torch.sin(yaw / 2), torch.cos(yaw / 2)], 1)
    pos = torch.zeros(2, 3)
    goal, reference = wp.zeros((2, 3), dtype=float), wp.zeros((2, 6), dtype=float)
    f = wp.from_torch
    wp.launch(
        env_kernels.goal_reference_obs_kernel, dim=2,
        inputs=[f(pos, dtype=wp.vec3), f(rot, dtype=wp.quat), f(direction, dtype=wp.vec2), f(speed), f(pos, dtype=wp.vec3),
                f(rot, dtype=wp.quat), f(torch.zeros(2, dtype=torch.int32)), 14.0],
        outputs=[goal, reference],
    )  # fmt: skip
    torch.testing.assert_close(wp.to_torch(goal), torch.tensor([[1.0, 0.0, 1.5], [1.0, 0.0, 0.0]]), atol=1e-6, rtol=0)


def test_bad_config():
    with pytest.raises(ValueError, match="speed_range"):
        CommandConfig(speed_range=(2.0, 1.0))
    with pytest.raises(ValueError, match="hold_decisions"):
        CommandConfig(hold_decisions=(0, 2))
    with pytest.raises(ValueError, match="sum <= 1"):
        CommandConfig(out_of_range_share=0.6, turn_share=0.6)


def test_commands_imitate_the_clips_of_a_built_motion_table():
    """Without jitter, every in-range command drawn through a motion table built from a real
    database moves at the speed of one of its clips (the keys' mean-velocity columns), and two
    commanders with one seed draw the same commands."""
    import numpy as np

    from racon_warp.motion import load_motion
    from racon_warp.motion.database import MotionDatabase
    from racon_warp.motion.features import FEATURE_NAMES

    from ..conftest import motion_file

    db = MotionDatabase.build(
        "walk", [load_motion(motion_file("deepmimic/long/humanoid3d_long_walk1.txt")).resampled(30).ground_aligned()]
    )
    t = FrameTable.build([db], "cpu")
    cfg = CommandConfig(out_of_range_share=0.0, turn_share=0.0, speed_jitter=0.0, direction_jitter_deg=0.0)
    n = 256
    drawn = []
    for _ in range(2):
        c = Commands(n, cfg, "cpu", seed=5, table=t)
        c.resample(torch.ones(n, dtype=torch.bool), torch.zeros(n, dtype=torch.long), torch.zeros(n))
        drawn.append((c.speed, c.direction))
    torch.testing.assert_close(drawn[0], drawn[1], rtol=0, atol=0)
    i = FEATURE_NAMES.index("mean_vel_x")
    clip_speeds = np.hypot(db.keys[:, i], db.keys[:, i + 1])
    assert np.abs(drawn[0][0].numpy()[:, None] - clip_speeds[None, :]).min(axis=1).max() < 1e-6
    assert len(np.unique(drawn[0][0].numpy())) > 10  # many clips, not one


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("with_table", [True, False])
def test_draw_kernel_equals_torch_reference(device, with_table):
    """The command draw kernel against the torch reference, on random states, draws and masks."""
    g = torch.Generator().manual_seed(11)
    n = 300
    cfg = CommandConfig()
    speeds, angles = torch.rand(7, generator=g) * 3, (torch.rand(7, generator=g) - 0.5) * 6
    host_table = table(speeds.tolist(), angles.tolist(), [4, 3])
    c = Commands(n, cfg, device)
    if with_table:
        c.table = FrameTable(
            **{k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in vars(host_table).items()}
        )
    c.direction.copy_(torch.nn.functional.normalize(torch.randn(n, 2, generator=g), dim=1))
    c.speed.copy_(torch.rand(n, generator=g))
    c.countdown.copy_(torch.randint(0, 9, (n,), generator=g))
    c.steps_since_change.copy_(torch.randint(0, 99, (n,), generator=g))
    before = [t.clone().cpu() for t in (c.direction, c.speed, c.countdown, c.steps_since_change)]
    mask, u = torch.rand(n, generator=g) < 0.6, torch.rand(n, Commands.NUM_UNIFORMS, generator=g)
    u[0, :] = 0.0  # the ends of the draws' range
    u[1, :] = 1.0 - 2**-24
    db, heading = torch.randint(0, 2, (n,), generator=g), (torch.rand(n, generator=g) - 0.5) * 6
    c.resample(mask.to(device), db.to(device), heading.to(device), u.to(device))
    # the clip draw is the motion table's own (FrameTable.random_clips); the kernel does the rest
    clip = host_table.db_clip_offset[db] + host_table.random_clips(db, u[:, 2]) if with_table else None
    want = draw_commands(
        *before, mask, u, cfg, speeds[clip] if with_table else None, angles[clip] if with_table else None, heading
    )
    got = (c.direction.cpu(), c.speed.cpu(), c.countdown.cpu(), c.steps_since_change.cpu())
    for name, x, y in zip(("direction", "speed", "countdown", "steps_since_change"), got, want):
        torch.testing.assert_close(x, y, atol=1e-5, rtol=1e-5, msg=name)
