"""Simulation benchmark: our CharacterWorld against a bare Newton loop on the same humanoid.

`python kernels/bench_sim.py --device cuda:0 --num-envs 1024 4096 16384` prints, per N, one JSON
line per kind and one "ratio" line, all from this process and this card:

- "world": `racon bench sim`'s measurement (our world: termination and velocity views included);
- "bare": the same MJCF stepped by Newton's example-style captured loop (no world, no views),
  with the same solver sizes (njmax, nconmax), start pose, substeps and random targets, so the
  ratio world / bare is the world's own overhead;
- "bare_default": the bare loop with Newton's default solver sizes, to show what those cost;
- "ratio": world / bare and world / bare_default.
"""

import argparse
import json

import torch
import warp as wp

from racon_warp.character import ASSET_PATH
from racon_warp.sim import WorldConfig
from racon_warp.sim.bench import RandomTargets, bench_sim, timed_frames
from racon_warp.warp_setup import init_warp


def bare_newton(
    config: WorldConfig, n: int, device: str, frames: int, seed: int = 0, solver_sizes: bool = True
) -> dict:
    """Bare Newton + MuJoCo-Warp: ``n`` of ``config``'s humanoids at its rates on ``device``;
    ``solver_sizes``: the world's njmax / nconmax (else Newton's defaults)."""
    import newton

    from racon_warp.character import load_skeleton

    character = newton.ModelBuilder()
    character.add_mjcf(str(ASSET_PATH), floating=True, enable_self_collisions=False)
    scene = newton.ModelBuilder()
    scene.replicate(character, n)
    scene.add_ground_plane()
    model = scene.finalize(device=device)
    sizes = dict(njmax=config.max_constraints, nconmax=config.max_contacts) if solver_sizes else {}
    solver = newton.solvers.SolverMuJoCo(model, use_mujoco_cpu=False, **sizes)
    s0, s1, control = model.state(), model.state(), model.control()
    skel = load_skeleton()
    q = wp.to_torch(s0.joint_q).view(n, -1)
    q.zero_()
    q[:, 2], q[:, 6] = skel.rest_root_height, 1.0  # the world's rest pose: standing, identity rotation
    newton.eval_fk(model, s0.joint_q, s0.joint_qd, s0)
    targets = wp.to_torch(control.joint_target_q).view(n, -1)[:, 7:]
    targets.copy_(q[:, 7:])
    dt = config.physics_dt

    def simulate():
        nonlocal s0, s1
        for _ in range(config.substeps):
            s0.clear_forces()
            solver.step(s0, s1, control, None, dt)
            s0, s1 = s1, s0

    simulate()
    graph = None
    if wp.get_device(device).is_cuda:
        with wp.ScopedCapture(device=device) as cap:
            simulate()
        graph = cap.graph
    step = (lambda: wp.capture_launch(graph)) if graph is not None else simulate
    draw = RandomTargets(skel, n, targets.device, seed)
    elapsed = timed_frames(step, targets, draw, frames, device)
    return {
        "kind": "bare" if solver_sizes else "bare_default",
        "num_envs": n,
        "env_steps_per_s": frames * n / elapsed,
        "njmax": int(solver.mjw_data.njmax),
        "naconmax": int(solver.mjw_data.naconmax),
        "cuda_graph": graph is not None,
        "device_name": wp.get_device(device).name,
    }


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--num-envs", type=int, nargs="+", default=[16])
    p.add_argument("--frames", type=int, default=300)
    args = p.parse_args()
    init_warp()  # quiet, forward-only kernels (shorter first compilation), as the CLI
    print(
        json.dumps(
            {
                "kind": "versions",
                "warp": wp.config.version,
                "torch": torch.__version__,
                "device_name": wp.get_device(args.device).name,
            }
        ),
        flush=True,
    )
    for n in args.num_envs:
        config = WorldConfig()
        world = {"kind": "world", **bench_sim(config, n, args.device, args.frames)}
        print(json.dumps(world), flush=True)
        bare = bare_newton(config, n, args.device, args.frames)
        print(json.dumps(bare), flush=True)
        default = bare_newton(config, n, args.device, args.frames, solver_sizes=False)
        print(json.dumps(default), flush=True)
        ratio = {
            "kind": "ratio", "num_envs": n, "device_name": bare["device_name"],
            "world_over_bare": world["env_steps_per_s"] / bare["env_steps_per_s"],
            "world_over_bare_default": world["env_steps_per_s"] / default["env_steps_per_s"],
        }  # fmt: skip
        print(json.dumps(ratio), flush=True)
