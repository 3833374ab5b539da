"""``racon play --web``: the play session in a browser, for machines without a display.

Newton's browser viewer (``newton.viewer.ViewerViser``, on the ``viser`` package: ``pip install
-e '.[web]'``) serves a page on a port; on a remote GPU machine, forward it with ``ssh -L
8080:localhost:8080 HOST`` and open ``http://localhost:8080``. The page shows the characters
(:data:`MAX_SHOWN` at most, side by side) and the translucent ghosts of their retrieved clips,
coloured by database as in the local viewer and the videos, the camera following the first
character, and steers them (every character gets the same command):

- **the command stick**: a handle on the ground beside the character; drag it, and the direction
  from the character to the handle is the commanded direction, its distance the speed
  (:data:`STICK_RADIUS_M` away, the ring drawn around the character, is ``--max-speed``);
- **sliders** for the direction [deg] and the speed [m/s], which also show the command;
- **a database selector** that switches the characters' database at run time;
- **keys**, as in the local viewer (:class:`~racon_warp.export.viewer.ViewerControls`): the
  arrows steer relative to the camera, PageUp/PageDown change the speed by 0.25 m/s (the page
  has no +/- keys), 0 stops, 1-9 switch the database.

A play script, when given, drives direction and speed (the selector and the digit keys still
switch databases). Every command change from the page is logged (at most twice a second while
a handle is dragged), ``step K: command D deg at S m/s``, so a play log says what was asked.

The page's inputs arrive on viser's threads; :class:`WebControls` collects them under a lock and
the play loop applies them once per control step, paced to real time (30 Hz).
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

from ..constants import CONTROL_HZ
from ..errors import RaconError
from ..rollout.play import PlaySession
from .viewer import ViewerControls

log = logging.getLogger(__name__)

STICK_RADIUS_M = 1.0
"""Distance [m] of the command stick's handle from the character at full speed (``--max-speed``)."""
MAX_SHOWN = 16
"""Most characters the page shows (the first ones of ``--num-envs``)."""
CHARACTER_SPACING_M = 2.0
"""Distance [m] along y between two characters on the page."""
STICK_DEAD_ZONE_M = 0.05
"""Handle distance [m] below which the stick commands speed 0 (the direction is kept)."""
LOG_EVERY_S = 0.5
"""Shortest interval [s] between two command log lines while the command keeps changing."""
CAMERA_OFFSET_M = np.array([0.0, -4.5, 0.9])
"""A new page's camera position relative to what it looks at [m], world frame: from -y, as the videos film."""
CAMERA_PITCH_DEG = math.degrees(math.atan2(-CAMERA_OFFSET_M[2], -CAMERA_OFFSET_M[1]))
"""Its pitch [deg] (looking down at the character)."""
CAMERA_YAW_DEG = 90.0
"""Its yaw [deg]: looking along +y (Newton's convention, z up: 0 looks along +x)."""
CAMERA_SETTLE_STEPS = 15
"""Control steps between two moves of the pages' cameras (0.5 s): a page eases its camera to a new
pose, and the next move starts from the pose the page reports, which must have settled."""
CAMERA_RECENTER_M = 0.2
"""How far [m] the character may be from where a camera looks before the camera follows it."""
CAMERA_TARGET_HEIGHT_M = 0.9
"""Height [m] of the point the camera looks at, above the character's ground position."""
KEYS = {"arrowup": "up", "arrowdown": "down", "arrowleft": "left", "arrowright": "right"}
"""The page's arrow keys -> the arrows of :func:`~racon_warp.export.viewer.direction_from_keys`."""
SPEED_KEYS = {"pageup": "plus", "pagedown": "minus", "0": "0"}
"""The page's speed keys -> the local viewer's (+, -, 0): a page's hotkeys cannot be + or -."""


def check_web_available() -> None:
    """Raise a one-line :class:`RaconError` when the ``web`` extra (viser) is not installed;
    imports nothing heavy (``racon`` runs it before Warp and torch start)."""
    import importlib.util

    if importlib.util.find_spec("viser") is None:
        raise RaconError("racon play --web needs the viser package: pip install -e '.[web]'")


