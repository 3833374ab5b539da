"""Task and robustness metrics on hand-made trajectories with hand-computed answers."""

import math

import numpy as np
import pytest
import torch

from racon_warp.evaluation import episode_metrics, steps_since_command_change, trajectory_metrics, velocity_errors
from racon_warp.quat import from_yaw
from racon_warp.rollout import Trajectory, first_episode_length

from ..conftest import DEVICES

FPS = 30.0


def make_trajectory(angle, speed, velocity, *, falls=(), time_outs=(), ref_velocity=None, yaw=None, device="cpu"):
    """Commands angle (T, N) [rad] and speed (T, N) [m/s]; velocity (T, N, 3) [m/s]; falls and
    time_outs: (step, env) pairs; yaw (T, N) [rad] of the pelvis (default: the command's)."""
    angle, speed, velocity = (np.asarray(x, dtype=np.float64) for x in (angle, speed, velocity))
    t, n = angle.shape
    dones = np.zeros((t, n), bool)
    terminated = np.zeros((t, n), bool)
    for step, env in falls:
        dones[step, env] = terminated[step, env] = True
    for step, env in time_outs:
        dones[step, env] = True
    yaw = angle if yaw is None else np.asarray(yaw)
    f = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32, device=device)  # noqa: E731
    b = lambda x: torch.as_tensor(x, device=device)  # noqa: E731
    root_pos = np.cumsum(velocity, axis=0) / FPS + np.array([0.0, 0.0, 0.9])
    return Trajectory(
        command_direction=f(np.stack([np.cos(angle), np.sin(angle)], -1)), command_speed=f(speed),
        root_pos=f(root_pos), root_rot=f(from_yaw(yaw)), root_lin_vel=f(velocity),
        key_body_pos=f(np.repeat(root_pos[:, :, None], 5, axis=2)), dones=b(dones), terminated=b(terminated),
        ref_root_lin_vel=None if ref_velocity is None else f(ref_velocity), fps=FPS,
    )  # fmt: skip


def turning_commands(t=100, n=3):
    """Speeds 0.5, 1.0, 1.5 m/s; every env turns by 90 deg at step 40."""
    angle = np.zeros((t, n))
    angle[40:] = math.pi / 2
    angle += np.linspace(0, 2, n)[None, :]
    speed = np.broadcast_to(np.array([0.5, 1.0, 1.5]), (t, n)).copy()
    return angle, speed


def at_command(angle, speed):
    v = np.zeros(angle.shape + (3,))
    v[..., 0], v[..., 1] = speed * np.cos(angle), speed * np.sin(angle)
    return v


@pytest.mark.parametrize("device", DEVICES)
def test_moving_exactly_at_the_command_gives_zero_error(device):
    angle, speed = turning_commands()
    traj = make_trajectory(angle, speed, at_command(angle, speed), device=device)
    m = trajectory_metrics(traj)
    assert float(m["mve"]) == pytest.approx(0.0, abs=1e-6)
    assert float(m["speed_along"]) == pytest.approx(1.0, abs=1e-6)  # mean of 0.5, 1.0, 1.5
    assert float(m["heading_error_deg"]) == pytest.approx(0.0, abs=1e-3)
    assert float(m["facing_error_deg"]) == pytest.approx(0.0, abs=1e-3)
    assert float(m["trate"]) == 0.0 and float(m["len"]) == 100.0 and float(m["falls_per_minute"]) == 0.0


def test_sideways_and_backwards_errors_are_exact():
    angle, speed = turning_commands()
    v = at_command(angle + math.pi / 2, speed)  # the commanded speed, 90 deg to the left
    m = velocity_errors(
        torch.tensor(np.stack([np.cos(angle), np.sin(angle)], -1)),
        torch.tensor(speed),
        torch.tensor(v),
        torch.ones(angle.shape, dtype=torch.bool),
    )
    assert float(m["mve"]) == pytest.approx(math.sqrt(2) * 1.0, rel=1e-9)  # mean of sqrt(2) * speed
    assert float(m["speed_along"]) == pytest.approx(0.0, abs=1e-9)
    assert float(m["heading_error_deg"]) == pytest.approx(90.0, rel=1e-9)
    back = velocity_errors(
        torch.tensor(np.stack([np.cos(angle), np.sin(angle)], -1)),
        torch.tensor(speed),
        torch.tensor(-at_command(angle, speed)),
        torch.ones(angle.shape, dtype=torch.bool),
    )
    assert float(back["mve"]) == pytest.approx(2.0, rel=1e-9) and float(back["speed_along"]) == pytest.approx(
        -1.0, rel=1e-9
    )
    assert float(back["heading_error_deg"]) == pytest.approx(180.0, rel=1e-9)


