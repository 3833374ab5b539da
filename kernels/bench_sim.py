"""Simulation benchmark: our CharacterWorld against a bare Newton loop on the same humanoid.

`python kernels/bench_sim.py --device cuda:0 --num-envs 1024 4096 16384` prints one JSON line per
(kind, N): kind "world" is `racon bench sim`'s measurement, kind "bare" steps the same MJCF with
Newton's example-style captured loop (no termination kernel, no torch views, constant targets).
"""

import argparse
import json
import time

import warp as wp

from racon_warp.character import ASSET_PATH
from racon_warp.constants import CONTROL_HZ
from racon_warp.sim import WorldConfig
from racon_warp.sim.bench import bench_sim


def bare_newton(num_envs: int, device: str, frames: int, substeps: int = 4) -> dict:
    import newton

    character = newton.ModelBuilder()
    character.add_mjcf(str(ASSET_PATH), floating=True, enable_self_collisions=False)
    scene = newton.ModelBuilder()
    scene.replicate(character, num_envs)
    scene.add_ground_plane()
    model = scene.finalize(device=device)
    solver = newton.solvers.SolverMuJoCo(model)
    s0, s1, control = model.state(), model.state(), model.control()
    newton.eval_fk(model, model.joint_q, model.joint_qd, s0)
    dt = 1.0 / CONTROL_HZ / substeps

    def simulate():
        nonlocal s0, s1
        for _ in range(substeps):
            s0.clear_forces()
            solver.step(s0, s1, control, None, dt)
            s0, s1 = s1, s0

    simulate()
    graph = None
    if wp.get_device(device).is_cuda:
        with wp.ScopedCapture(device=device) as cap:
            simulate()
        graph = cap.graph
    wp.synchronize_device(device)
    t0 = time.perf_counter()
    for _ in range(frames):
        wp.capture_launch(graph) if graph else simulate()
    wp.synchronize_device(device)
    return {"kind": "bare", "num_envs": num_envs, "env_steps_per_s": frames * num_envs / (time.perf_counter() - t0), "device_name": wp.get_device(device).name}


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--device", default="cpu")
    p.add_argument("--num-envs", type=int, nargs="+", default=[16])
    p.add_argument("--frames", type=int, default=300)
    args = p.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    for n in args.num_envs:
        r = bench_sim(WorldConfig(), n, args.device, args.frames)
        print(json.dumps({"kind": "world", **r}), flush=True)
        print(json.dumps(bare_newton(n, args.device, args.frames)), flush=True)