class WebControls(ViewerControls):
    """What the page's inputs mean, without a browser: the local viewer's keys, plus the command
    stick (:meth:`on_stick`) and the sliders (:meth:`on_sliders`). Thread-safe: the page calls
    in from viser's threads, the play loop reads :meth:`command`."""

    def __init__(self, database_names: Sequence[str], max_speed: float = 4.0, scripted: bool = False):
        super().__init__(database_names, max_speed, scripted)
        self._lock = threading.Lock()

    def on_page_key(self, key: str, camera_yaw: float) -> None:
        """A hotkey of the page (viser's names: ``arrowleft``, ``pageup``, ``0``, ``3``), with the
        camera's yaw [rad] (its forward on the ground, world frame) for the arrows."""
        with self._lock:
            if key in KEYS:
                self.update({KEYS[key]}, camera_yaw)
            elif key in SPEED_KEYS:
                self.on_key(SPEED_KEYS[key])
            elif key.isdigit():
                self.on_key(f"_{key}")

    def on_stick(self, x: float, y: float) -> None:
        """The stick's handle was dragged to (x, y) [m] from the character, world frame."""
        with self._lock:
            if self.scripted:
                return
            distance = math.hypot(x, y)
            if distance > STICK_DEAD_ZONE_M:
                self.direction_deg = math.degrees(math.atan2(y, x)) % 360.0
            self.speed = 0.0 if distance <= STICK_DEAD_ZONE_M else self.max_speed * min(distance / STICK_RADIUS_M, 1.0)

    def on_sliders(self, direction_deg: float | None = None, speed: float | None = None) -> None:
        """A slider moved: the direction [deg] (world frame, 0 = +x) or the speed [m/s]."""
        with self._lock:
            if self.scripted:
                return
            if direction_deg is not None:
                self.direction_deg = float(direction_deg) % 360.0
            if speed is not None:
                self.speed = float(min(max(speed, 0.0), self.max_speed))

    def drive(self, direction_deg: float, speed: float) -> None:
        """The play script's command: direction [deg] and speed [m/s]."""
        with self._lock:
            self.direction_deg, self.speed = float(direction_deg) % 360.0, float(speed)

    def on_database(self, name: str) -> None:
        """The database selector chose ``name``."""
        with self._lock:
            if name in self.database_names:
                self.requested_database = name

    def command(self) -> tuple[float, float]:
        """(direction [deg], speed [m/s]) now."""
        with self._lock:
            return self.direction_deg, self.speed

    def take_database(self) -> str | None:
        with self._lock:
            return super().take_database()

    def stick_offset(self) -> tuple[float, float]:
        """Where the stick's handle shows the command: (x, y) [m] from the character, world frame."""
        direction, speed = self.command()
        r = STICK_RADIUS_M * min(speed / self.max_speed, 1.0)
        a = math.radians(direction)
        return r * math.cos(a), r * math.sin(a)


class CommandLog:
    """Logs the command when it changes: at once after a quiet spell, then at most every
    ``every_s`` while it keeps changing (a drag), and the value it settles on."""

    def __init__(self, every_s: float = LOG_EVERY_S, clock=time.monotonic):
        self.every_s = every_s
        self.clock = clock
        self._logged: tuple[float, float] | None = None
        self._last_s = -math.inf

    def __call__(self, step: int, direction_deg: float, speed: float) -> bool:
        """Log (direction [deg], speed [m/s]) at control ``step`` if it is due; True if it did."""
        command = (round(direction_deg % 360.0, 1), round(speed, 2))
        now = self.clock()
        if command == self._logged or now - self._last_s < self.every_s:
            return False
        log.info("step %d: command %.0f deg at %.2f m/s", step, command[0], command[1])
        self._logged, self._last_s = command, now
        return True


def _camera_yaw(client) -> float:
    """World yaw [rad] of a browser's camera forward on the ground."""
    forward = np.asarray(client.camera.look_at, np.float64) - np.asarray(client.camera.position, np.float64)
    return math.atan2(forward[1], forward[0])