def test_a_fall_at_step_50_of_100():
    t = 100
    angle, speed = np.zeros((t, 1)), np.ones((t, 1))
    v = at_command(angle, speed)
    v[50:] = [[9.0, -4.0, 0.0]]  # after the fall: another episode, which must not count
    traj = make_trajectory(angle, speed, v, falls=[(49, 0), (80, 0)])
    m = trajectory_metrics(traj)
    assert float(m["len"]) == pytest.approx(50.0)
    assert float(m["trate"]) == pytest.approx(100.0)
    assert float(m["falls"]) == 1 and float(m["episodes"]) == 1
    assert float(m["falls_per_minute"]) == pytest.approx(1 / (50 / FPS / 60))  # 36 falls per minute
    assert float(m["mve"]) == pytest.approx(0.0, abs=1e-6)  # steps after the first episode are ignored


def test_falls_time_outs_and_survivors_mix():
    t, n = 100, 4
    dones = torch.zeros(t, n, dtype=torch.bool)
    term = torch.zeros(t, n, dtype=torch.bool)
    dones[49, 0] = term[49, 0] = True  # falls after 50 steps
    dones[69, 2] = True  # times out after 70 steps
    dones[9, 3] = term[9, 3] = True  # falls after 10 steps; its later time-out is another episode
    dones[59, 3] = True
    assert first_episode_length(dones).tolist() == [50, 100, 70, 10]
    m = episode_metrics(dones, term, fps=FPS)
    assert float(m["trate"]) == pytest.approx(50.0)
    assert float(m["len"]) == pytest.approx(100 * (50 + 100 + 70 + 10) / 400)
    assert float(m["falls_per_minute"]) == pytest.approx(2 / (230 / FPS / 60))


def test_retrieved_reference_is_scored_on_its_own():
    angle, speed = turning_commands()
    standing = np.zeros(angle.shape + (3,))
    traj = make_trajectory(angle, speed, standing, ref_velocity=at_command(angle, speed))
    m = trajectory_metrics(traj)
    assert float(m["retr_mve"]) == pytest.approx(0.0, abs=1e-6)
    assert float(m["mve"]) == pytest.approx(1.0, rel=1e-6)  # standing still: the mean commanded speed
    assert math.isnan(float(m["heading_error_deg"]))  # no sample moves: no direction to compare


def test_facing_error_reads_the_pelvis_heading():
    angle, speed = turning_commands()
    traj = make_trajectory(angle, speed, at_command(angle, speed), yaw=angle - math.radians(30))
    m = trajectory_metrics(traj)
    assert float(m["facing_error_deg"]) == pytest.approx(30.0, abs=1e-3)
    assert float(m["heading_error_deg"]) == pytest.approx(0.0, abs=1e-3)  # it still moves along the command


def test_trajectory_rejects_wrong_shapes():
    angle, speed = turning_commands()
    traj = make_trajectory(angle, speed, at_command(angle, speed))
    with pytest.raises(ValueError, match=r"Trajectory.root_lin_vel must have shape \(100, 3, 3\)"):
        Trajectory(**{**traj.__dict__, "root_lin_vel": traj.root_lin_vel[:, :, :2]})
    with pytest.raises(TypeError, match="Trajectory.dones must be bool, got torch.float32"):
        Trajectory(**{**traj.__dict__, "dones": traj.dones.float()})


def test_settled_mve_leaves_out_the_response_to_a_command_change():
    angle, speed = turning_commands()  # a 90 deg turn at step 40
    lagged = angle.copy()
    lagged[40:50] = angle[39]  # the character keeps its old direction for 10 steps
    traj = make_trajectory(angle, speed, at_command(lagged, speed))
    since = steps_since_command_change(traj.command_direction, traj.command_speed)
    assert since[[0, 39, 40, 45, 99], 0].tolist() == [0, 39, 0, 5, 59]
    m = trajectory_metrics(traj, settle_steps=30)
    assert float(m["mve"]) == pytest.approx(
        10 / 100 * math.sqrt(2) * 1.0, rel=1e-5
    )  # 10 of 100 steps at sqrt(2) x speed
    assert float(m["mve_settled"]) == pytest.approx(0.0, abs=1e-6)


