"""Throughput benchmark of the character world: random PD targets, F control frames, N worlds."""

from __future__ import annotations

import time

import torch
import warp as wp

from ..constants import CONTROL_HZ
from ..errors import RaconError
from .world import CharacterWorld, WorldConfig


class RandomTargets:
    """Random PD targets (num_envs, num_dofs) [rad] drawn on the device once per frame: small
    excursions (a quarter of the joint range) around the rest pose keep the characters standing
    for a while. The bare-Newton baseline of ``kernels/bench_sim.py`` draws the same sequence."""

    def __init__(self, skeleton, num_envs: int, device, seed: int = 0):
        self.generator = torch.Generator(device=device).manual_seed(seed)
        self.lower = torch.as_tensor(skeleton.dof_lower, device=device)
        self.range = torch.as_tensor(skeleton.dof_upper, device=device) - self.lower
        self.shape = (num_envs, skeleton.num_dofs)

    def write(self, targets: torch.Tensor) -> None:
        """Draw the next frame's targets into ``targets`` (num_envs, num_dofs)."""
        u = torch.rand(self.shape, generator=self.generator, device=targets.device)
        targets.copy_(0.25 * (self.lower + u * self.range))


def timed_frames(step, targets: torch.Tensor, draw: RandomTargets, frames: int, device, progress=None) -> float:
    """Seconds for ``frames`` control frames of (draw targets, ``step()``), synchronised at both ends."""
    wp.synchronize_device(device)
    t0 = time.perf_counter()
    for i in range(frames):
        draw.write(targets)
        step()
        if progress is not None:
            progress(i)
    wp.synchronize_device(device)
    return time.perf_counter() - t0


def bench_sim(config: WorldConfig, num_envs: int, device: str, frames: int, seed: int = 0, progress=None) -> dict:
    """Build a world of ``num_envs`` characters on ``device``, step ``frames`` control frames with
    random targets, return the figures.

    The timing covers what training pays per step apart from the policy; it excludes the build
    and the first (compiling) step.
    """
    if frames <= 0:
        raise RaconError(f"frames must be > 0, got {frames}")
    world = CharacterWorld(config, num_envs, device)
    world.reset(torch.arange(num_envs, device=world.targets.device), *world.rest_pose(num_envs))
    draw = RandomTargets(world.skeleton, num_envs, world.targets.device, seed)
    elapsed = timed_frames(world.step, world.targets, draw, frames, world.device, progress)
    fallen = int(world.terminated.sum().item())
    return {
        "env_steps_per_s": frames * num_envs / elapsed,
        "num_envs": num_envs,
        "frames": frames,
        "device": str(world.device),
        "device_name": world.device.name,
        "substeps": config.substeps,
        "physics_hz": CONTROL_HZ * config.substeps,
        "solver": config.solver,
        "cuda_graph": world.graph is not None,
        "build_s": world.times.build_s,
        "first_step_s": world.times.first_step_s,
        "elapsed_s": elapsed,
        "terminated_at_end": fallen,
        "warp": wp.config.version,
    }
