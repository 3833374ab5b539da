"""``racon train`` and ``racon export policy``."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from ..console import CompileNotice, LazyBar, non_negative_float, non_negative_int, positive_int

CONFIG_NAMES = ("racon", "racon-fixed-retriever", "racon-no-ragail", "amp", "drecon")
"""The names of :data:`racon_warp.learning.configs.CONFIGS` (a test keeps the two equal), known
here without importing torch so that ``racon train --help`` stays quick."""


def _init_distributed(device: str) -> tuple[int, int, str]:
    """Under torchrun: join the process group (NCCL on CUDA, gloo on CPU); one GPU per rank."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, device
    import torch

    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device.startswith("cuda"):
        device = f"cuda:{local}"
        torch.cuda.set_device(local)
    torch.distributed.init_process_group(backend="nccl" if device.startswith("cuda") else "gloo")
    return torch.distributed.get_rank(), world, device


def cmd_train(args) -> int:

    from ..motion.registry import resolve_databases
    from ..sim.world import resolve_device
    from .checkpoint import latest_checkpoint, load_checkpoint, retrieval_stats
    from .configs import get_config
    from ..sim.env import RaconEnv
    from .runner import HierarchicalRunner, parameter_checksum

    # Everything checkable is checked before any simulation starts.
    config = get_config(args.config)
    changes = {}
    if args.steps_per_iteration:
        changes["steps_per_iteration"] = args.steps_per_iteration
    if args.databases:
        changes["train_databases"] = tuple(args.databases)
    if args.database_weights:
        changes["database_weights"] = tuple(args.database_weights)
    config = config.replace(seed=args.seed, **changes)
    key_stats = None
    if args.resume and Path(args.resume).is_dir():  # a run folder: its newest complete checkpoint
        found = latest_checkpoint(args.resume, expect_config=config.name)
        if found is None:
            raise FileNotFoundError(f"no loadable checkpoint of config {config.name!r} in {args.resume}")
        args.resume = str(found)
    if args.resume:
        ckpt = load_checkpoint(args.resume, expect_config=config.name)
        # continue with the checkpoint's retrieval normalisation: its weights were learned in it
        key_stats = retrieval_stats(ckpt)
    for db in config.train_databases:
        if db.endswith(".npz") and not Path(db).is_file():
            raise FileNotFoundError(f"training database not found on disk: {db}")
    resolve_device(args.device)
    rank, world, device = _init_distributed(args.device)
    notice = CompileNotice(enabled=rank == 0 and not args.quiet).start()
    databases = resolve_databases(config.train_databases)
    env = RaconEnv(config, databases, args.num_envs, device, seed=args.seed + 1000 * rank, key_stats=key_stats)
    torch_device = str(env.torch_device)
    runner = HierarchicalRunner(config, env, args.out, device=torch_device, time_env=args.time_env)
    if args.resume:
        runner.load(args.resume)
    start = runner.iteration
    bar = LazyBar(args.iterations, f"train {config.name}", "it", enabled=rank == 0 and not args.quiet, notice=notice)

    def progress(it, stats):
        bar.update(1, steps_s=f"{stats['perf/env_steps_per_s']:.0f}", r_g=f"{stats.get('reward/r_g', 0):.2f}")
        if args.log_checksums:
            sums = {"controller": parameter_checksum(runner.controller.get_policy())}
            if runner.retriever is not None:
                sums["retriever"] = parameter_checksum(runner.retriever.get_policy())
            if runner.discriminator is not None:
                sums["discriminator"] = parameter_checksum(runner.discriminator)
            # one write per line: ranks share stdout, and print() writes the newline separately
            sys.stdout.write(json.dumps({"rank": rank, "iteration": it, "checksums": sums}) + "\n")
            sys.stdout.flush()

    limit = args.time_limit_min * 60 if args.time_limit_min else None
    runner.learn(args.iterations, progress=progress, checkpoint_every=args.checkpoint_every, time_limit_s=limit)
    bar.close()
    notice.stop()
    if rank == 0:
        s = runner.stats
        print(
            f"{config.name}: iterations {start + 1}-{runner.iteration} on {world} process(es), N={args.num_envs} per process; "
            f"{s['perf/env_steps_per_s']:.0f} env-steps/s end to end, {s['perf/env_only_steps_per_s']:.0f} with learning excluded; "
            f"checkpoint {Path(args.out) / 'model_last.pt'}"
        )
    if world > 1:
        import torch

        torch.distributed.destroy_process_group()
    return 0


def cmd_export(args) -> int:
    from .runner import export_policies

    for path in export_policies(args.checkpoint, args.out, onnx=not args.no_onnx):
        print(path)
    return 0


def add_train_parsers(sub, formatter):
    """Add ``racon train`` and ``racon export policy``; returns the ``export`` subparsers, to
    which :func:`racon_warp.export.cli.add_play_parsers` adds ``usd`` and ``video``."""
    train = sub.add_parser(
        "train",
        help="train the retriever, controller and discriminator (or a baseline)",
        description="Train with rsl-rl PPO. Configurations: " + ", ".join(CONFIG_NAMES) + ". Logs go to OUT/tensorboard, "
        "checkpoints to OUT/model_*.pt. Under torchrun each process runs its own environments.\n\n"
        "Example: racon train --config racon --num-envs 4096 --device cuda:0 --iterations 1000 --out runs/racon",
        formatter_class=formatter,
    )
    train.add_argument("--config", default="racon", metavar="NAME", help="configuration: " + ", ".join(CONFIG_NAMES))
    train.add_argument("--num-envs", type=positive_int, default=16, help="environments per process")
    train.add_argument("--device", default="cpu", help="Warp/torch device")
    train.add_argument("--iterations", type=positive_int, default=10, help="learning iterations to run")
    train.add_argument("--out", required=True, help="output folder (logs, checkpoints)")
    train.add_argument("--resume", help="checkpoint to continue from (its iteration count continues), or a run folder: its newest checkpoint that loads")
    train.add_argument("--databases", nargs="+", metavar="NAME_OR_NPZ", help="training databases (default: the config's)")
    train.add_argument("--steps-per-iteration", type=non_negative_int, default=0, help="rollout length; 0 (the default) keeps the config's")
    train.add_argument("--checkpoint-every", type=positive_int, default=50, help="iterations between checkpoints")
    train.add_argument("--time-limit-min", type=non_negative_float, default=0, help="stop (and save) after this many minutes of training; 0 (the default): no limit")
    train.add_argument("--database-weights", type=non_negative_float, nargs="+", metavar="W", help="probability weights of the training databases (default: equal)")
    train.add_argument("--seed", type=int, default=0, help="seed of the environments and networks (rank r adds 1000 r)")
    train.add_argument("--quiet", action="store_true", help="no progress bar")
    train.add_argument("--time-env", action="store_true", help="synchronise around environment steps to time them apart from learning (benchmarks)")
    train.add_argument("--log-checksums", action="store_true", help="print each rank's controller parameter checksum per iteration")
    train.set_defaults(func=cmd_train)

    export = sub.add_parser("export", help="export trained policies", formatter_class=formatter)
    export_sub = export.add_subparsers(dest="export_what", metavar="WHAT", required=True)
    policy = export_sub.add_parser("policy", help="TorchScript and ONNX of the controller and retriever", formatter_class=formatter)
    policy.add_argument("checkpoint", help="a model_*.pt from racon train")
    policy.add_argument("--out", required=True, help="output folder")
    policy.add_argument("--no-onnx", action="store_true", help="TorchScript only")
    policy.set_defaults(func=cmd_export)
    return export_sub
