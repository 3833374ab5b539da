"""``racon train``: one run of a configuration, from scratch or resumed."""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import time
from pathlib import Path

from ..constants import SEED_STRIDE_PER_RANK
from ..errors import RaconError
from ..options import Metric, Solver, choices
from .console import (
    CompileNotice,
    LazyBar,
    device_name,
    non_negative_float,
    positive_int,
)
from .inputs import check_checkpoint_path, check_databases
from .signals import StopRequest

log = logging.getLogger(__name__)

CONFIG_NAMES = ("racon", "racon-fixed-retriever", "racon-no-ragail", "amp", "drecon", "ase-llc", "ase")
"""The names of :data:`racon_warp.learning.configs.CONFIGS` (a test keeps the two equal), known
here without importing torch so that ``racon train --help`` stays quick."""


def _seconds_since_process_start() -> float | None:
    """Wall time since this process started [s] (Linux: from /proc), None where unknown; the
    interpreter's start and the imports count, which a timer started in ``main`` would miss."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = int(f.read().rsplit(")", 1)[1].split()[19])  # field 22, starttime
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return uptime - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        return None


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


def config_from_args(args):
    """The :class:`~racon_warp.learning.configs.TrainConfig` of a ``racon train`` command line:
    the named configuration, then the dedicated flags, then every ``--set KEY=VALUE`` in order
    (the last word wins)."""
    from ..learning.configs import TrainConfig, apply_overrides, from_dict, get_config

    tree = get_config(args.config).to_dict()
    tree["seed"] = args.seed
    flags = {
        ("env", "databases", "names"): args.databases, ("env", "databases", "weights"): args.database_weights,
        ("env", "world", "substeps"): args.substeps, ("env", "world", "solver"): args.solver,
        ("env", "retrieval", "metric"): args.retrieval_metric, ("steps_per_iteration",): args.steps_per_iteration,
    }  # fmt: skip
    for path, value in flags.items():
        if value is not None:
            node = tree
            for key in path[:-1]:
                node = node[key]
            node[path[-1]] = value
    if args.databases and not args.database_weights:
        tree["env"]["databases"]["weights"] = None  # the config's weights were for its own databases
    return apply_overrides(from_dict(TrainConfig, tree), args.set or ())


def _claim_run_folder(out: Path, resume: str | None, overwrite: bool) -> list[Path]:
    """Refuse to write a run into a folder that holds another run's checkpoints or log, unless
    this run continues that one (``--resume OUT`` or a checkpoint inside it) or ``--overwrite``
    says to replace it. Returns the files the new run replaces (its checkpoints, log and
    TensorBoard events; [] when there are none or the run continues): they are deleted by
    :func:`_clear_run_folder` once every other check has passed, so that a mistyped command
    leaves them intact. Checkpoint pruning then only ever touches this run's files."""
    from ..learning.checkpoint import checkpoint_iteration, run_files

    if out.exists() and not out.is_dir():
        raise RaconError(f"--out {out} exists and is not a folder")
    previous = run_files(out)
    if not previous:
        return []
    if resume is not None:
        r = Path(resume).resolve()
        if r == out.resolve():
            return []  # continuing the run that is there, from its newest checkpoint
        if r.parent == out.resolve():
            at = checkpoint_iteration(r)  # model_last.pt (-1) is the run's newest by definition
            newer = [p.name for p in previous if at >= 0 and checkpoint_iteration(p) > at]
            if not newer or overwrite:
                return []  # continuing it (with --overwrite: from an earlier point, its later checkpoints pruned as the run goes)
            raise RaconError(
                f"--resume {resume} is older than {', '.join(newer[:3])} in the same run, which pruning would remove as the run goes on; "
                f"pass --resume {out} for its newest, or --overwrite to continue from this point anyway"
            )  # fmt: skip
    if not overwrite:
        names = ", ".join(p.name for p in previous[:4]) + (", ..." if len(previous) > 4 else "")
        raise RaconError(
            f"--out {out} holds another run ({names}); pass --resume {out} to continue it, or --overwrite to replace it"
        )
    events = out / "tensorboard"
    return previous + (sorted(events.glob("events.out.tfevents.*")) if events.is_dir() else [])


