"""Environment-step benchmark: the whole RACon control step against the bare world step, same call.

`python kernels/bench_env.py --device cuda:0 --num-envs 4096` prints one JSON line per N and a
table last. "env" is :meth:`RaconEnv.step` plus what the runner calls around it every step
(controller observation, and at every 14th step the retrieval decision with random retriever
log-weights), with random controller actions: everything a training step costs apart from the
policies and the discriminator. "world" is :meth:`CharacterWorld.step` alone on the
environment's own world, so the ratio env / world is what the environment adds. Launches per step
count Warp launches outside the physics substeps and the torch operators that compute (each
one or more CUDA kernel launches on a GPU), measured on 14 steps with the profiler, off the timed
loop.
"""

from __future__ import annotations

import argparse
import json
import time

import torch
import warp as wp

VIEW_OPS = frozenset(
    "aten::" + name for name in (
        "select", "slice", "unsqueeze", "squeeze", "unbind", "view", "expand", "expand_as", "alias", "as_strided", "reshape",
        "lift_fresh", "detach", "t", "transpose", "permute", "contiguous", "as_tensor", "empty", "to", "_to_copy",
    )
)  # fmt: skip
"""torch operators that make no kernel when no copy is needed (views, no-op conversions)."""


def _count_launches(env, actions: torch.Tensor, steps: int) -> dict:
    """Per environment step (averaged over ``steps`` steps, one of them a retrieval decision):
    Warp launches outside the physics substeps (on CUDA the substeps are one graph launch; on CPU
    MuJoCo-Warp launches a few hundred kernels a step, counted apart), and top-level torch
    operators that compute (views and no-op conversions excluded)."""
    from torch.profiler import ProfilerActivity, profile

    counts = {"warp": 0, "physics": 0}
    launch, world_step = wp.launch, env.world.step
    in_physics = [False]

    def counting_launch(*args, **kwargs):
        counts["physics" if in_physics[0] else "warp"] += 1
        return launch(*args, **kwargs)

    def counting_world_step():
        in_physics[0] = True
        try:
            world_step()
        finally:
            in_physics[0] = False

    wp.launch, env.world.step = counting_launch, counting_world_step
    try:
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for t in range(steps):
                _step(env, actions, t)
    finally:
        wp.launch, env.world.step = launch, world_step
    # top-level aten calls only: a composite op (e.g. aten::where -> aten::where.self) counts once
    events = [
        e
        for e in prof.events()
        if e.name.startswith("aten::") and (e.cpu_parent is None or not e.cpu_parent.name.startswith("aten::"))
    ]
    torch_ops = sum(e.name not in VIEW_OPS for e in events)
    return {
        "warp_launches_per_step": counts["warp"] / steps, "physics_launches_per_step": counts["physics"] / steps,
        "torch_ops_per_step": torch_ops / steps,
    }  # fmt: skip


def _step(env, actions: torch.Tensor, t: int) -> None:
    if t % env.interval == 0:
        env.decision_obs()
        env.retrieve(torch.randn(env.num_envs, env.num_retriever_actions, device=actions.device))
    env.controller_obs()
    env.step(actions)


def bench_env(num_envs: int, device: str, steps: int, databases: list[str], capture_step: bool = False) -> dict:
    from racon_warp.learning.configs import get_config
    from racon_warp.motion.registry import resolve_databases
    from racon_warp.task.env import RaconEnv

    t0 = time.perf_counter()
    env = RaconEnv(
        get_config("racon").env,
        resolve_databases(databases),
        num_envs,
        device=device,
        seed=0,
        capture_step=capture_step,
    )
    build_s = time.perf_counter() - t0
    dev = torch.device(env.torch_device)
    actions = 0.3 * torch.randn(num_envs, env.num_actions, device=dev)
    sync = (lambda: torch.cuda.synchronize(dev)) if dev.type == "cuda" else (lambda: None)
    with torch.inference_mode():
        for t in range(2 * env.interval):  # warm-up: compiles, caches, first decisions
            _step(env, actions, t)
        sync()
        t0 = time.perf_counter()
        for t in range(steps):
            _step(env, actions, t)
        sync()
        env_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(steps):
            env.world.step()
        sync()
        world_s = time.perf_counter() - t0
        launches = _count_launches(env, actions, env.interval)
    return {
        "num_envs": num_envs, "device": str(dev), "device_name": env.world.device.name, "steps": steps,
        "env_steps_per_s": steps * num_envs / env_s, "world_steps_per_s": steps * num_envs / world_s,
        "env_over_world": world_s / env_s, "build_s": build_s, "capture_step": env.capture_step, **launches,
    }  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu", help="cpu or cuda:N")
    p.add_argument("--num-envs", type=int, nargs="+", default=[16], help="environment counts to measure")
    p.add_argument(
        "--steps", type=int, default=140, help="timed control steps per count (a multiple of 14 keeps decisions even)"
    )
    p.add_argument(
        "--databases", nargs="+", default=["locomotion", "cartwheel"], help="training databases (names or .npz)"
    )
    p.add_argument(
        "--capture-step", action="store_true", help="also measure the whole step captured as one CUDA graph (CUDA only)"
    )
    args = p.parse_args()
    from racon_warp.warp_setup import init_warp

    init_warp()
    rows = []
    for n in args.num_envs:
        for capture in (False, True) if args.capture_step else (False,):
            row = bench_env(n, args.device, args.steps, args.databases, capture)
            rows.append(row)
            print(json.dumps(row), flush=True)
    print(
        f"{'N':>7} {'graph':>5} {'env steps/s':>12} {'world steps/s':>14} {'env/world':>9} {'warp launches':>13} {'torch ops':>9}  ({rows[0]['device_name']})"
    )
    for r in rows:
        print(
            f"{r['num_envs']:>7} {'yes' if r['capture_step'] else 'no':>5} {r['env_steps_per_s']:>12,.0f} {r['world_steps_per_s']:>14,.0f} "
            f"{r['env_over_world']:>9.2f} {r['warp_launches_per_step']:>13.1f} {r['torch_ops_per_step']:>9.1f}"
        )


if __name__ == "__main__":
    main()