class CommandPage:
    """The page's controls (stick, sliders, selector, keys, status) on a viser server, feeding
    ``controls``; :meth:`show` moves them with the character once per step."""

    def __init__(self, server, controls: WebControls, max_speed: float, place_camera):
        """``place_camera(position (3,) [m], pitch [deg], yaw [deg])`` sets every page's camera
        (``ViewerViser.set_camera``)."""
        self.server, self.controls, self.place_camera = server, controls, place_camera
        names = controls.database_names
        gui = server.gui
        with gui.add_folder("Command", order=-1.0):
            self.direction = gui.add_slider(
                "direction [deg]", min=0.0, max=359.0, step=1.0, initial_value=0.0, hint="world frame, 0 = +x, 90 = +y"
            )
            self.speed = gui.add_slider("speed [m/s]", min=0.0, max=float(max_speed), step=0.05, initial_value=0.0)
            self.database = gui.add_dropdown("database", options=list(names), initial_value=names[0])
            self.status = gui.add_markdown("")
            gui.add_markdown(
                "Drag the handle on the ground: direction and distance from the character set the command "
                f"(the ring: {max_speed:g} m/s). Keys: arrows steer (relative to the camera), PageUp/PageDown speed, "
                "0 stop, " + ", ".join(f"{i + 1} {n}" for i, n in enumerate(names[:9])) + "."
            )
        # a value set here (show) fires these too, with no client: only a page's own change counts
        self.direction.on_update(lambda e: e.client is None or controls.on_sliders(direction_deg=self.direction.value))
        self.speed.on_update(lambda e: e.client is None or controls.on_sliders(speed=self.speed.value))
        self.database.on_update(lambda e: e.client is None or controls.on_database(self.database.value))
        for key in (*KEYS, *SPEED_KEYS, *(str(i + 1) for i in range(min(len(names), 9)))):
            command = gui.add_command(f"key {key}", hotkey=key)
            command.on_trigger(
                lambda e, key=key: controls.on_page_key(key, _camera_yaw(e.client)) if e.client is not None else None
            )
        scene = server.scene
        self.frame = scene.add_frame("/racon_command", show_axes=False)
        ring = np.linspace(0.0, 2.0 * math.pi, 65)
        points = np.stack([np.cos(ring), np.sin(ring), np.full_like(ring, 0.01)], axis=1) * [
            STICK_RADIUS_M,
            STICK_RADIUS_M,
            1.0,
        ]
        scene.add_line_segments(
            "/racon_command/ring", np.stack([points[:-1], points[1:]], axis=1), colors=(60, 60, 60), thickness=0.01
        )
        self.arrow = scene.add_line_segments(
            "/racon_command/arrow", np.zeros((1, 2, 3)), colors=(200, 40, 40), thickness=0.03
        )
        self.handle = scene.add_transform_controls(
            "/racon_command/stick", scale=0.35, active_axes=(True, True, False), disable_rotations=True, disable_sliders=True,
            translation_limits=((-STICK_RADIUS_M, STICK_RADIUS_M), (-STICK_RADIUS_M, STICK_RADIUS_M), (0.0, 0.0)),
        )  # fmt: skip
        scene.add_icosphere("/racon_command/stick/knob", radius=0.06, color=(200, 40, 40))
        self._dragging = False
        self.handle.on_update(self._on_handle)
        self._target: np.ndarray | None = None
        self._placed: set[int] = set()  # the browsers whose camera was placed at the character
        self._follow_from_step = 0
        self._orbit: np.ndarray | None = None

    def _on_handle(self, event) -> None:
        """The user drags the stick's handle (phases start, update, end)."""
        self._dragging = event.phase != "end"
        position = self.handle.position
        self.controls.on_stick(float(position[0]), float(position[1]))

    def show(self, root: np.ndarray, database: str, selected: str, step: int, clip: int) -> None:
        """Once per step: follow the character's root (3,) [m] with the stick and every
        browser's camera (keeping each user's orbit), and show the command, the ``selected``
        database (it takes over at the next retrieval) and the one the reference ``clip`` is from."""
        direction, speed = self.controls.command()
        x, y = self.controls.stick_offset()
        with self.server.atomic():
            self.frame.position = (float(root[0]), float(root[1]), 0.0)
            if not self._dragging:  # a handle being dragged is where the user holds it
                self.handle.position = (x, y, 0.0)
            self.arrow.points = np.array([[[0.0, 0.0, 0.02], [x, y, 0.02]]])
            if abs(self.direction.value - direction) > 0.5:
                self.direction.value = round(direction) % 360
            if abs(self.speed.value - speed) > 0.025:
                self.speed.value = round(speed / 0.05) * 0.05
            if self.database.value != selected:
                self.database.value = selected
            if step % 8 == 0:
                self.status.content = (
                    f"**{database}** · {direction:.0f}° at {speed:.2f} m/s · clip {clip} · t {step / CONTROL_HZ:.1f} s"
                )
        target = np.array([float(root[0]), float(root[1]), CAMERA_TARGET_HEIGHT_M])
        clients = self.server.get_clients()
        if self._target is None or set(clients) - self._placed:
            # the first step, or a new page: the videos' view of the character, through the viewer, which
            # also gives it to a page that connects later and holds it until the page has reported its own
            self.place_camera(target + CAMERA_OFFSET_M, CAMERA_PITCH_DEG, CAMERA_YAW_DEG)
            self._placed = set(clients)
            self._follow_from_step = step + CAMERA_SETTLE_STEPS
            self._orbit = CAMERA_OFFSET_M  # the first follow puts the camera exactly there (the viewer keeps its own orbit distance)
        elif step >= self._follow_from_step:
            # every CAMERA_SETTLE_STEPS, each page's camera is moved to look at the character from where
            # the user orbited or zoomed it: its offset from what it looks at, as the page reported it
            # once the last move had settled (a page eases its camera to a new pose: read in between,
            # the offset would shrink with every move)
            for client in clients.values():
                look_at = np.asarray(client.camera.look_at, np.float64)
                orbit = (
                    self._orbit if self._orbit is not None else np.asarray(client.camera.position, np.float64) - look_at
                )
                if self._orbit is not None or np.linalg.norm(target - look_at) > CAMERA_RECENTER_M:
                    with client.atomic():  # position first: viser moves look_at along with it
                        client.camera.position = target + orbit
                        client.camera.look_at = target
            self._orbit = None
            self._follow_from_step = step + CAMERA_SETTLE_STEPS
        self._target = target