def _clear_run_folder(out: Path, files: list[Path], rank: int, world: int) -> None:
    """Delete what :func:`_claim_run_folder` returned: on rank 0 only, the other ranks waiting."""
    if files and rank == 0:
        for p in files:
            p.unlink(missing_ok=True)
        log.info("--overwrite: removed the previous run's %d files from %s", len(files), out)
    if files and world > 1:
        import torch

        torch.distributed.barrier()


def _config_name(text: str) -> str:
    """argparse type of ``--config``: one of :data:`CONFIG_NAMES`, checked before torch loads."""
    if text not in CONFIG_NAMES:
        raise argparse.ArgumentTypeError(f"unknown config {text!r}; choose one of {', '.join(CONFIG_NAMES)}")
    return text


def _starts_a_run(resume: str | None, out: str | None) -> bool:
    """``--resume OUT`` where OUT holds no checkpoint yet: the run starts there (so that one
    command, run again, continues its run; any other --resume must name a checkpoint)."""
    return (
        resume is not None
        and out is not None
        and Path(resume).resolve() == Path(out).resolve()
        and not any(Path(out).glob("model_*.pt"))
    )


def _check_train_inputs(args) -> None:
    """Before Warp and torch start: the checkpoints to resume or start from, and --databases."""
    for source in (args.init_from, None if _starts_a_run(args.resume, args.out) else args.resume):
        if source is not None:
            check_checkpoint_path(source)
    check_databases(args.databases, "--databases")


