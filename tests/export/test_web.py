"""``racon play --web``: what the page's inputs mean (without a browser), and the page itself in
a real headless Chromium (Debian's ``chromium`` package; skipped where it is not installed):
the character on screen, steered and switched through the page, as the play log shows."""

import io
import math
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import racon_warp
from racon_warp.cli import main
from racon_warp.export.web import STICK_RADIUS_M, CommandLog, WebControls

from ..conftest import motion_file, trainer_of
from .browser import Browser, chromium_executable

pytestmark = pytest.mark.slow  # a play server in a child process, driven from a browser

LEFT_TOL_DEG = 30
"""How far [deg] the direction ArrowLeft commands may lie from the camera's left (-x): viser's
camera turns with the arrow keys too, before the page reads the camera's yaw."""


# -- the page's inputs, without a browser -------------------------------------------------------
def test_the_stick_sets_direction_and_speed():
    """The handle's direction from the character is the command's direction, its distance the
    speed (STICK_RADIUS_M away: the maximum; beyond it the speed stays at the maximum)."""
    c = WebControls(["loco", "zombie"], max_speed=4.0)
    c.on_stick(0.0, 0.5 * STICK_RADIUS_M)
    assert c.command() == pytest.approx((90.0, 2.0))
    c.on_stick(-3.0, -3.0)
    assert c.command() == pytest.approx((225.0, 4.0))
    c.on_stick(0.01, 0.0)  # inside the dead zone: stop, keep the direction
    assert c.command() == pytest.approx((225.0, 0.0))
    c.on_sliders(direction_deg=-30.0, speed=9.0)
    assert c.command() == pytest.approx((330.0, 4.0))  # the speed clamped to --max-speed
    assert c.stick_offset() == pytest.approx(
        (STICK_RADIUS_M * math.cos(math.radians(330)), STICK_RADIUS_M * math.sin(math.radians(330)))
    )


def test_the_page_keys_mean_what_the_local_viewers_keys_mean():
    """Arrows steer relative to the camera (here looking along +y: left is -x), PageUp/PageDown
    change the speed by 0.25 m/s, 0 stops, digits choose the database."""
    c = WebControls(["loco", "zombie"], max_speed=4.0)
    c.on_page_key("arrowleft", camera_yaw=math.pi / 2)
    for _ in range(3):
        c.on_page_key("pageup", camera_yaw=0.0)
    c.on_page_key("pagedown", camera_yaw=0.0)
    assert c.command() == pytest.approx((180.0, 0.5))
    c.on_page_key("0", camera_yaw=0.0)
    assert c.command()[1] == 0.0
    c.on_page_key("2", camera_yaw=0.0)
    assert c.take_database() == "zombie" and c.take_database() is None
    c.on_database("nowhere")
    assert c.take_database() is None


def test_a_script_drives_and_the_page_only_switches_databases():
    c = WebControls(["loco", "zombie"], scripted=True)
    c.drive(90.0, 1.5)
    c.on_stick(1.0, 0.0)
    c.on_sliders(direction_deg=10.0, speed=0.5)
    c.on_page_key("arrowleft", camera_yaw=0.0)
    assert c.command() == pytest.approx((90.0, 1.5))
    c.on_database("zombie")
    assert c.take_database() == "zombie"


def test_command_log_throttles_a_drag_and_logs_where_it_settles(caplog):
    now = [0.0]
    log_command = CommandLog(every_s=0.5, clock=lambda: now[0])
    with caplog.at_level("INFO", logger="racon_warp.export.web"):
        assert log_command(0, 0.0, 0.0)
        assert not log_command(1, 0.0, 0.0)  # unchanged
        now[0] = 1.0
        assert log_command(30, 10.0, 1.0)  # a change after a quiet spell: at once
        now[0] = 1.1
        assert not log_command(33, 20.0, 1.0)  # dragged on: not yet
        now[0] = 1.6
        assert log_command(45, 25.0, 1.0)  # where it settled
    assert [r.getMessage() for r in caplog.records] == [
        "step 0: command 0 deg at 0.00 m/s",
        "step 30: command 10 deg at 1.00 m/s",
        "step 45: command 25 deg at 1.00 m/s",
    ]


def test_missing_extra_is_one_line(capsys, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "viser" else real(name, *a))
    assert main(["play", "ckpt.pt", "--web"]) == 2
    assert (
        capsys.readouterr().err == "racon: error: racon play --web needs the viser package: pip install -e '.[web]'\n"
    )


