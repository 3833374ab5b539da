"""How far characters drift from their retrieved reference before they fall: the figures behind
the default of ``EnvConfig.reference_termination_m`` (early termination on the reference).

N characters on ``locomotion`` with the fixed retrieval weights, PD targets = reference + noise
(``--noise`` rad, zero mean: the untrained controller's exploration), no early termination.
Prints the mean episode length at a fall and the distribution of the mean key-body distance to
the reference s_retr(t+1) over every step (the steps right after a reset included), and the share
of steps beyond a few thresholds.

    python kernels/reference_drift.py --device cpu --num-envs 64 --steps 140
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--steps", type=int, default=140)
    p.add_argument("--noise", type=float, default=0.2, help="std of the PD-target noise [rad]")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()

    from racon_warp.warp_setup import init_warp

    init_warp()
    from racon_warp.learning.configs import get_config
    from racon_warp.motion.registry import resolve_databases
    from racon_warp.task.env import RaconEnv

    cfg = get_config("racon").with_env(reference_termination_m=0.0, randomize_episode_start=False).env
    env = RaconEnv(cfg, resolve_databases(["locomotion"]), args.num_envs, args.device, seed=args.seed)
    gen = torch.Generator(device=env.torch_device).manual_seed(args.seed)
    distances, fall_lengths = [], []
    for t in range(args.steps):
        if t % env.interval == 0:
            env.retrieve(None)
        noise = torch.randn(args.num_envs, env.num_actions, generator=gen, device=env.torch_device)
        _, _, dones, extras = env.step(noise * (args.noise / cfg.action_scale))
        fall_lengths += extras["episode_length"][extras["fell"]].tolist()
        distances.append(env.reference_distance().cpu())
    d = torch.stack(distances).flatten().numpy()
    print(f"{args.num_envs} characters x {args.steps} steps on {args.device}, PD-target noise {args.noise} rad")
    print(
        f"falls: {len(fall_lengths)}, mean episode length at a fall {np.mean(fall_lengths) / 30:.2f} s"
        if fall_lengths
        else "falls: 0"
    )
    print(
        "mean key-body distance to the reference [m]: "
        + ", ".join(f"p{q} {np.percentile(d, q):.3f}" for q in (50, 90, 99))
    )
    print("share of steps beyond: " + ", ".join(f"{x} m {np.mean(d > x):.3f}" for x in (0.3, 0.5, 0.8)))


if __name__ == "__main__":
    main()
