"""Plain torch references of the learning kernels (feature, goal, reference and prior rewards),
written independently of the Warp kernels so that the tests can compare the two."""

from __future__ import annotations

import torch


def quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    u, w = q[..., :3], q[..., 3:4]
    t = 2.0 * torch.cross(u, v, dim=-1)
    return v + w * t + torch.cross(u, t, dim=-1)


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    return torch.cat([-q[..., :3], q[..., 3:]], dim=-1)


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    ax, ay, az, aw = a.unbind(-1)
    bx, by, bz, bw = b.unbind(-1)
    return torch.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        -1,
    )


def heading_inverse(q: torch.Tensor) -> torch.Tensor:
    f = quat_rotate(q, torch.tensor([1.0, 0, 0], dtype=q.dtype, device=q.device).expand(q.shape[:-1] + (3,)))
    half = -0.5 * torch.atan2(f[..., 1], f[..., 0])
    z = torch.zeros_like(half)
    return torch.stack([z, z, torch.sin(half), torch.cos(half)], -1)


def state_features(root_pos, root_rot, root_lin_vel, root_ang_vel, dofs, dof_vel, body_pos, key_bodies):
    h = heading_inverse(root_rot)
    local = quat_mul(h, root_rot)
    ex = torch.tensor([1.0, 0, 0], dtype=root_pos.dtype, device=root_pos.device).expand_as(root_pos)
    ez = torch.tensor([0, 0, 1.0], dtype=root_pos.dtype, device=root_pos.device).expand_as(root_pos)
    rel = body_pos[:, key_bodies] - root_pos[:, None]
    keys = quat_rotate(h[:, None].expand(rel.shape[:-1] + (4,)), rel).reshape(len(root_pos), -1)
    return torch.cat(
        [
            root_pos[:, 2:3],
            quat_rotate(local, ex),
            quat_rotate(local, ez),
            quat_rotate(h, root_lin_vel),
            quat_rotate(h, root_ang_vel),
            dofs,
            dof_vel,
            keys,
        ],
        -1,
    )


def goal_reward(velocity, command_dir, command_speed, w_cos=1.0, w_norm=1.0):
    n = torch.linalg.norm(velocity[:, :2], dim=1)
    cos = (velocity[:, :2] * command_dir).sum(1) / n.clamp_min(1e-6)
    cos_term = torch.where(n < 1e-6, torch.ones_like(n), 1.0 - cos)
    cos_term = torch.where(command_speed > 1e-3, cos_term, torch.zeros_like(n))
    return torch.exp(-(w_cos * cos_term + w_norm * (n - command_speed).abs()))


def reference_reward(
    root_pos,
    root_rot,
    root_ang_vel,
    body_pos,
    dofs,
    ref_root_pos,
    ref_root_rot,
    ref_root_ang_vel,
    ref_body_pos,
    ref_dofs,
    key_bodies,
    c,
):
    a = quat_mul(heading_inverse(root_rot), root_rot)
    b = quat_mul(heading_inverse(ref_root_rot), ref_root_rot)
    rel = quat_mul(a, quat_conj(b))
    ang = 2.0 * torch.atan2(torch.linalg.norm(rel[:, :3], dim=1), rel[:, 3].abs())
    wl = quat_rotate(quat_conj(root_rot), root_ang_vel) - quat_rotate(quat_conj(ref_root_rot), ref_root_ang_vel)

    def local(q, p, bp):
        rel = bp[:, key_bodies] - p[:, None]
        return quat_rotate(quat_conj(q)[:, None].expand(rel.shape[:-1] + (4,)), rel)

    loc = ((local(root_rot, root_pos, body_pos) - local(ref_root_rot, ref_root_pos, ref_body_pos)) ** 2).sum((1, 2))
    h = torch.exp(-c.k_h * (root_pos[:, 2] - ref_root_pos[:, 2]) ** 2)
    rr = torch.exp(-c.k_rrot * ang**2)
    rv = torch.exp(-c.k_ravel * (wl**2).sum(1))
    rl = torch.exp(-c.k_loc * loc)
    rp = torch.exp(-c.k_pose * ((dofs - ref_dofs) ** 2).sum(1))
    return h, rr, rv, rl, rp, c.w_h * h + c.w_rrot * rr + c.w_ravel * rv + c.w_loc * rl + c.w_pose * rp


def prior_reward(logits, alpha=1.0, eps=1e-4, loss="bce"):
    if loss == "lsq":
        return alpha * torch.clamp(1.0 - 0.25 * (logits - 1.0) ** 2, min=0.0)
    return -alpha * torch.log(torch.clamp(1.0 - torch.sigmoid(logits), min=eps))


def goal_reference_obs(root_pos, root_rot, direction, speed, ref_root_pos, ref_root_rot, phase, interval):
    """Goal (N, 3) and reference-relative (N, 6) observation parts, in torch quaternion algebra."""
    from racon_warp import quat_torch

    yaw = quat_torch.yaw(root_rot)
    goal = torch.cat([quat_torch.rotate_xy(direction, -yaw), speed[:, None]], dim=1)
    rel = quat_torch.rotate(quat_torch.heading_inverse(root_rot), ref_root_pos - root_pos)
    d = quat_torch.yaw(ref_root_rot) - yaw
    return goal, torch.cat(
        [rel, torch.cos(d)[:, None], torch.sin(d)[:, None], phase.float()[:, None] / interval], dim=1
    )


def draw_commands(
    direction, speed, countdown, steps_since_change, mask, u, config, clip_speed=None, clip_angle=None, heading=None
):
    """The command draw of ``Commands.resample`` from uniforms u (N, 8), in torch; with a table,
    clip_speed / clip_angle (N,) are those of the clip each environment drew. Returns new copies
    of (direction, speed, countdown, steps_since_change)."""
    import math

    lo, hi = config.speed_range
    new_speed = lo + (hi - lo) * u[:, 0]
    angle = u[:, 1] * (2 * math.pi)
    if clip_speed is not None:
        jittered = clip_speed * (1 + config.speed_jitter * (2 * u[:, 3] - 1))
        jitter = math.radians(config.direction_jitter_deg) * (2 * u[:, 4] - 1)
        turn = math.radians(config.max_turn_deg) * (2 * u[:, 5] - 1)
        kind = u[:, 6]
        in_range = kind >= config.out_of_range_share
        turning = in_range & (kind < config.out_of_range_share + config.turn_share)
        new_speed = torch.where(in_range, jittered, new_speed)
        angle = torch.where(in_range, heading + torch.where(turning, turn, clip_angle + jitter), angle)
    a, b = config.hold_decisions
    count = (a + (u[:, 7] * (b - a + 1)).long()).clamp_max(b)
    new_direction = torch.where(mask[:, None], torch.stack([torch.cos(angle), torch.sin(angle)], 1), direction)
    return (new_direction, torch.where(mask, new_speed, speed), torch.where(mask, count, countdown),
            torch.where(mask, torch.zeros_like(steps_since_change), steps_since_change))  # fmt: skip