def test_the_display_scene_holds_every_character_and_its_ghost():
    """Character k is world 2k, its ghost world 2k + 1: poses land in those worlds' bodies,
    colours follow each character's database, only ghost shapes count as ghosts."""
    from racon_warp.export.scene import DisplayScene
    from racon_warp.export.style import database_color, ghost_color

    scene = DisplayScene(num_characters=3)
    nb, ns = scene.num_bodies, scene.shapes_per_world
    pos = np.arange(3 * nb * 3, dtype=np.float32).reshape(3, nb, 3)
    rot = np.tile(np.array([0.0, 0.0, 0.0, 1.0], np.float32), (3, nb, 1))
    scene.set_pose(pos, rot, -pos, rot)
    q = scene.state.body_q.numpy().reshape(3, 2, nb, 7)
    np.testing.assert_array_equal(q[:, 0, :, :3], pos)
    np.testing.assert_array_equal(q[:, 1, :, :3], -pos)
    scene.set_database("zombie")
    scene.set_database("cartwheel", 1)
    colors = scene.model.shape_color.numpy()
    np.testing.assert_allclose(colors[2 * ns], database_color("cartwheel"), atol=1e-6)  # character 1's first shape
    np.testing.assert_allclose(colors[3 * ns], ghost_color("cartwheel"), atol=1e-6)  # its ghost's
    np.testing.assert_allclose(colors[4 * ns], database_color("zombie"), atol=1e-6)  # character 2 kept zombie
    ghost = scene.is_ghost_shape(np.array([-1, 0, ns, 2 * ns, 3 * ns + 1, 5 * ns, 6 * ns]))
    assert ghost.tolist() == [
        False,
        False,
        True,
        False,
        True,
        True,
        False,
    ]  # no shape, char 0, ghost 0, char 1, ghost 1, ghost 2, ground


# -- the page in a real browser --------------------------------------------------------------------
CHROMIUM = pytest.mark.skipif(
    chromium_executable() is None, reason="no chromium (apt-get install -y chromium; .ci/run installs it)"
)
VISER = pytest.mark.skipif(
    __import__("importlib").util.find_spec("viser") is None,
    reason="the web extra is not installed (pip install -e '.[web]')",
)
PAGE_TIMEOUT_S = 120.0
"""Longest wait [s] for the page to show the character (software WebGL on a busy CPU)."""
STEP_TIMEOUT_S = 60.0
"""Longest wait [s] for the page's answer to one input."""
MIN_CHARACTER_PIXELS = 400
"""Pixels of the database's colour that count as the character being on screen (it covers thousands at 960x540)."""


def colour_pixels(png: bytes, rgb: tuple[float, float, float], width_share: float = 0.6) -> int:
    """Pixels of the left ``width_share`` of the screenshot (the GUI panel is on the right) whose
    colour has the hue of ``rgb`` (0-1) under any lighting: the same direction away from grey."""
    from PIL import Image

    image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), np.float64)
    image = image[:, : int(width_share * image.shape[1])]
    chroma = image - image.mean(axis=2, keepdims=True)
    target = np.asarray(rgb) * 255.0
    target = target - target.mean()
    strength = np.linalg.norm(chroma, axis=2)
    cosine = (chroma @ target) / np.maximum(strength * np.linalg.norm(target), 1e-9)
    return int(np.sum((cosine > 0.97) & (strength > 0.35 * np.linalg.norm(target))))


def wait_for(condition, timeout_s: float, what: str, poll_s: float = 0.5, log=lambda: ""):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}; the play's log:\n{log()[-2000:]}")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """An untrained checkpoint on two databases (blue locomotion, orange cartwheel)."""
    from racon_warp.learning.configs import get_config
    from racon_warp.motion import load_motion
    from racon_warp.motion.database import MotionDatabase
    from racon_warp.task.env import RaconEnv

    out = tmp_path_factory.mktemp("web")
    dbs = {}
    for name, file, contacts in (
        ("locomotion", "humanoid3d_walk.txt", "feet"),
        ("cartwheel", "humanoid3d_cartwheel.txt", "hands"),
    ):
        dbs[name] = MotionDatabase.build(
            name, [load_motion(motion_file(f"deepmimic/{file}")).resampled(30).ground_aligned()], contacts=contacts
        )
        dbs[name].save(out / f"{name}.npz")
    cfg = get_config("racon")
    trainer_of(cfg, RaconEnv(cfg.env, dbs, 1), None).checkpoints.save(out / "ckpt.pt")
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve(checkpoint, tmp_path, *extra):
    """``racon play --web`` of the untrained checkpoint on both databases in a child process,
    its stderr in ``tmp_path/play.err``; returns the process and a reader of that log. Used under
    the ``signals_as_at_a_terminal`` fixture: a child inherits an ignored SIGINT (a suite started
    with '&' from a script has one), and gets Ctrl-C as at a terminal only from a parent whose
    SIGINT has a handler. The child dumps every thread's stack on SIGABRT (faulthandler), which
    :func:`ended` sends to a play that does not end."""
    err_path = tmp_path / "play.err"
    env = {**os.environ, "PYTHONPATH": str(Path(racon_warp.__file__).parents[1]), "PYTHONFAULTHANDLER": "1"}
    argv = [sys.executable, "-m", "racon_warp.cli", "play", str(checkpoint / "ckpt.pt"), "--web", "--port", str(free_port()),
            "--db", str(checkpoint / "locomotion.npz"), str(checkpoint / "cartwheel.npz"), "--log", str(tmp_path / "retrievals.jsonl"), "--num-envs", "2", *extra]  # fmt: skip
    with open(err_path, "w") as err:
        play = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err, text=True, env=env, cwd=tmp_path)
    return play, lambda: err_path.read_text()