def cmd_train(args) -> int:
    # Everything checkable is checked before any simulation starts; what needs no torch, before
    # torch loads (the configurations import it)
    from ..motion.registry import DatabaseRef

    for name in args.databases or ():
        DatabaseRef.parse(name).check("--databases: ")
    config = config_from_args(args)
    if args.show_config:
        print(json.dumps(config.to_dict(), indent=2))
        return 0
    if not args.out:
        raise RaconError("the following arguments are required: --out (the folder of logs and checkpoints)")
    if not config.learn_controller and not (args.init_from or args.resume):
        source = "an ase-llc run (racon train --config ase-llc)" if config.skills is not None else "another run"
        raise RaconError(
            f"config {config.name!r} keeps its controller frozen: pass --init-from the checkpoint of {source} whose controller it drives"
        )
    if _starts_a_run(args.resume, args.out):
        log.info("--resume %s: no run there yet, starting one", args.out)
        args.resume = None
    replaced = _claim_run_folder(Path(args.out), args.resume, args.overwrite)
    for name in config.env.databases.names:
        DatabaseRef.parse(name).check("--databases: ")
    t0 = time.perf_counter()

    import newton  # noqa: F401 (the world imports it; here its import time counts with the others)
    import torch

    from ..learning.checkpoint import retrieval_stats
    from ..learning.learners import open_run
    from ..learning.policy import open_checkpoint
    from ..learning.trainer import Trainer, parameter_checksum
    from ..motion.registry import resolve_databases
    from ..sim.world import resolve_device

    if args.resume and args.init_from:
        raise RaconError(
            "--resume continues a run, --init-from starts one from another run's networks: give one of them"
        )
    # the checkpoint is read once (a run folder: its newest), and everything below takes what was read
    source = None
    if args.init_from:
        source = open_checkpoint(args.init_from)
    if args.resume:
        source = open_checkpoint(args.resume, expect_config=config.name)
    # a run from a checkpoint keeps its retrieval normalisation: its weights were learned in it
    key_stats = None if source is None else retrieval_stats(source.checkpoint)
    resolve_device(args.device)
    rank, world, device = _init_distributed(args.device)
    notice = CompileNotice(enabled=rank == 0 and not args.quiet).start()
    t_imports = time.perf_counter()
    databases = resolve_databases(config.env.databases.names)
    t_databases = time.perf_counter()
    env, learners = open_run(
        config,
        args.num_envs,
        device,
        databases=databases,
        key_stats=key_stats,
        capture_step=args.capture_step,
        rank=rank,
    )
    t_env = time.perf_counter()
    runner = Trainer(learners, env, args.out, device=str(env.torch_device), time_env=args.time_env)
    if args.resume:
        runner.checkpoints.load_state(source.checkpoint, where=str(source.path))
    if args.init_from:
        taken = runner.checkpoints.init_from(source.checkpoint, str(source.path))
        if rank == 0:
            log.info("networks from %s: %s; iteration count from 0", source.path, ", ".join(taken))
    _clear_run_folder(Path(args.out), replaced, rank, world)  # everything checked and loaded: the old run goes now
    if rank == 0:
        w = env.world.times
        log.info(
            "set up in %.1f s: imports and devices %.1f s, databases %.1f s, environment %.1f s (world build %.1f s with %.1f s of kernel preload, "
            "first step %.1f s with %.1f s of step-kernel preload), learners %.1f s",
            time.perf_counter() - t0, t_imports - t0, t_databases - t_imports, t_env - t_databases, w.build_s, w.preload_s, w.first_step_s,
            w.step_preload_s, time.perf_counter() - t_env,
        )  # fmt: skip
    start = runner.iteration
    bar = LazyBar(args.iterations, f"train {config.name}", "it", enabled=rank == 0 and not args.quiet, notice=notice)

    def progress(it, stats):
        if it == start + 1 and rank == 0:
            since_start = _seconds_since_process_start()
            log.info(
                "first iteration done %s after the process started (%.1f s since the set-up began)",
                "?" if since_start is None else f"{since_start:.1f} s", time.perf_counter() - t0,
            )  # fmt: skip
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
    # Ctrl-C or SIGTERM (a scheduler's notice, a preempted machine): the iteration in progress ends,
    # model_last.pt is saved, and the run can be resumed from it; a second one (cli/signals.py) stops
    # at once, unsaved. torchrun kills its workers TORCH_ELASTIC_SHUTDOWN_TIMEOUT s (30) after it
    # forwards a signal: an iteration and a save must fit in that, or raise it
    with StopRequest(
        notice="the iteration in progress ends, then model_last.pt is saved (again, a second later or more: stop now, unsaved)"
    ) as stop:
        stopped = runner.learn(
            args.iterations, progress=progress, checkpoint_every=args.checkpoint_every, time_limit_s=limit,
            should_stop=stop.is_set,
        )  # fmt: skip
    bar.close()
    notice.stop()
    last = Path(args.out) / "model_last.pt"
    if rank == 0:
        s = runner.stats
        ran = (
            f"iterations {start + 1}-{runner.iteration} on {world} process(es), N={args.num_envs} per process; "
            f"{s['perf/env_steps_per_s']:.0f} env-steps/s end to end, {s['perf/env_only_steps_per_s']:.0f} with learning excluded"
            if runner.iteration > start else f"no iteration ran (stopped before iteration {start + 1})"
        )  # fmt: skip
        print(f"{config.name}: {ran}; checkpoint {last}")
        if stopped == "stop requested":
            log.info(
                "%s: stopped after iteration %d; continue with --resume %s",
                stop.requested or "another rank's signal",
                runner.iteration,
                last,
            )
    if world > 1:
        torch.distributed.destroy_process_group()
    if stopped == "stop requested":
        return 128 + int(getattr(signal, stop.requested or "SIGTERM"))  # as a shell reports a signal: 130, 143
    return 0


