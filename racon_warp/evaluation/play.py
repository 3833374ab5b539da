"""Playing a trained policy: scripted (headless) or steered in Newton's viewer.

Both modes drive the same :class:`PlaySession` around a runner from
``TrainedPolicy.open`` (:mod:`racon_warp.learning.policy`): set the commands, switch databases, take one
deterministic control step (``runner.play_step()``), record what happened. Every retrieval is
logged as a :class:`RetrievalEvent` (step, env, clip id, database). A database switch holds
across episode resets (an episode restarts on a training clip; its next retrieval searches the
chosen database again).

Databases are known by name: the checkpoint's databases by their training names, a registered
database (``locomotion``, ``cartwheel``, ...) by its name, a ``.npz`` plug-in by its file stem
(``zombie.npz`` -> ``zombie``), as ``racon train`` names them.

The interactive viewer keeps its GUI code thin: what keys and a gamepad stick mean is in the
pure functions :func:`direction_from_keys`, :func:`speed_after_key`, :func:`database_for_key` and
:func:`command_from_stick`, tested without a display.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import RaconError, UnknownNameError
from ..motion.registry import DatabaseRef
from .script import CONTROL_HZ, MAX_SPEED, PlayScript, ScriptError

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
        return json.dumps({"step": self.step, "t": round(self.step / CONTROL_HZ, 4), "env": self.env, "clip": self.clip, "database": self.database})


_LOGGED = ("clip", "database", "retrieved")
"""What every step copies to the host, for the retrieval log."""


class PlaySession:
    """Commands, database switches, stepping and recording around a play runner.

    ``runner`` follows the play contract: ``runner.env`` (a ``RaconEnv``: ``num_envs``, ``torch_device``,
    ``set_commands``, ``assign_databases``, ``add_database``,
    ``database_names``) and ``runner.play_step()`` returning the step's extras (see
    :meth:`step`). ``extra_databases`` {name: MotionDatabase} are added to the retrieval table
    as plug-ins before the first step.
    """

    def __init__(self, runner, extra_databases: dict[str, object] | None = None, record: bool = True, on_retrieval: Callable[[RetrievalEvent], None] | None = None):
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
            raise ValueError("command direction must be a non-zero vector")
        s = np.broadcast_to(np.asarray(speed, np.float64), (self.num_envs,))
        if not np.all(np.isfinite(s)) or np.any(s < 0):
            raise ValueError(f"command speed must be finite and >= 0 m/s, got {s}")
        self.direction = (d / norm).astype(np.float32)
        self.speed = s.astype(np.float32)
        dev = self.env.torch_device
        self._command = torch.as_tensor(self.direction, device=dev), torch.as_tensor(self.speed, device=dev)
        self.env.set_commands(*self._command)

    def switch_database(self, name_or_path: str) -> None:
        """From their next retrieval on, and after every episode reset, all characters search
        this database (``RaconEnv.assign_databases``)."""
        import torch

        names = self.database_names
        key = str(name_or_path) if str(name_or_path) in names else DatabaseRef.parse(name_or_path).key
        if key not in names:
            raise UnknownNameError(f"database {name_or_path!r} is not loaded ({', '.join(names)})")
        self.active_database = key
        self.env.assign_databases(torch.full((self.num_envs,), names.index(key), dtype=torch.long, device=self.env.torch_device))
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
        """The recorded steps as a :class:`~racon_warp.evaluation.trajectory.Trajectory` on the
        environment's device, with the database and body names (``.numpy()`` for the host)."""
        from ..character import load_skeleton

        if self.recorder is None:
            raise ValueError("this session does not record (record=False)")
        return self.recorder.trajectory(database_names=self.database_names, body_names=load_skeleton().body_names)


def run_script(session: PlaySession, script: PlayScript, num_steps: int | None = None, progress: Callable[[int], None] | None = None) -> PlaySession:
    """Play ``script`` for ``num_steps`` control steps (default: its duration): at each step
    whose time an entry reaches, apply its command and database switch, then step."""
    track = script.track(num_steps)
    for k in range(track.num_steps):
        if k == 0 or not (np.array_equal(track.direction[k], track.direction[k - 1]) and track.speed[k] == track.speed[k - 1]):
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


