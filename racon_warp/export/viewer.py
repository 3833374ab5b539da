"""The interactive viewer of a :class:`~racon_warp.rollout.play.PlaySession`: Newton's GL window
steered by keyboard or gamepad, one of the display sinks beside USD and video.

It keeps its GUI code thin: what keys and a gamepad stick mean is in the pure functions
:func:`direction_from_keys`, :func:`speed_after_key`, :func:`database_for_key` and
:func:`command_from_stick`, tested without a display.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING

import numpy as np

from ..errors import RaconError
from ..rollout.script import CONTROL_HZ, MAX_SPEED, PlayScript

if TYPE_CHECKING:
    from ..rollout.play import PlaySession

log = logging.getLogger(__name__)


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


def command_from_stick(
    x: float, y: float, camera_yaw: float, max_speed: float, dead_zone: float = 0.15
) -> tuple[float, float] | None:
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
        raise RaconError(
            "the interactive viewer needs pyglet: pip install -e '.[viewer]'; or use --headless --script FILE"
        ) from None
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

    def update(
        self, held: Iterable[str], camera_yaw: float, stick: tuple[float, float] | None = None
    ) -> tuple[float, float]:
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


def _first(extras: dict, key: str) -> np.ndarray:
    """The first character's ``key`` of a step's extras, on the host."""
    return extras[key][0].detach().cpu().numpy()


def run_viewer(
    session: PlaySession,
    script: PlayScript | None = None,
    max_speed: float = 4.0,
    camera_distance: float = 4.0,
    viewer=None,
    should_stop: Callable[[], bool] = lambda: False,
) -> None:
    """Newton's GL viewer (or ``viewer``, any object with ViewerGL's methods used here) steered
    by keyboard or gamepad through :class:`ViewerControls`; with a script, the script drives the
    commands. Shows the first character and its ghost, coloured by database, the camera
    following it. Returns when the window closes or ``should_stop()`` says so (read once a
    frame: ``racon play`` answers Ctrl-C and SIGTERM with it)."""
    import warp as wp

    from .scene import DisplayScene

    if viewer is None:
        from newton.viewer import ViewerGL

        viewer = ViewerGL()
    scene = DisplayScene(device=str(session.env.device))
    viewer.set_model(scene.model)
    viewer.set_world_offsets((0.0, 0.0, 0.0))  # the ghost where the character is: Newton spreads worlds apart
    names = session.database_names
    controls = ViewerControls(names, max_speed, scripted=script is not None)
    track = script.track(10**7) if script is not None else None
    pad = _first_gamepad() if track is None else None
    viewer.renderer.register_key_press(lambda symbol, modifiers: controls.on_key(_key_name(symbol)))
    log.info(
        "keys: arrows steer (relative to the camera), +/- speed, 0 stop, %s",
        ", ".join(f"{i + 1} {n}" for i, n in enumerate(names[:9])),
    )
    target = np.zeros(3)
    try:
        while viewer.is_running() and not should_stop():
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
                pose = [_first(extras, key) for key in ("body_pos", "body_rot", "ref_body_pos", "ref_body_rot")]
                scene.set_pose(*pose)
                scene.set_database(names[int(_first(extras, "database"))])
                target = pose[0][0].astype(np.float64)
            # the camera follows the character, keeping the user's orbit (yaw, pitch)
            front = np.asarray(viewer.camera.get_front(), np.float64)
            viewer.set_camera(wp.vec3(*(target - camera_distance * front)), viewer.camera.pitch, viewer.camera.yaw)
            viewer.begin_frame(session.step_count / CONTROL_HZ)
            viewer.log_state(scene.state)
            viewer.end_frame()
    finally:  # also when a second Ctrl-C abandons a frame
        viewer.close()
