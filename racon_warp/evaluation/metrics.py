"""Task and robustness metrics on recorded trajectories (pure torch functions, any device).

Definitions, with units, are in ``docs/metrics.md``; each function states its shapes. Every mean
is taken over the (step, character) samples selected by ``mask`` (T, N) bool — the one-episode
protocol of :mod:`.trajectory` passes the first-episode mask. Results are 0-d float64 tensors
(NaN where no sample qualifies), so that a caller reads them back once.
"""

from __future__ import annotations

import math

import torch

from .. import quat_torch
from ..rollout.trajectory import Trajectory, first_episode_fell, first_episode_length, first_episode_mask


def _masked_mean(value: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    mask = mask.to(torch.float64)
    return (value.to(torch.float64) * mask).sum() / mask.sum()  # 0/0 = NaN when nothing qualifies


def velocity_errors(
    command_direction: torch.Tensor,
    command_speed: torch.Tensor,
    velocity: torch.Tensor,
    mask: torch.Tensor,
    *,
    min_speed: float = 0.1,
) -> dict[str, torch.Tensor]:
    """How well a horizontal velocity follows the command.

    command_direction (T, N, 2) unit world; command_speed (T, N) [m/s]; velocity (T, N, 2 or 3)
    [m/s] world (only x, y are used); mask (T, N) bool. Returns

    - ``mve`` [m/s]: mean of ||speed * direction - v_xy||;
    - ``speed_along`` [m/s]: mean of v_xy . direction (the command's axis; negative = backwards);
    - ``heading_error_deg`` [deg]: mean absolute angle between the command direction and v_xy,
      over the samples where both the commanded and the actual horizontal speed are at least
      ``min_speed`` [m/s] (the direction of a near-zero vector is noise).
    """
    v = velocity[..., :2].to(torch.float64)
    d = command_direction.to(torch.float64)
    commanded = d * command_speed.to(torch.float64)[..., None]
    error = torch.linalg.vector_norm(commanded - v, dim=-1)
    along = (v * d).sum(-1)
    cross = d[..., 0] * v[..., 1] - d[..., 1] * v[..., 0]
    angle = torch.rad2deg(torch.atan2(cross, along).abs())
    moving = mask & (command_speed >= min_speed) & (torch.linalg.vector_norm(v, dim=-1) >= min_speed)
    return {
        "mve": _masked_mean(error, mask),
        "speed_along": _masked_mean(along, mask),
        "heading_error_deg": _masked_mean(angle, moving),
    }


def facing_error_deg(
    command_direction: torch.Tensor,
    command_speed: torch.Tensor,
    root_rot: torch.Tensor,
    mask: torch.Tensor,
    *,
    min_speed: float = 0.1,
) -> torch.Tensor:
    """Mean absolute angle [deg] between the command direction and the pelvis heading, over the
    masked samples whose commanded speed is at least ``min_speed`` [m/s].

    command_direction (T, N, 2) unit world; command_speed (T, N) [m/s]; root_rot (T, N, 4) xyzw.
    Large by design for motions that travel sideways (cartwheels); read it with the database.
    """
    yaw = quat_torch.yaw(root_rot.to(torch.float64))
    target = torch.atan2(command_direction[..., 1].to(torch.float64), command_direction[..., 0].to(torch.float64))
    diff = torch.remainder(target - yaw + math.pi, 2 * math.pi) - math.pi
    return _masked_mean(torch.rad2deg(diff.abs()), mask & (command_speed >= min_speed))


def steps_since_command_change(command_direction: torch.Tensor, command_speed: torch.Tensor) -> torch.Tensor:
    """Control steps since each character's command last changed, long (T, N); 0 at a change
    and at t = 0. command_direction (T, N, 2), command_speed (T, N)."""
    t = command_speed.shape[0]
    changed = torch.ones_like(command_speed, dtype=torch.bool)
    changed[1:] = (command_direction[1:] != command_direction[:-1]).any(-1) | (command_speed[1:] != command_speed[:-1])
    step = torch.arange(t, device=command_speed.device)[:, None].expand_as(changed)
    last_change = torch.cummax(torch.where(changed, step, torch.zeros_like(step)), dim=0).values
    return step - last_change


def episode_metrics(dones: torch.Tensor, terminated: torch.Tensor, *, fps: float) -> dict[str, torch.Tensor]:
    """Falls and episode lengths under the one-episode protocol; dones, terminated bool (T, N).

    - ``trate`` [%]: characters whose (first) episode ended in a fall, over all characters;
    - ``len`` [%]: mean first-episode length over the horizon T;
    - ``falls_per_minute`` [1/min]: falls per minute of simulated character time (the summed
      first-episode lengths);
    - ``episodes``, ``falls``: counts.
    """
    horizon = dones.shape[0]
    length = first_episode_length(dones).to(torch.float64)
    fell = first_episode_fell(dones, terminated).to(torch.float64)
    minutes = length.sum() / fps / 60.0
    return {
        "trate": 100.0 * fell.mean(),
        "len": 100.0 * length.mean() / horizon,
        "falls_per_minute": fell.sum() / minutes,
        "episodes": torch.tensor(float(dones.shape[1]), dtype=torch.float64, device=dones.device),
        "falls": fell.sum(),
    }


def trajectory_metrics(
    traj: Trajectory, *, min_speed: float = 0.1, settle_steps: int = 30, assigned_database: torch.Tensor | None = None
) -> dict[str, torch.Tensor]:
    """Every task and robustness metric of a trajectory under the one-episode protocol.

    Keys: ``mve``, ``mve_settled`` (MVE over the samples at least ``settle_steps`` after the
    last command change: tracking without the response latency), ``speed_along``,
    ``heading_error_deg``, ``facing_error_deg``, ``command_speed``
    (mean commanded speed [m/s]), ``trate``, ``len``, ``falls_per_minute``, ``episodes``,
    ``falls``; with a reference, ``retr_mve``, ``retr_speed_along``, ``retr_heading_error_deg``
    (the same measures of s_retr's root velocity); with ``assigned_database`` (N,) long and a
    recorded ``database``, ``assigned_db_fraction`` [%] (samples whose reference came from the
    character's assigned database).
    """
    mask = first_episode_mask(traj.dones)
    out = velocity_errors(traj.command_direction, traj.command_speed, traj.root_lin_vel, mask, min_speed=min_speed)
    settled = mask & (steps_since_command_change(traj.command_direction, traj.command_speed) >= settle_steps)
    out["mve_settled"] = velocity_errors(traj.command_direction, traj.command_speed, traj.root_lin_vel, settled)["mve"]
    out["facing_error_deg"] = facing_error_deg(
        traj.command_direction, traj.command_speed, traj.root_rot, mask, min_speed=min_speed
    )
    out["command_speed"] = _masked_mean(traj.command_speed, mask)
    out.update(episode_metrics(traj.dones, traj.terminated, fps=traj.fps))
    if traj.ref_root_lin_vel is not None:
        retr = velocity_errors(
            traj.command_direction, traj.command_speed, traj.ref_root_lin_vel, mask, min_speed=min_speed
        )
        out.update({f"retr_{k}": v for k, v in retr.items()})
    if assigned_database is not None and traj.database is not None:
        out["assigned_db_fraction"] = 100.0 * _masked_mean(traj.database == assigned_database[None, :], mask)
    return out