_SHOWN = ("body_pos", "body_rot", "ref_body_pos", "ref_body_rot", "database", "clip")
"""What the page shows of each step's extras (see :meth:`PlaySession.step`)."""


def run_web_viewer(
    session: PlaySession, script=None, max_speed: float = 4.0, host: str = "127.0.0.1", port: int = 8080, num_steps: int | None = None, viewer=None,
    should_stop: Callable[[], bool] = lambda: False,
) -> None:  # fmt: skip
    """Serve the play session on ``host:port`` (or drive ``viewer``, a ``ViewerViser``) until
    ``num_steps`` control steps ran (None: no limit) or ``should_stop()`` says so (read once a
    frame: ``racon play`` answers Ctrl-C and SIGTERM with it), paced to real time. With
    ``script``, the script drives the commands. Shows the first :data:`MAX_SHOWN` characters,
    character k shifted by k x :data:`CHARACTER_SPACING_M` along y (they share the simulation's
    origin); the camera and the stick follow the first."""
    import warp as wp

    from .scene import DisplayScene

    if viewer is None:
        check_web_available()
        from newton.viewer import ViewerViser

        with contextlib.redirect_stdout(
            io.StringIO()
        ):  # viser prints a banner on stdout (which --json keeps for its line)
            viewer = ViewerViser(host=host, port=port, label="racon play", verbose=False)
    shown = min(session.num_envs, MAX_SHOWN)
    if shown < session.num_envs:
        log.info("showing the first %d of %d characters", shown, session.num_envs)
    scene = DisplayScene(device=str(session.env.device), num_characters=shown)
    spacing = np.zeros((shown, 1, 3), np.float32)
    spacing[:, 0, 1] = CHARACTER_SPACING_M * np.arange(shown)
    viewer.set_model(scene.model)
    viewer.set_world_offsets((0.0, 0.0, 0.0))  # the ghost where the character is, not beside it
    names = session.database_names
    controls = WebControls(names, max_speed, scripted=script is not None)
    page = CommandPage(
        viewer.server,
        controls,
        max_speed,
        place_camera=lambda position, pitch, yaw: viewer.set_camera(wp.vec3(*position), pitch, yaw),
    )
    track = script.track(num_steps or 10**7) if script is not None else None
    command_log = CommandLog()
    log.info("play in a browser: %s (on a remote machine: ssh -L %d:localhost:%d HOST, then http://localhost:%d); Ctrl-C ends",
             viewer.url, viewer.server.get_port(), viewer.server.get_port(), viewer.server.get_port())  # fmt: skip
    next_s = time.perf_counter()
    try:
        while viewer.is_running() and (num_steps is None or session.step_count < num_steps) and not should_stop():
            if viewer.should_step():
                k = session.step_count
                if track is not None:
                    if k in track.switches:
                        session.switch_database(track.switches[k])
                    dx, dy = track.direction[k]
                    controls.drive(math.degrees(math.atan2(dy, dx)), float(track.speed[k]))
                direction, speed = controls.command()
                a = math.radians(direction)
                session.set_commands((math.cos(a), math.sin(a)), speed)
                command_log(k, direction, speed)
                chosen = controls.take_database()
                if chosen is not None:
                    session.switch_database(chosen)
                extras = session.step()
                seen = {
                    key: extras[key][:shown].detach().cpu().numpy() for key in _SHOWN
                }  # the characters shown, to the host
                scene.set_pose(
                    seen["body_pos"] + spacing, seen["body_rot"], seen["ref_body_pos"] + spacing, seen["ref_body_rot"]
                )
                for character, index in enumerate(seen["database"]):
                    scene.set_database(names[int(index)], character)
                database = names[int(seen["database"][0])]
                page.show(
                    seen["body_pos"][0, 0], database, session.active_database or database, k, int(seen["clip"][0])
                )
            viewer.begin_frame(session.step_count / CONTROL_HZ)
            viewer.log_state(scene.state)
            viewer.end_frame()
            next_s += 1.0 / CONTROL_HZ
            time.sleep(max(0.0, next_s - time.perf_counter()))
            next_s = max(next_s, time.perf_counter() - 1.0 / CONTROL_HZ)  # a slow step is not caught up on later
    finally:
        with contextlib.redirect_stdout(io.StringIO()):  # and "Server stopped"
            viewer.close()


__all__ = ["CommandLog", "WebControls", "check_web_available", "run_web_viewer"]