# -- interactive steering (pure logic) ----------------------------------------------------------
SPEED_STEP = 0.25
"""Speed change per +/- key press [m/s]."""
ARROWS = {"up": (0.0, 1.0), "down": (0.0, -1.0), "left": (-1.0, 0.0), "right": (1.0, 0.0)}
"""Arrow key -> stick direction (x right, y away from the camera)."""


def _camera_relative(x: float, y: float, camera_yaw: float) -> float:
    """World direction [deg] of a stick (x right, y forward) seen from a camera whose forward
    on the ground has world yaw ``camera_yaw`` [rad]; in [0, 360)."""
    fx, fy = math.cos(camera_yaw), math.sin(camera_yaw)
    rx, ry = fy, -fx
    return round(math.degrees(math.atan2(x * ry + y * fy, x * rx + y * fx)), 9) % 360.0


def direction_from_keys(held: Iterable[str], camera_yaw: float) -> float | None:
    """Commanded world direction [deg] from the arrow keys held (``"up"``, ``"down"``,
    ``"left"``, ``"right"``; two give a diagonal), relative to the camera: up walks away from it.
    None when no arrow (or only opposite ones) is held: keep the current direction."""
    x = sum(ARROWS[k][0] for k in held if k in ARROWS)
    y = sum(ARROWS[k][1] for k in held if k in ARROWS)
    if x == 0 and y == 0:
        return None
    return _camera_relative(x, y, camera_yaw)


def speed_after_key(speed: float, key: str, max_speed: float = MAX_SPEED) -> float:
    """Speed [m/s] after a key press: ``+``/``=`` adds, ``-`` removes :data:`SPEED_STEP`,
    ``0`` stops; clamped to [0, max_speed]. Other keys leave it unchanged."""
    if key in ("+", "=", "plus", "equal", "num_add"):
        speed += SPEED_STEP
    elif key in ("-", "minus", "num_subtract"):
        speed -= SPEED_STEP
    elif key in ("0", "_0", "num_0"):
        speed = 0.0
    return float(min(max(speed, 0.0), max_speed))


def database_for_key(key: str, names: Sequence[str]) -> str | None:
    """Digit keys 1..9 choose the 1st..9th database of ``names``; None for other keys."""
    digit = key[-1:] if key.lstrip("_").isdigit() or key.startswith("num_") else ""
    if digit.isdigit() and digit != "0" and int(digit) <= len(names):
        return names[int(digit) - 1]
    return None


def command_from_stick(x: float, y: float, camera_yaw: float, max_speed: float, dead_zone: float = 0.15) -> tuple[float, float] | None:
    """(direction [deg] world, speed [m/s]) from a gamepad stick (x right, y forward, each in
    [-1, 1]): camera-relative direction, speed proportional to the deflection beyond the dead
    zone, up to ``max_speed``. None inside the dead zone."""
    mag = math.hypot(x, y)
    if mag <= dead_zone:
        return None
    speed = max_speed * min((mag - dead_zone) / (1.0 - dead_zone), 1.0)
    return _camera_relative(x, y, camera_yaw), speed


# -- interactive viewer (thin GUI) ------------------------------------------------------------------
def check_viewer_available() -> None:
    """Raise ``ValueError`` with what is missing when Newton's GL viewer cannot open a window."""
    import os

    try:
        import pyglet  # noqa: F401  (Newton's ViewerGL draws through pyglet)
    except ImportError:
        raise RaconError("the interactive viewer needs pyglet: pip install -e '.[viewer]'; or use --headless --script FILE") from None
    if os.name == "posix" and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise RaconError("no display for the interactive viewer (DISPLAY is not set); use --headless --script FILE")


def _key_name(symbol: int) -> str:
    import pyglet

    return pyglet.window.key.symbol_string(symbol).lower()


def _first_gamepad():
    try:
        import pyglet

        controllers = pyglet.input.get_controllers()
    except Exception:
        return None
    if not controllers:
        return None
    pad = controllers[0]
    pad.open()
    log.info("gamepad: %s (left stick steers)", pad.name)
    return pad


