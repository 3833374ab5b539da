"""Evaluation of checkpoints: seeded command suites, recorded rollouts, every metric, a report.

One evaluation runs each checkpoint with N characters split evenly over the evaluated databases
(character i uses database ``i % D``), for H = ``seconds`` x 30 control steps (at most the
checkpoint's episode length), under the one-episode protocol of :mod:`.trajectory`, with the
commands of one suite (:mod:`.suites`). The databases' real motion gives the *Real Motion*
reference of FID and MultiModality (:mod:`.embedding`, :mod:`.distances`).

The report is a plain dict (JSON-ready): per checkpoint and per database (and ``overall``) every
metric; the Real Motion row; timings. :mod:`.table` renders it as the paper's tables.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..constants import CONTROL_HZ
from ..errors import RaconError, UnknownNameError
from ..learning.policy import TrainedPolicy, load_policy
from ..motion.database import MotionDatabase
from ..motion.registry import DatabaseRef
from ..rollout.trajectory import EVAL_FIELDS, Trajectory, TrajectoryRecorder
from .distances import (
    FLOOR_PERCENTILES,
    DistanceConfig,
    Standardiser,
    fid,
    fid_floor,
    multimodality,
)
from .embedding import WindowConfig, Windows, database_windows, trajectory_windows
from .metrics import trajectory_metrics
from .suites import SUITES, CommandSchedule, SuiteConfig, clip_speeds, make_schedule

log = logging.getLogger(__name__)

OVERALL = "overall"


@dataclass(frozen=True, kw_only=True)
class EvalConfig:
    suite: str = "in-range"
    """Command suite, one of :data:`~.suites.SUITES`."""
    seconds: float = 10.0
    """Evaluation horizon [s] (capped by the checkpoint's episode length)."""
    seed: int = 0
    """Seed of the command suite and of the environments."""
    min_speed: float = 0.1
    """[m/s] below which a commanded or actual velocity has no meaningful direction (heading and
    facing errors skip such samples)."""
    settle_s: float = 1.0
    """``mve_settled`` skips the samples less than this long [s] after a command change."""
    windows: WindowConfig = field(default_factory=WindowConfig)
    distances: DistanceConfig = field(default_factory=DistanceConfig)
    suites: SuiteConfig = field(default_factory=SuiteConfig)

    def __post_init__(self):
        if self.suite not in SUITES:
            raise RaconError(f"EvalConfig.suite must be one of {', '.join(SUITES)}, got {self.suite!r}")
        if not self.seconds > 0:
            raise RaconError(f"EvalConfig.seconds must be > 0, got {self.seconds}")
        if self.min_speed < 0:
            raise RaconError(f"EvalConfig.min_speed must be >= 0, got {self.min_speed}")
        if self.settle_s < 0:
            raise RaconError(f"EvalConfig.settle_s must be >= 0, got {self.settle_s}")

    @property
    def steps(self) -> int:
        return max(1, int(round(self.seconds * CONTROL_HZ)))


@dataclass(kw_only=True)
class DatabaseSet:
    """The evaluated databases, in order, and how the characters are split over them."""

    sources: tuple[str, ...]
    """As given: registry names or ``.npz`` paths (passed on to the environment)."""
    databases: tuple[MotionDatabase, ...]

    def __post_init__(self):
        if not self.sources or len(self.sources) != len(self.databases):
            raise RaconError(
                f"DatabaseSet needs one database per source, got {len(self.sources)} sources and {len(self.databases)} databases"
            )
        names = self.names
        if len(set(names)) != len(names):
            raise RaconError(f"database names must be distinct, got {', '.join(names)}")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(DatabaseRef.parse(s).key for s in self.sources)

    def env_database(self, num_envs: int) -> np.ndarray:
        """Database index of each character, int64 (num_envs,): i % D."""
        if num_envs < len(self.sources):
            raise RaconError(f"--num-envs ({num_envs}) must be at least the number of databases ({len(self.sources)})")
        return np.arange(num_envs) % len(self.sources)

    def fractions(self, num_envs: int) -> np.ndarray:
        """Share of the characters on each database, float64 (D,)."""
        return np.bincount(self.env_database(num_envs), minlength=len(self.sources)) / num_envs


class RealReference:
    """The real windows of every evaluated database; the Real Motion row; FID and MModality of
    generated windows against them. Overall figures mix the databases in the proportions of the
    characters (``fractions``)."""

    def __init__(
        self, dbset: DatabaseSet, fractions: np.ndarray, config: EvalConfig, device: str | torch.device = "cpu"
    ):
        self.names = dbset.names
        self.config = config
        self.fractions = np.asarray(fractions, dtype=np.float64)
        self.windows = [database_windows(db, config.windows, device) for db in dbset.databases]
        for name, w in zip(self.names, self.windows):
            if w.count < 2:
                raise RaconError(
                    f"database {name!r} has {w.count} windows of {config.windows.window_frames} frames; FID needs at least 2 (its motions are too short)"
                )
        self.standardisers = [Standardiser.fit(w.embedding, std_floor=config.distances.std_floor) for w in self.windows]
        """Each database's standardised space: every FID and MModality of that database is
        measured in it, the Real Motion row's included."""
        self.real_embedding = torch.cat([w.embedding for w in self.windows])
        """Every real window of every database, in order, float32 (m, 45)."""
        self.real_weights = self._mixture_weights(self.windows)
        """Mixture weight of each real window (database d weighs fractions[d]), float64 (m,)."""
        self.overall_standardiser = Standardiser.fit(self.real_embedding, self.real_weights, config.distances.std_floor)
        """The space of every overall FID: the mixture of the databases' windows."""
        self.device = torch.device(device)

    def _mixture_weights(self, windows: Sequence[Windows]) -> torch.Tensor:
        """Per-window weights so that database d weighs fractions[d] in total."""
        return torch.cat(
            [
                torch.full((w.count,), f / max(w.count, 1), dtype=torch.float64, device=w.embedding.device)
                for w, f in zip(windows, self.fractions)
            ]
        )

    def _mixture_fid(self, a: Sequence[Windows], b: Sequence[Windows]) -> float:
        """FID of the mixture of sets ``a`` against the mixture of sets ``b`` (one set per
        database, each weighing its share of the characters), in the space of the mixture of the
        real windows; NaN when a database that has characters has fewer than 2 windows on
        either side."""
        if any(f > 0 and min(x.count, y.count) < 2 for x, y, f in zip(a, b, self.fractions)):
            return float("nan")
        ea, eb = torch.cat([x.embedding for x in a]), torch.cat([y.embedding for y in b])
        weights = {"generated_weights": self._mixture_weights(a), "real_weights": self._mixture_weights(b)}
        return float(fid(ea, eb, **weights, standardiser=self.overall_standardiser, config=self.config.distances))

    def _overall(self, per_db: dict[str, dict], key: str) -> float:
        """Mean of a per-database value weighted by the characters' shares; NaN if one is NaN."""
        values = np.array([per_db[n][key] for n in self.names], dtype=np.float64)
        used = self.fractions > 0
        return float(np.sum(values[used] * self.fractions[used]) / np.sum(self.fractions[used]))

    def real_motion_row(self) -> dict[str, dict]:
        """Per database and overall: the FID floor (mean FID of bootstrap resamples of the real
        windows against them, and its 5-95 % interval), the held-out FID between the two halves
        (blocks A, B) of the real windows, and MModality of all real windows; every FID in the
        space the checkpoints' FIDs of that database are measured in."""
        cfg = self.config.distances
        out, halves_a, halves_b = {}, [], []
        for name, w, z in zip(self.names, self.windows, self.standardisers):
            a, b = w.where(w.group == 0), w.where(w.group == 1)
            halves_a.append(a), halves_b.append(b)
            out[name] = {
                **_floor(fid_floor(w.embedding, seed=self.config.seed, config=cfg)),
                "fid_held_out": float(fid(a.embedding, b.embedding, standardiser=z, config=cfg)),
                "mmodality": float(multimodality(w.embedding, w.speed, z, seed=self.config.seed, config=cfg)),
                "windows": w.count, "split_windows": [a.count, b.count],
            }  # fmt: skip
        database = torch.cat([torch.full((w.count,), d, dtype=torch.long) for d, w in enumerate(self.windows)])
        out[OVERALL] = {
            **_floor(
                fid_floor(
                    self.real_embedding, weights=self.real_weights, strata=database, seed=self.config.seed, config=cfg
                )
            ),
            "fid_held_out": self._mixture_fid(halves_a, halves_b),
            "mmodality": self._overall(out, "mmodality"),
            "windows": int(sum(w.count for w in self.windows)),
            "split_windows": [int(sum(a.count for a in halves_a)), int(sum(b.count for b in halves_b))],
        }
        return out

    def generated(self, windows: Sequence[Windows]) -> dict[str, dict]:
        """FID against each database's real windows and MModality in its standardised space, for
        the generated windows of the characters on each database (``windows``, one set per
        database); overall, both mixed in the characters' shares."""
        cfg = self.config.distances
        out = {}
        windows = [
            Windows(embedding=g.embedding.to(self.device), speed=g.speed.to(self.device), group=g.group.to(self.device))
            for g in windows
        ]
        for name, gen, real, z in zip(self.names, windows, self.windows, self.standardisers):
            out[name] = {
                "fid": float(fid(gen.embedding, real.embedding, config=cfg)),
                "mmodality": float(multimodality(gen.embedding, gen.speed, z, seed=self.config.seed, config=cfg)),
                "windows": gen.count,
            }
        out[OVERALL] = {
            "fid": self._mixture_fid(windows, self.windows),
            "mmodality": self._overall(out, "mmodality"),
            "windows": int(sum(g.count for g in windows)),
        }
        return out


def _floor(draws: torch.Tensor) -> dict:
    """The FID floor's entries of a Real Motion row from its bootstrap draws (k,)."""
    lo, hi = np.percentile(draws.cpu().numpy(), FLOOR_PERCENTILES)
    return {"fid": float(draws.mean()), "fid_interval": [float(lo), float(hi)]}


def rollout(
    runner,
    env_database: torch.Tensor,
    schedule: CommandSchedule,
    with_reference: bool = True,
    progress: Callable[[int], None] | None = None,
    stop_when_all_ended: bool = True,
) -> Trajectory:
    """Run ``schedule`` on ``runner``'s environment with deterministic actions and record it.

    runner: a ``Player`` from ``TrainedPolicy.open``; env_database (N,) long: each
    character's database index into ``runner.env.database_names``. Every character is reset
    onto a clip of its database first; commands are set at every retriever decision (they
    change only there), anchored to each character's heading after that reset. Returns the
    (T, N) trajectory on the env's device. With ``stop_when_all_ended``, the loop stops at the
    first decision at which every character's first episode is over (the one read-back per
    decision); the remaining rows stay zero, which no metric reads (they follow every
    character's first ``done``).
    """
    env = runner.env
    device = env_database.device
    n, steps = schedule.num_envs, schedule.num_steps
    if env.num_envs != n:
        raise RaconError(f"the schedule is for {n} characters, the environment has {env.num_envs}")
    if schedule.interval != env.interval:
        raise RaconError(
            f"the schedule changes commands every {schedule.interval} steps, the retriever acts every {env.interval}"
        )
    env.assign_databases(env_database)
    env.reset(torch.ones(n, dtype=torch.bool, device=env.torch_device))  # start every character on its own database
    direction, speed = schedule.commands(env.heading().to(device))
    recorded = EVAL_FIELDS if with_reference else tuple(f for f in EVAL_FIELDS if f != "ref_root_lin_vel")
    recorder = TrajectoryRecorder(n, device, recorded, capacity=steps)
    ended = torch.zeros(n, dtype=torch.bool, device=device)
    with torch.inference_mode():
        for t in range(steps):
            if t % env.interval == 0:
                if stop_when_all_ended and t > 0 and bool(ended.all()):
                    break
                env.set_commands(direction[t], speed[t])
            x = runner.play_step()
            recorder.record(x, direction[t], speed[t])
            ended |= x["dones"]
            if progress is not None:
                progress(t)
    runner.check_actions_finite()  # play_step checks once per decision; this covers the last one
    return recorder.trajectory(num_steps=steps)


def _env_indices(env, dbset: DatabaseSet) -> list[int]:
    names = tuple(env.database_names)
    indices = []
    for source, name in zip(dbset.sources, dbset.names):
        for key in (name, source):
            if key in names:
                indices.append(names.index(key))
                break
        else:
            raise UnknownNameError(
                f"database {name!r} is not loaded in the checkpoint's environment ({', '.join(names)})"
            )
    return indices


def _floats(metrics: dict[str, torch.Tensor]) -> dict[str, float]:
    if not metrics:
        return {}
    values = torch.stack([v.to(torch.float64).reshape(()) for v in metrics.values()]).cpu().tolist()  # one read-back
    return dict(zip(metrics, values))


def score(
    traj: Trajectory, env_database: torch.Tensor, env_index: torch.Tensor, reference: RealReference, config: EvalConfig
) -> dict[str, dict]:
    """Every metric of a recorded trajectory, per database and overall.

    env_database (N,) long: each character's index into the evaluated databases (reference
    order); env_index (N,) long: the same databases' indices in the environment (to check where
    the references came from).
    """
    out, windows = {}, []
    settle = int(round(config.settle_s * traj.fps))
    for d, name in enumerate(reference.names):
        rows = env_database == d
        part = traj.select(rows)
        out[name] = _floats(
            trajectory_metrics(part, min_speed=config.min_speed, settle_steps=settle, assigned_database=env_index[rows])
        )
        windows.append(trajectory_windows(part, config.windows))
    out[OVERALL] = _floats(
        trajectory_metrics(traj, min_speed=config.min_speed, settle_steps=settle, assigned_database=env_index)
    )
    for name, values in reference.generated(windows).items():
        out[name].update(values)
    return out


def evaluate_checkpoint(
    policy: TrainedPolicy,
    dbset: DatabaseSet,
    reference: RealReference,
    *,
    num_envs: int,
    device: str,
    config: EvalConfig,
    progress: Callable[[int], None] | None = None,
) -> dict:
    """Roll out one trained policy (:func:`~racon_warp.learning.policy.load_policy`) on the
    suite and score it (a report entry)."""
    path = policy.path
    t0 = time.perf_counter()
    runner = policy.open(num_envs, device=device, databases=list(dbset.sources), seed=config.seed)
    env = runner.env
    build_s = time.perf_counter() - t0
    steps = min(config.steps, int(env.max_episode_length))
    if steps < config.steps:
        log.warning(
            "%s: horizon capped at the checkpoint's episode length, %d steps (%.1f s)", path, steps, steps / CONTROL_HZ
        )
    local = dbset.env_database(num_envs)
    tdev = torch.device(env.torch_device)
    env_index = torch.as_tensor(_env_indices(env, dbset), dtype=torch.long, device=tdev)[
        torch.as_tensor(local, device=tdev)
    ]
    schedule = make_schedule(
        config.suite, num_steps=steps, speed_pools=[clip_speeds(db) for db in dbset.databases], env_database=local,
        interval=env.interval, seed=config.seed, config=config.suites,
    )  # fmt: skip
    with_reference = bool(runner.config.env.use_retrieval)
    ran = 0

    def tick(t: int) -> None:  # counts the steps that ran: the rollout stops early once every episode ended
        nonlocal ran
        ran = t + 1
        if progress is not None:
            progress(t)

    t1 = time.perf_counter()
    traj = rollout(runner, env_index, schedule, with_reference=with_reference, progress=tick)
    if tdev.type == "cuda":
        torch.cuda.synchronize(tdev)
    rollout_s = time.perf_counter() - t1
    stopped = None
    if ran < steps:
        stopped = "every character's first episode had ended"
        log.info(
            "%s: stopped after %d of %d steps: %s (a fall or a time-out), and no metric reads a later step",
            path,
            ran,
            steps,
            stopped,
        )
    metrics = score(traj, torch.as_tensor(local, device=tdev), env_index, reference, config)
    return {
        "checkpoint": str(path),
        "config": runner.config.name,
        "iteration": int(getattr(runner, "iteration", 0)),
        "uses_retrieval": with_reference,
        "steps": steps,
        "steps_run": ran,
        "stopped_early": stopped,
        "metrics": metrics,
        "timing": {
            "build_s": build_s,
            "rollout_s": rollout_s,
            "env_steps_per_s": ran * num_envs / max(rollout_s, 1e-9),
        },
    }


def unique_labels(entries: Sequence[dict]) -> list[str]:
    """Row labels: the configuration name; with the checkpoint path where names repeat; with
    ``#k`` (k-th occurrence) where the same checkpoint is given twice."""
    names = [e["config"] for e in entries]
    labels = [n if names.count(n) == 1 else f"{n} ({e['checkpoint']})" for n, e in zip(names, entries)]
    return [f"{x} #{labels[:i].count(x) + 1}" if labels.count(x) > 1 else x for i, x in enumerate(labels)]


def evaluate(
    checkpoints: Sequence[str | Path | TrainedPolicy],
    dbset: DatabaseSet,
    *,
    num_envs: int,
    device: str = "cpu",
    config: EvalConfig = EvalConfig(),
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Evaluate several checkpoints side by side on the same databases, suite and seed.

    checkpoints: files, run folders (each its newest) or policies already read
    (:func:`~racon_warp.learning.policy.load_policy`). progress(checkpoint_index, step) is
    called after every control step.
    """
    if not checkpoints:
        raise RaconError("give at least one checkpoint")
    policies = [
        c if isinstance(c, TrainedPolicy) else load_policy(c) for c in checkpoints
    ]  # every one checked before any rollout
    fractions = dbset.fractions(num_envs)
    reference = RealReference(dbset, fractions, config, "cpu")
    entries = []
    for i, policy in enumerate(policies):
        tick = (lambda t, i=i: progress(i, t)) if progress is not None else None
        entries.append(
            evaluate_checkpoint(
                policy, dbset, reference, num_envs=num_envs, device=device, config=config, progress=tick
            )
        )
    for entry, label in zip(entries, unique_labels(entries)):
        entry["label"] = label
    return {
        "suite": config.suite,
        "seconds": config.seconds,
        "seed": config.seed,
        "num_envs": num_envs,
        "device": device,
        "databases": list(dbset.names),
        "database_sources": list(dbset.sources),
        "env_fractions": dict(zip(dbset.names, fractions.tolist())),
        "config": asdict(config),
        "real_motion": reference.real_motion_row(),
        "checkpoints": entries,
    }
