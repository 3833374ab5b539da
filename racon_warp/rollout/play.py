"""Playing a trained policy: the play session, scripted here (headless) or steered in Newton's
viewer (:mod:`racon_warp.export.viewer`).

Both modes drive the same :class:`PlaySession` around a runner from
``TrainedPolicy.open`` (:mod:`racon_warp.learning.policy`): set the commands, switch databases, take one
deterministic control step (``runner.play_step()``), record what happened. Every retrieval is
logged as a :class:`RetrievalEvent` (step, env, clip id, database). A database switch holds
across episode resets (an episode restarts on a training clip; its next retrieval searches the
chosen database again).

Databases are known by name: the checkpoint's databases by their training names, a registered
database (``locomotion``, ``cartwheel``, ...) by its name, a ``.npz`` plug-in by its file stem
(``zombie.npz`` -> ``zombie``), as ``racon train`` names them.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import RaconError, UnknownNameError
from ..motion.registry import DatabaseRef
from .script import CONTROL_HZ, PlayScript, ScriptError

log = logging.getLogger(__name__)


# -- databases --------------------------------------------------------------------------------
def load_play_databases(requested: Iterable[tuple[str, str]], loaded: Sequence[str]) -> dict[str, object]:
    """Load, before any simulation, every database that play needs and the runner does not hold.

    ``requested`` yields (where, name or .npz path) pairs; ``where`` prefixes error messages
    (e.g. ``"script.json: entry 3"`` or ``"--db"``). ``loaded`` are the names the runner's
    environment already holds. Returns {name: MotionDatabase} of the others. Raises
    ``ValueError`` naming ``where`` for an unknown name or an unreadable file.
    """
    out: dict[str, object] = {}
    for where, value in requested:
        try:
            if str(value) in loaded:
                continue
            ref = DatabaseRef.parse(value)
            if ref.key in loaded or ref.key in out:
                continue
            out[ref.key] = ref.load()
        except (ValueError, KeyError, FileNotFoundError) as e:
            message = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
            raise ScriptError(f"{where}: {message}") from None
    return out


def script_database_requests(script: PlayScript) -> list[tuple[str, str]]:
    """(where, database) for every ``db`` entry of a script, ``where`` = ``FILE: entry K``."""
    return [(f"{script.source}: entry {k}", e.db) for k, e in enumerate(script.entries) if e.db is not None]


# -- the session ------------------------------------------------------------------------------
@dataclass(frozen=True)
class RetrievalEvent:
    """One retrieval: at control ``step``, character ``env`` started clip ``clip`` (its index within ``database``) of ``database``."""

    step: int
    env: int
    clip: int
    database: str

    def to_json(self) -> str:
        return json.dumps(
            {
                "step": self.step,
                "t": round(self.step / CONTROL_HZ, 4),
                "env": self.env,
                "clip": self.clip,
                "database": self.database,
            }
        )


_LOGGED = ("clip", "database", "retrieved")
"""What every step copies to the host, for the retrieval log."""


class PlaySession:
    """Commands, database switches, stepping and recording around a play runner.

    ``runner`` follows the play contract: ``runner.env`` (a ``RaconEnv``: ``num_envs``, ``torch_device``,
    ``set_commands``, ``assign_databases``, ``add_database``,
    ``database_names``), ``runner.play_step()`` returning the step's extras (see
    :meth:`step`) and ``runner.check_actions_finite()`` raising once an action was not finite. ``extra_databases`` {name: MotionDatabase} are added to the retrieval table
    as plug-ins before the first step.
    """

    def __init__(
        self,
        runner,
        extra_databases: dict[str, object] | None = None,
        record: bool = True,
        on_retrieval: Callable[[RetrievalEvent], None] | None = None,
    ):
        self.runner = runner
        self.env = runner.env
        self.num_envs = int(self.env.num_envs)
        for name, db in (extra_databases or {}).items():
            if name not in self.env.database_names:
                self.env.add_database(name, db)
        self.on_retrieval = on_retrieval
        self.step_count = 0
        """Control steps taken."""
        self.retrievals: list[RetrievalEvent] = []
        """Every retrieval so far, in order."""
        self.active_database: str | None = None
        """The database chosen by the last switch (None: the environment's own choice)."""
        from .trajectory import EXPORT_FIELDS, TrajectoryRecorder

        self.recorder = TrajectoryRecorder(self.num_envs, self.env.torch_device, EXPORT_FIELDS) if record else None
        """Records every step on the device (None when ``record`` is off)."""
        self.direction = np.tile(np.array([1.0, 0.0], np.float32), (self.num_envs, 1))
        self.speed = np.zeros(self.num_envs, np.float32)
        self.set_commands(self.direction[0], 0.0)

    @property
    def database_names(self) -> tuple[str, ...]:
        return tuple(self.env.database_names)

    def set_commands(self, direction, speed) -> None:
        """Command every character: ``direction`` (2,) or (N, 2) world frame (normalised here),
        ``speed`` scalar or (N,) [m/s]."""
        import torch

        d = np.broadcast_to(np.asarray(direction, np.float64), (self.num_envs, 2))
        norm = np.linalg.norm(d, axis=1, keepdims=True)
        if not np.all(norm > 1e-9):
            raise RaconError("command direction must be a non-zero vector")
        s = np.broadcast_to(np.asarray(speed, np.float64), (self.num_envs,))
        if not np.all(np.isfinite(s)) or np.any(s < 0):
            raise RaconError(f"command speed must be finite and >= 0 m/s, got {s}")
        self.direction = (d / norm).astype(np.float32)
        self.speed = s.astype(np.float32)
        dev = self.env.torch_device
        self._command = torch.as_tensor(self.direction, device=dev), torch.as_tensor(self.speed, device=dev)
        self.env.set_commands(*self._command)

    def switch_database(self, name_or_path: str, announce: bool = True) -> None:
        """From their next retrieval on, and after every episode reset, all characters search
        this database (``RaconEnv.assign_databases``); logged unless ``announce`` is off (the
        session's start, which nobody asked for)."""
        import torch

        names = self.database_names
        key = str(name_or_path) if str(name_or_path) in names else DatabaseRef.parse(name_or_path).key
        if key not in names:
            raise UnknownNameError(f"database {name_or_path!r} is not loaded ({', '.join(names)})")
        self.active_database = key
        self.env.assign_databases(
            torch.full((self.num_envs,), names.index(key), dtype=torch.long, device=self.env.torch_device)
        )
        if announce:
            log.info("step %d: switching to database %r", self.step_count, key)

    def step(self) -> dict:
        """One control step; returns the runner's extras (pre-reset snapshots: ``body_pos``
        (N, 15, 3) [m], ``body_rot`` (N, 15, 4) xyzw, ``ref_body_pos``/``ref_body_rot`` the
        retrieved reference s_retr(t+1), ``clip`` (N,), ``database`` (N,), ``retrieved`` (N,),
        ``dones`` (N,), ...)."""
        extras = self.runner.play_step()
        self.runner.check_actions_finite()  # the host reads this step's extras anyway: no step plays on NaN
        step = self.step_count
        host = {k: extras[k].detach().cpu().numpy() for k in _LOGGED}
        names = self.database_names
        for env in np.flatnonzero(host["retrieved"]):
            event = RetrievalEvent(step, int(env), int(host["clip"][env]), names[int(host["database"][env])])
            self.retrievals.append(event)
            if self.on_retrieval is not None:
                self.on_retrieval(event)
        if self.recorder is not None:
            self.recorder.record(extras, *self._command)
        self.step_count += 1
        return extras

    def trajectory(self):
        """The recorded steps as a :class:`~racon_warp.rollout.trajectory.Trajectory` on the
        environment's device, with the database and body names (``.numpy()`` for the host)."""
        from ..character import load_skeleton

        if self.recorder is None:
            raise RaconError("this session does not record (record=False)")
        return self.recorder.trajectory(database_names=self.database_names, body_names=load_skeleton().body_names)


def run_script(
    session: PlaySession,
    script: PlayScript,
    num_steps: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> PlaySession:
    """Play ``script`` for ``num_steps`` control steps (default: its duration): at each step
    whose time an entry reaches, apply its command and database switch, then step."""
    track = script.track(num_steps)
    for k in range(track.num_steps):
        if k == 0 or not (
            np.array_equal(track.direction[k], track.direction[k - 1]) and track.speed[k] == track.speed[k - 1]
        ):
            session.set_commands(track.direction[k], float(track.speed[k]))
        if k in track.switches:
            session.switch_database(track.switches[k])
        session.step()
        if progress is not None:
            progress(k)
    return session


def retrieval_summary(events: Sequence[RetrievalEvent]) -> dict[str, int]:
    """Retrievals per database."""
    counts: dict[str, int] = {}
    for e in events:
        counts[e.database] = counts.get(e.database, 0) + 1
    return counts