# -- the recorder -------------------------------------------------------------------------------
def fake_extras(step, n, num_bodies=15):
    """What ``Player.play_step`` returns, with values that say their step, env and body."""
    body = torch.arange(num_bodies, dtype=torch.float32)[None, :, None].expand(n, num_bodies, 3)
    env = torch.arange(n, dtype=torch.float32)[:, None, None]
    body_pos = 1000.0 * step + 10.0 * env + body
    return {
        "root_pos": body_pos[:, 0].clone(), "root_rot": torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(n, 4).clone(),
        "root_lin_vel": torch.full((n, 3), float(step)), "body_pos": body_pos.clone(), "dones": torch.arange(n) == step % n,
        "terminated": torch.zeros(n, dtype=torch.bool), "ref_root_lin_vel": torch.zeros(n, 3), "database": torch.full((n,), step % 2),
        "clip": torch.full((n,), step), "retrieved": torch.full((n,), step % 14 == 0),
        "body_rot": torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(n, num_bodies, 4).clone(), "ref_body_pos": body_pos + 1.0,
        "ref_body_rot": torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(n, num_bodies, 4).clone(),
    }  # fmt: skip


def test_recorder_keeps_every_step_past_its_capacity():
    """A recording longer than the buffers (as the viewer's) keeps every step in order; key
    bodies are the skeleton's key bodies of body_pos; commands come with each step."""
    from racon_warp.character import load_skeleton
    from racon_warp.rollout import EVAL_FIELDS, TrajectoryRecorder

    n, steps = 3, 11
    rec = TrajectoryRecorder(n, "cpu", EVAL_FIELDS, capacity=4)
    for k in range(steps):
        rec.record(fake_extras(k, n), torch.tensor([[1.0, 0.0]]).expand(n, 2), torch.full((n,), 0.1 * k))
    traj = rec.trajectory()
    assert traj.num_steps == steps and traj.num_envs == n and traj.body_pos is None
    np.testing.assert_allclose(traj.root_lin_vel[:, 0, 0].numpy(), np.arange(steps))
    np.testing.assert_allclose(traj.command_speed[:, 2].numpy(), 0.1 * np.arange(steps), rtol=1e-6)
    key = load_skeleton().key_body_ids
    np.testing.assert_array_equal(traj.key_body_pos[7, 2, :, 0].numpy(), 7000.0 + 20.0 + np.asarray(key))
    assert traj.dones.dtype == torch.bool and traj.database.tolist()[:3] == [[0] * n, [1] * n, [0] * n]
    # a horizon longer than the recording (the evaluation's early stop): zero rows after it
    padded = rec.trajectory(num_steps=20)
    assert (
        padded.num_steps == 20
        and not padded.dones[steps:].any()
        and torch.equal(padded.root_pos[:steps], traj.root_pos)
    )


def test_recorded_fields_are_checked():
    from racon_warp.rollout import EXPORT_FIELDS, TrajectoryRecorder

    with pytest.raises(ValueError, match=r"not recorded per step: \['fps'\]"):
        TrajectoryRecorder(2, "cpu", ("dones", "fps"))
    rec = TrajectoryRecorder(2, "cpu", ("dones",))
    with pytest.raises(ValueError, match="nothing recorded yet"):
        rec.trajectory()
    rec.record(fake_extras(0, 2), torch.tensor([[0.0, 1.0]]).expand(2, 2), torch.ones(2))
    with pytest.raises(ValueError, match="Trajectory.body_pos was not recorded"):
        rec.trajectory().require(*EXPORT_FIELDS)
    full = TrajectoryRecorder(2, "cpu", EXPORT_FIELDS)
    full.record(fake_extras(0, 2), torch.tensor([[0.0, 1.0]]).expand(2, 2), torch.ones(2))
    host = full.trajectory(database_names=("a", "b")).numpy()
    assert (
        isinstance(host.body_pos, np.ndarray)
        and host.body_pos.shape == (1, 2, 15, 3)
        and host.database_name(0, 1) == "a"
    )
    with pytest.raises(ValueError, match="Trajectory.body_names"):
        host.require("body_names")