def add_train_parser(sub, formatter) -> None:
    train = sub.add_parser(
        "train",
        help="train the retriever, controller and discriminator (or a baseline)",
        description="Train with rsl-rl PPO. Configurations: "
        + ", ".join(CONFIG_NAMES)
        + ". Logs go to OUT/tensorboard, "
        "checkpoints to OUT/model_*.pt. Under torchrun each process runs its own environments.\n"
        "Ctrl-C or SIGTERM ends the iteration in progress and saves OUT/model_last.pt to --resume from "
        "(exit status 130 or 143); another one more than a second later stops at once, unsaved (130).\n\n"
        "The run's configuration is the named one, then the flags below, then each --set in order.\n"
        "--show-config prints the result (every key --set can reach) and exits.\n\n"
        "Examples:\n"
        "  racon train --config racon --num-envs 4096 --device cuda:0 --iterations 1000 --out runs/racon\n"
        "  racon train --config drecon --retrieval-metric weighted --substeps 8 --out runs/drecon-w\n"
        "  racon train --set controller.learning_rate=1e-4 --set controller.hidden_dims=[512,256] --out runs/small\n"
        "  racon train --config racon-fixed-retriever --set env.retrieval.fixed_weights='{\"head_z\": 2}' --show-config\n"
        "  racon train --config ase-llc --out runs/ase-llc, then racon train --config ase --init-from runs/ase-llc --out runs/ase",
        formatter_class=formatter,
    )
    train.add_argument(
        "--config", type=_config_name, default="racon", metavar="NAME", help="configuration: " + ", ".join(CONFIG_NAMES)
    )
    train.add_argument("--num-envs", type=positive_int, default=16, help="environments per process")
    train.add_argument("--device", type=device_name, default="cpu", help="Warp/torch device")
    train.add_argument("--iterations", type=positive_int, default=10, help="learning iterations to run")
    train.add_argument("--out", help="output folder (logs, checkpoints); required unless --show-config")
    train.add_argument(
        "--init-from", metavar="CKPT_OR_DIR",
        help="start from another run's networks (any configuration: e.g. racon-fixed-retriever before racon, ase-llc before ase): "
        "the controller, the discriminator and the retriever where both configurations have them, with their normalisers, and its "
        "retrieval statistics; new optimisers, environments and iteration count",
    )  # fmt: skip
    train.add_argument(
        "--overwrite",
        action="store_true",
        help="start anew in an --out folder that holds another run (its checkpoints, metrics.jsonl and TensorBoard events are deleted); without it such a folder is refused unless --resume continues that run",
    )
    train.add_argument(
        "--resume",
        help="checkpoint to continue from (its iteration count continues), or a run folder: its newest checkpoint that loads; --resume OUT continues the run in OUT, or starts it there if OUT holds none",
    )
    train.add_argument(
        "--databases",
        nargs="+",
        metavar="NAME_OR_NPZ",
        help="training databases (a name, a .npz file or a folder of motion files), env.databases.names (default: the config's)",
    )
    train.add_argument(
        "--steps-per-iteration",
        type=positive_int,
        help="rollout length in control steps, a multiple of 14 (default: the config's)",
    )
    train.add_argument("--checkpoint-every", type=positive_int, default=50, help="iterations between checkpoints")
    train.add_argument(
        "--time-limit-min",
        type=non_negative_float,
        default=0,
        help="stop (and save) after this many minutes of training; 0 (the default): no limit",
    )
    train.add_argument(
        "--database-weights",
        type=non_negative_float,
        nargs="+",
        metavar="W",
        help="probability weights of the training databases, env.databases.weights (default: the config's, equal)",
    )
    train.add_argument(
        "--substeps",
        type=positive_int,
        help="physics steps per 30 Hz control step, env.world.substeps (default: the config's, 4)",
    )
    train.add_argument(
        "--solver", choices=choices(Solver), help="Newton solver, env.world.solver (default: the config's, mujoco-warp)"
    )
    train.add_argument(
        "--retrieval-metric",
        choices=choices(Metric),
        help="env.retrieval.metric: literal compares w*q with the keys (the paper's), weighted sums w(q-k)^2 (default: the config's, literal)",
    )
    train.add_argument(
        "--set", action="append", metavar="KEY=VALUE",
        help="set any configuration key by its dotted path; VALUE is JSON or a plain string (e.g. controller.learning_rate=1e-4, "
        "env.world.pd_gain_scale=0.8, discriminator.loss=bce); repeatable, applied after the other flags",
    )  # fmt: skip
    train.add_argument("--show-config", action="store_true", help="print the resulting configuration as JSON and exit")
    train.add_argument(
        "--seed",
        type=int,
        default=0,
        help=f"seed of the environments and networks (rank r adds {SEED_STRIDE_PER_RANK} r)",
    )
    train.add_argument("--quiet", action="store_true", help="no progress bar")
    train.add_argument(
        "--capture-step", action=argparse.BooleanOptionalAction, default=True,
        help="replay the whole environment step (physics, rewards, resets, observations) as one CUDA graph; CUDA only, "
        "checked equal to eager stepping on an H100",
    )  # fmt: skip
    train.add_argument(
        "--time-env",
        action="store_true",
        help="synchronise around environment steps to time them apart from learning (benchmarks)",
    )
    train.add_argument(
        "--log-checksums", action="store_true", help="print each rank's controller parameter checksum per iteration"
    )
    train.set_defaults(func=cmd_train, precheck=_check_train_inputs)