class ViewerControls:
    """What the viewer's input means, without a window: key presses change the speed or the
    database, held arrows or a stick set the direction (camera-relative). A script, when given,
    drives direction and speed instead; database keys still work."""

    def __init__(self, database_names: Sequence[str], max_speed: float = 4.0, scripted: bool = False):
        self.database_names = tuple(database_names)
        self.max_speed = max_speed
        self.scripted = scripted
        self.direction_deg = 0.0
        """Commanded world direction [deg]."""
        self.speed = 0.0
        """Commanded speed [m/s]."""
        self.requested_database: str | None = None
        """A database chosen by a key press and not yet applied (see :meth:`take_database`)."""

    def on_key(self, key: str) -> None:
        """A key press (pyglet's lower-case symbol name: ``plus``, ``minus``, ``_1``, ...)."""
        if not self.scripted:
            self.speed = speed_after_key(self.speed, key, self.max_speed)
        name = database_for_key(key, self.database_names)
        if name is not None:
            self.requested_database = name

    def update(self, held: Iterable[str], camera_yaw: float, stick: tuple[float, float] | None = None) -> tuple[float, float]:
        """(direction [deg], speed [m/s]) for this frame from the held keys or a stick (x, y)."""
        if not self.scripted:
            from_stick = command_from_stick(*stick, camera_yaw, self.max_speed) if stick is not None else None
            if from_stick is not None:
                self.direction_deg, self.speed = from_stick
            else:
                d = direction_from_keys(held, camera_yaw)
                if d is not None:
                    self.direction_deg = d
        return self.direction_deg, self.speed

    def take_database(self) -> str | None:
        name, self.requested_database = self.requested_database, None
        return name


def run_viewer(session: PlaySession, script: PlayScript | None = None, max_speed: float = 4.0, camera_distance: float = 4.0, viewer=None) -> None:
    """Newton's GL viewer (or ``viewer``, any object with ViewerGL's methods used here) steered
    by keyboard or gamepad through :class:`ViewerControls`; with a script, the script drives the
    commands. Shows the first character and its ghost, coloured by database, the camera
    following it. Returns when the window closes."""
    import warp as wp

    from ..export.scene import DisplayScene

    if viewer is None:
        from newton.viewer import ViewerGL

        viewer = ViewerGL()
    scene = DisplayScene(device=str(session.env.device))
    viewer.set_model(scene.model)
    names = session.database_names
    controls = ViewerControls(names, max_speed, scripted=script is not None)
    track = script.track(10**7) if script is not None else None
    pad = _first_gamepad() if track is None else None
    viewer.renderer.register_key_press(lambda symbol, modifiers: controls.on_key(_key_name(symbol)))
    log.info("keys: arrows steer (relative to the camera), +/- speed, 0 stop, %s", ", ".join(f"{i + 1} {n}" for i, n in enumerate(names[:9])))
    target = np.zeros(3)
    while viewer.is_running():
        camera_yaw = math.radians(viewer.camera.yaw)
        if not viewer.is_paused():
            k = session.step_count
            if track is not None:
                if k in track.switches:
                    session.switch_database(track.switches[k])
                session.set_commands(track.direction[k], float(track.speed[k]))
            else:
                stick = (pad.leftx, pad.lefty) if pad is not None else None
                direction, speed = controls.update({a for a in ARROWS if viewer.is_key_down(a)}, camera_yaw, stick)
                a = math.radians(direction)
                session.set_commands((math.cos(a), math.sin(a)), speed)
            chosen = controls.take_database()
            if chosen is not None:
                session.switch_database(chosen)
            extras = session.step()
            pick = lambda key: extras[key][0].detach().cpu().numpy()  # noqa: E731
            scene.set_pose(pick("body_pos"), pick("body_rot"), pick("ref_body_pos"), pick("ref_body_rot"))
            scene.set_database(names[int(pick("database"))])
            target = pick("body_pos")[0].astype(np.float64)
        # the camera follows the character, keeping the user's orbit (yaw, pitch)
        front = np.asarray(viewer.camera.get_front(), np.float64)
        viewer.set_camera(wp.vec3(*(target - camera_distance * front)), viewer.camera.pitch, viewer.camera.yaw)
        viewer.begin_frame(session.step_count / CONTROL_HZ)
        viewer.log_state(scene.state)
        viewer.end_frame()
    viewer.close()