def ended(play, log, sent: signal.Signals, timeout_s: float = 60.0) -> str:
    """Send ``sent`` to the play and return its stdout once it exited; a play still running
    after ``timeout_s`` fails the test with its threads' stacks."""
    play.send_signal(sent)
    try:
        out, _ = play.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        play.send_signal(signal.SIGABRT)
        play.communicate(timeout=30)
        raise AssertionError(
            f"the play ran on {timeout_s:.0f} s after {sent.name}; its log and stacks:\n{log()[-6000:]}"
        ) from None
    return out


@CHROMIUM
@VISER
def test_the_page_shows_the_character_and_steers_it(checkpoint, tmp_path, signals_as_at_a_terminal):
    """``racon play --web`` in a subprocess, its page in headless Chromium: a screenshot shows the
    character in its database's colour; ArrowLeft pressed in the page turns the command to the
    camera's left (the page looks along +y: -x, 180 deg), as the play log says; key 2 switches to
    the second database, and the character turns its colour. Ctrl-C ends the play, exit 0."""
    from racon_warp.export.style import database_color

    play, log = serve(checkpoint, tmp_path)
    try:
        url = wait_for(
            lambda: (m := re.search(r"play in a browser: (http://\S+)", log())) and m[1],
            PAGE_TIMEOUT_S,
            "the play's URL in its log",
        )
        with Browser() as page:
            page.open(url)
            blue = wait_for(
                lambda: colour_pixels(page.screenshot(), database_color("locomotion")) > MIN_CHARACTER_PIXELS,
                PAGE_TIMEOUT_S,
                "the character on the page",
                log=log,
            )
            assert blue
            page.evaluate(
                "document.querySelectorAll('.mantine-Notification-closeButton').forEach(b => b.click())"
            )  # software-WebGL notice
            if os.environ.get("RACON_WEB_SCREENSHOT"):  # how docs/play_web.png is made
                Path(os.environ["RACON_WEB_SCREENSHOT"]).write_bytes(page.screenshot())
            assert re.findall(r"command (\d+) deg", log()) == ["0"]
            page.press("ArrowLeft")
            turned = wait_for(
                lambda: re.findall(r"step \d+: command (\d+) deg at 0.00 m/s", log())[1:],
                STEP_TIMEOUT_S,
                "the new direction in the play log",
                log=log,
            )
            # the camera's left, -x; viser's own arrow-key camera control turns the view a little with the press
            assert abs(int(turned[0]) - 180) <= LEFT_TOL_DEG, turned
            page.press("2")
            wait_for(
                lambda: "switching to database 'cartwheel'" in log(),
                STEP_TIMEOUT_S,
                "the database switch in the play log",
                log=log,
            )
            wait_for(
                lambda: colour_pixels(page.screenshot(), database_color("cartwheel")) > MIN_CHARACTER_PIXELS,
                STEP_TIMEOUT_S,
                "the character in the second database's colour",
                log=log,
            )
        out = ended(play, log, signal.SIGINT)  # Ctrl-C
    finally:
        if play.poll() is None:
            play.kill()
            play.wait()
    assert play.returncode == 0, log()
    assert (
        out.startswith("played ") and "x 2 characters" in out and "retrievals: locomotion" in out and "cartwheel" in out
    ), out
    assert "Traceback" not in log() and "viser" not in out  # viser's banner kept off stdout


@VISER
def test_kill_ends_a_served_play_like_ctrl_c(checkpoint, tmp_path, signals_as_at_a_terminal):
    """SIGTERM (``kill PID``: a play served in the background, a container's stop) ends a served
    play as Ctrl-C does, with no browser connected: exit 0, the summary, the log written, and a
    line naming the signal."""
    play, log = serve(checkpoint, tmp_path)
    try:
        wait_for(lambda: "step 0: command 0 deg" in log(), PAGE_TIMEOUT_S, "the first step in the play log")
        out = ended(play, log, signal.SIGTERM)
    finally:
        if play.poll() is None:
            play.kill()
            play.wait()
    assert play.returncode == 0, log()
    assert out.startswith("played ") and "x 2 characters" in out and "retrievals: locomotion" in out, out
    assert re.search(r"SIGTERM: the play ends after \d+ steps", log()) and "Traceback" not in log(), log()
    assert (tmp_path / "retrievals.jsonl").read_text().count("\n") >= 2  # each character's first retrieval
