"""Throughput benchmark of the character world: random PD targets, F control frames, N worlds."""

from __future__ import annotations

import time

import torch
import warp as wp

from ..constants import CONTROL_HZ
from .world import CharacterWorld, WorldConfig


def bench_sim(config: WorldConfig, num_envs: int, device: str, frames: int, seed: int = 0, progress=None) -> dict:
    """Build a world of ``num_envs`` characters on ``device``, step ``frames`` control frames with
    random targets, return the figures.

    Random targets are drawn inside the joint limits once per frame on the device, so the
    timing covers what training pays per step apart from the policy. Timing excludes the
    build and the first (compiling) step.
    """
    if frames <= 0:
        raise ValueError(f"frames must be > 0, got {frames}")
    world = CharacterWorld(config, num_envs, device)
    skel = world.skeleton
    dev = world.targets.device
    gen = torch.Generator(device=dev).manual_seed(seed)
    lower = torch.as_tensor(skel.dof_lower, device=dev)
    upper = torch.as_tensor(skel.dof_upper, device=dev)
    ids = torch.arange(num_envs, device=dev)
    world.reset(ids, *world.rest_pose(num_envs))
    fallen = 0
    wp.synchronize_device(world.device)
    t0 = time.perf_counter()
    for i in range(frames):
        u = torch.rand(num_envs, skel.num_dofs, generator=gen, device=dev)
        # Small excursions around the rest pose keep the characters standing for a while.
        world.targets.copy_(0.25 * (lower + u * (upper - lower)))
        world.step()
        if progress is not None:
            progress(i)
    wp.synchronize_device(world.device)
    elapsed = time.perf_counter() - t0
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
