"""Playing an (untrained) checkpoint headless: scripted commands, database switches to a plug-in,
USD and video export of the rollout, and bad input. CLI calls run in-process."""

import json
import re
import time

import numpy as np
import pytest
import torch

from racon_warp.cli import main
from racon_warp.export.viewer import (
    command_from_stick,
    database_for_key,
    direction_from_keys,
    speed_after_key,
)
from racon_warp.fileio.marks import MARK, written_by_racon

from ..conftest import motion_file, trainer_of

pytestmark = [
    pytest.mark.slow,
    pytest.mark.usefixtures("fresh_log_handlers"),
]  # builds worlds and trains, plays or evaluates through them

POS_TOL = 1e-4  # [m]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """Training databases, an untrained checkpoint on them, and the zombie plug-in built with
    ``racon db build`` from the real DeepMimic zombie walk."""
    from racon_warp.learning.configs import get_config
    from racon_warp.motion import load_motion
    from racon_warp.motion.database import MotionDatabase
    from racon_warp.task.env import RaconEnv

    out = tmp_path_factory.mktemp("play")
    dbs = {}
    for name, files, contacts in (
        ("locomotion", ("humanoid3d_walk.txt", "humanoid3d_run.txt"), "feet"),
        ("cartwheel", ("humanoid3d_cartwheel.txt",), "hands"),
    ):
        db = MotionDatabase.build(
            name,
            [load_motion(motion_file(f"deepmimic/{f}")).resampled(30).ground_aligned() for f in files],
            contacts=contacts,
        )
        db.save(out / f"{name}.npz")
        dbs[name] = db
    zombie = out / "plugins" / "zombie.npz"
    zombie.parent.mkdir()
    assert (
        main(
            [
                "db",
                "build",
                "zombie",
                "--from",
                str(motion_file("deepmimic/humanoid3d_zombie_walk.txt")),
                "--out",
                str(zombie),
                "--quiet",
            ]
        )
        == 0
    )
    cfg = get_config("racon")
    trainer_of(cfg, RaconEnv(cfg.env, dbs, 2), None).checkpoints.save(out / "ckpt.pt")
    return {
        "dir": out,
        "ckpt": str(out / "ckpt.pt"),
        "dbs": [str(out / "locomotion.npz"), str(out / "cartwheel.npz")],
        "zombie": str(zombie),
        "train_clips": sum(db.num_clips for db in dbs.values()),
        "zombie_clips": MotionDatabase.load(zombie).num_clips,
    }


def script(folder, commands, name="script.json", **top):
    path = folder / name
    path.write_text(json.dumps({"commands": commands, **top}))
    return str(path)


ISSUE_SCRIPT = [
    {"t": 0.0, "direction_deg": 0, "speed": 1.0},
    {"t": 3.0, "db": "zombie"},
    {"t": 4.0, "direction_deg": 90, "speed": 1.2},
]


def test_headless_play_switches_to_the_zombie_plugin(setup, tmp_path, capsys, monkeypatch):
    path = script(tmp_path, ISSUE_SCRIPT, duration_s=5.0)
    log = tmp_path / "retrievals.jsonl"
    from racon_warp.learning import checkpoint

    reads, read = [], checkpoint.read_archive
    monkeypatch.setattr(
        checkpoint, "read_archive", lambda path, *a, **k: reads.append(str(path)) or read(path, *a, **k)
    )
    rc = main(
        [
            "play",
            setup["ckpt"],
            "--headless",
            "--script",
            path,
            "--db",
            *setup["dbs"],
            setup["zombie"],
            "--log",
            str(log),
            "--quiet",
            "--json",
        ]
    )
    out = capsys.readouterr()
    assert rc == 0, out.err
    assert reads.count(str(setup["ckpt"])) == 1  # the checkpoint is read once: checked, then played from what was read
    summary = json.loads(out.out.strip().splitlines()[-1])
    assert summary["steps"] == 150 and summary["databases"] == ["locomotion", "cartwheel", "zombie"]
    events = [json.loads(line) for line in log.read_text().splitlines()]
    assert [e["step"] for e in events] == list(range(0, 150, 14))  # one retrieval per decision, every 14 steps
    assert written_by_racon(log)  # the next play --log replaces it without --overwrite
    # the script's one switch is announced; the start on the first database, which nobody asked for, is not
    assert "step 90: switching to database 'zombie'" in out.err and "step 0: switching" not in out.err, out.err
    switch = 90  # t = 3 s at 30 Hz
    before = [e for e in events if e["step"] < switch]
    after = [e for e in events if e["step"] >= switch]
    assert after and all(e["database"] == "zombie" for e in after)
    assert before and all(e["database"] == "locomotion" for e in before)  # the start database: the first --db
    # clip ids count within their database, not across every loaded one (the zombie clips come
    # after the training databases' in the retrieval table: global ids would all be >= train_clips)
    assert setup["zombie_clips"] <= setup["train_clips"]
    assert all(0 <= e["clip"] < setup["zombie_clips"] for e in after)
    assert summary["retrievals"] == {"locomotion": len(before), "zombie": len(after)}


def test_usd_export_matches_the_simulation(setup, tmp_path, capsys):
    """The USD stage of a 60-frame scripted rollout (zombie plug-in by path) against the live
    simulation state read after every step."""
    from pxr import Usd, UsdGeom

    from racon_warp.export.usd import write_usd
    from racon_warp.learning.policy import load_policy
    from racon_warp.rollout.play import PlaySession, load_play_databases, run_script, script_database_requests
    from racon_warp.rollout.script import load_script

    (tmp_path / "plugins").mkdir()
    (tmp_path / "plugins" / "zombie.npz").write_bytes(open(setup["zombie"], "rb").read())
    s = load_script(
        script(tmp_path, [{"t": 0.0, "direction_deg": 45, "speed": 1.5}, {"t": 1.0, "db": "plugins/zombie.npz"}])
    )
    runner = load_policy(setup["ckpt"]).open(2, databases=setup["dbs"])
    session = PlaySession(
        runner, extra_databases=load_play_databases(script_database_requests(s), runner.env.database_names)
    )
    live = []
    run_script(session, s, 60, progress=lambda k: live.append(runner.env.world.body_pos.clone().numpy()))
    rollout = session.trajectory().numpy()
    dones = rollout.dones
    assert rollout.num_steps == 60 and rollout.database_names == ("locomotion", "cartwheel", "zombie")
    np.testing.assert_array_equal(rollout.command_speed, 1.5)
    path = write_usd(rollout, tmp_path / "play.usda")
    stage = Usd.Stage.Open(str(path))
    compared = 0
    for e in range(2):
        clip = stage.GetPrimAtPath(f"/World/Character_{e}").GetAttribute("racon:clipId")
        assert clip.GetNumTimeSamples() == 60
        prim = stage.GetPrimAtPath(f"/World/Character_{e}")
        db, retrieved = prim.GetAttribute("racon:database"), prim.GetAttribute("racon:retrieved")
        decisions = [t for t in range(60) if retrieved.Get(t)]
        assert decisions == [0, 14, 28, 42, 56]
        assert [db.Get(t) for t in decisions[3:]] == ["zombie", "zombie"]  # every retrieval after the switch at t = 1 s
        for name in rollout.body_names:
            for root in ("Character", "Ghost"):
                prim = stage.GetPrimAtPath(f"/World/{root}_{e}/{name}")
                assert prim.GetAttribute("xformOp:translate").GetNumTimeSamples() == 60
        for k in range(60):
            if dones[k][e]:
                continue  # the live state after a reset is the next episode's
            cache = UsdGeom.XformCache(Usd.TimeCode(k))
            for b, name in enumerate(rollout.body_names):
                got = cache.GetLocalToWorldTransform(
                    stage.GetPrimAtPath(f"/World/Character_{e}/{name}")
                ).ExtractTranslation()
                np.testing.assert_allclose(np.array(got), live[k][e, b], atol=POS_TOL)
                compared += 1
    assert compared >= 15 * 60  # most frames were compared


def test_cli_exports_usd_and_a_3_s_gif_quickly(setup, tmp_path, capsys):
    from PIL import Image
    from pxr import Usd

    path = script(tmp_path, ISSUE_SCRIPT)
    usd = tmp_path / "demo.usd"
    assert (
        main(
            [
                "export",
                "usd",
                setup["ckpt"],
                "--script",
                path,
                "--frames",
                "60",
                "--out",
                str(usd),
                "--db",
                *setup["dbs"],
                setup["zombie"],
                "--quiet",
            ]
        )
        == 0
    )
    stage = Usd.Stage.Open(str(usd))
    assert stage.GetPrimAtPath("/World/Character_0").GetAttribute("racon:clipId").GetNumTimeSamples() == 60
    assert stage.GetRootLayer().comment == MARK  # racon's mark: exported again without --overwrite
    assert stage.GetPrimAtPath("/World/Ghost_0/pelvis").GetAttribute("xformOp:translate").GetNumTimeSamples() == 60

    gif = tmp_path / "demo.gif"
    t0 = time.perf_counter()
    rc = main(
        [
            "export",
            "video",
            setup["ckpt"],
            "--script",
            path,
            "--frames",
            "90",
            "--out",
            str(gif),
            "--db",
            *setup["dbs"],
            setup["zombie"],
            "--quiet",
        ]
    )
    seconds = time.perf_counter() - t0
    assert rc == 0, capsys.readouterr().err
    print(f"3 s GIF on CPU in {seconds:.1f} s")
    assert seconds < 60.0
    with Image.open(gif) as im:
        assert im.n_frames == 90 and im.size == (320, 240)
        total = 0
        for k in range(im.n_frames):
            im.seek(k)
            total += im.info["duration"]
        assert total == 3000


def test_bad_input_is_one_line_and_no_file(setup, tmp_path, capsys):
    good = script(tmp_path, ISSUE_SCRIPT[:1])
    bad_db = script(tmp_path, [{"t": 0.0, "speed": 1.0}, {"t": 1.0, "db": "dancing"}], name="bad_db.json")
    bad_entry = script(tmp_path, [{"t": 0.0, "speed": 1.0}, {"t": 0.5, "direction": 90}], name="bad_entry.json")
    missing_plugin = script(tmp_path, [{"t": 0.0, "db": "gone.npz"}], name="gone.json")
    not_ckpt = tmp_path / "not_a_checkpoint.pt"
    torch.save({"weights": 1}, not_ckpt)
    other = torch.load(setup["ckpt"], weights_only=False)
    other["skeleton"] = "0123456789abcdef"
    other_ckpt = tmp_path / "other_skeleton.pt"
    torch.save(other, other_ckpt)
    wrong = torch.load(setup["ckpt"], weights_only=False)
    actor = wrong["controller"]["actor_state_dict"]
    first = next(k for k in actor if k.endswith("weight"))
    actor[first] = torch.zeros(
        actor[first].shape[0], actor[first].shape[1] + 3
    )  # a policy for another observation layout
    wrong_ckpt = tmp_path / "other_observations.pt"
    torch.save(wrong, wrong_ckpt)
    out = tmp_path / "out"
    out.mkdir()
    dbs = ["--db", *setup["dbs"]]
    cases = [
        (
            ["export", "usd", setup["ckpt"], "--script", bad_db, "--out", str(out / "a.usda"), *dbs],
            f"{bad_db}: entry 1: unknown database 'dancing'",
        ),
        (
            ["export", "usd", setup["ckpt"], "--script", bad_entry, "--out", str(out / "a.usda"), *dbs],
            f"{bad_entry}: entry 1: unknown key(s) 'direction'",
        ),
        (
            ["play", setup["ckpt"], "--headless", "--script", missing_plugin, *dbs],
            f"{missing_plugin}: entry 0: database file not found: gone.npz",
        ),
        (
            ["export", "usd", str(not_ckpt), "--script", good, "--out", str(out / "a.usda"), *dbs],
            f"{not_ckpt}: checkpoint version None",
        ),
        (
            ["export", "video", str(other_ckpt), "--script", good, "--out", str(out / "a.gif"), *dbs],
            "trained on another skeleton",
        ),
        (
            ["export", "usd", str(wrong_ckpt), "--script", good, "--out", str(out / "a.usda"), *dbs],
            "does not match this configuration's networks",
        ),
        (
            ["export", "usd", setup["ckpt"], "--script", good, "--out", str(tmp_path / "no" / "a.usda"), *dbs],
            "folder " + str(tmp_path / "no") + " does not exist",
        ),
        (
            ["export", "video", setup["ckpt"], "--script", good, "--out", str(out / "a.webm"), *dbs],
            "must end in .gif or .mp4",
        ),
        (
            [
                "export",
                "usd",
                setup["ckpt"],
                "--script",
                good,
                "--out",
                str(out / "a.usda"),
                "--db",
                str(tmp_path / "none.npz"),
            ],
            "--db: database file not found",
        ),
        (["play", setup["ckpt"], "--headless", *dbs], "--headless needs --script FILE"),
        (
            ["export", "policy", str(wrong_ckpt), "--out", str(out / "policy")],
            "the controller in it does not match this configuration's networks",
        ),
        (
            [
                "train",
                "--resume",
                str(wrong_ckpt),
                "--num-envs",
                "2",
                "--iterations",
                "1",
                "--out",
                str(tmp_path / "resumed"),
                *(["--databases", *setup["dbs"]]),
            ],
            "the controller in it does not match this configuration's networks",
        ),
        (["plot", str(tmp_path / "no_run")], "run folder not found"),
    ]
    if "DISPLAY" not in __import__("os").environ:
        cases.append(
            (
                ["play", setup["ckpt"], *dbs],
                "the interactive viewer needs pyglet" if _no_pyglet() else "no display for the interactive viewer",
            )
        )
    for argv, needle in cases:
        rc = main(argv)
        err = capsys.readouterr().err
        errors = [line for line in err.splitlines() if line.startswith("racon: error: ")]
        assert rc == 2, (argv, err)
        # one error line, last; before it at most progress logs of what was built (never a traceback)
        assert (
            len(errors) == 1
            and needle in errors[0]
            and err.strip().splitlines()[-1] == errors[0]
            and "Traceback" not in err
        ), (needle, err)
    assert list(out.iterdir()) == []


def _no_pyglet():
    try:
        import pyglet  # noqa: F401
    except ImportError:
        return True
    return False


def test_steering_keys_and_stick():
    # camera looking along +y: up walks along +y, right along +x
    yaw = np.pi / 2
    assert direction_from_keys({"up"}, yaw) == pytest.approx(90.0)
    assert direction_from_keys({"right"}, yaw) == pytest.approx(0.0)
    assert direction_from_keys({"up", "left"}, yaw) == pytest.approx(135.0)
    assert direction_from_keys({"up", "down"}, yaw) is None and direction_from_keys(set(), yaw) is None
    assert direction_from_keys({"down"}, 0.0) == pytest.approx(180.0)  # camera along +x: down walks towards it
    assert speed_after_key(1.0, "plus") == 1.25 and speed_after_key(1.0, "minus") == 0.75
    assert speed_after_key(0.1, "minus") == 0.0 and speed_after_key(3.9, "equal", max_speed=4.0) == 4.0
    assert speed_after_key(2.0, "_0") == 0.0 and speed_after_key(2.0, "a") == 2.0
    names = ("locomotion", "cartwheel", "zombie")
    assert database_for_key("_1", names) == "locomotion" and database_for_key("num_3", names) == "zombie"
    assert (
        database_for_key("_4", names) is None
        and database_for_key("_0", names) is None
        and database_for_key("up", names) is None
    )
    assert command_from_stick(0.05, 0.05, yaw, 4.0) is None  # dead zone
    d, s = command_from_stick(0.0, 1.0, yaw, 4.0)
    assert d == pytest.approx(90.0) and s == pytest.approx(4.0)
    d, s = command_from_stick(-0.575, 0.0, 0.0, 4.0)
    assert d == pytest.approx(90.0) and s == pytest.approx(
        2.0
    )  # camera along +x: left is +y; half deflection past the dead zone


class FakeViewer:
    """The part of Newton's ViewerGL that run_viewer uses, driven by a schedule instead of a
    window: key presses (names) and held arrows per frame."""

    def __init__(self, frames, presses, held):
        from types import SimpleNamespace

        self.frames, self.presses, self.held = frames, presses, held
        self.camera = SimpleNamespace(yaw=90.0, pitch=-10.0, get_front=lambda: (0.0, 1.0, 0.0))
        self.renderer = SimpleNamespace(register_key_press=self._register)
        self.frame, self.logged, self.colors, self.closed = 0, [], [], False

    def _register(self, callback):
        self.callback = callback

    def set_model(self, model):
        self.model = model

    def set_world_offsets(self, spacing):
        self.world_spacing = tuple(spacing)

    def is_running(self):
        for key in self.presses.get(self.frame, ()):
            self.callback(key, 0)
        return self.frame < self.frames

    def is_paused(self):
        return False

    def is_key_down(self, key):
        return key in self.held(self.frame)

    def set_camera(self, pos, pitch, yaw):
        self.camera_pos = np.array(pos)

    def begin_frame(self, t):
        pass

    def log_state(self, state):
        self.logged.append(state.body_q.numpy().copy())
        self.colors.append(self.model.shape_color.numpy()[0].copy())

    def end_frame(self):
        self.frame += 1

    def close(self):
        self.closed = True


def test_viewer_loop_steers_switches_and_draws(setup, monkeypatch):
    from racon_warp.export import viewer as viewer_module
    from racon_warp.export.style import database_color
    from racon_warp.export.viewer import run_viewer
    from racon_warp.learning.policy import load_policy
    from racon_warp.rollout.play import PlaySession

    monkeypatch.setattr(viewer_module, "_key_name", lambda symbol: symbol)  # the fake viewer sends names
    runner = load_policy(setup["ckpt"]).open(1, databases=[*setup["dbs"], setup["zombie"]])
    session = PlaySession(runner)
    viewer = FakeViewer(40, presses={0: ["plus"] * 4, 20: ["_3"]}, held=lambda k: {"up"} if k < 10 else {"up", "right"})
    run_viewer(session, viewer=viewer, max_speed=4.0)
    assert viewer.closed and len(viewer.logged) == 40 and session.step_count == 40
    assert viewer.world_spacing == (0.0, 0.0, 0.0)  # the ghost drawn where it is (Newton's default spreads worlds)
    assert float(runner.env.commands.speed[0]) == pytest.approx(1.0)  # four presses of + (0.25 m/s each)
    # camera looking along +y: up + right walks diagonally between +y and +x
    np.testing.assert_allclose(runner.env.commands.direction[0].numpy(), [np.sqrt(0.5), np.sqrt(0.5)], atol=1e-6)
    assert [(e.step, e.database) for e in session.retrievals if e.step >= 20] == [(28, "zombie")]
    rollout = session.trajectory().numpy()
    np.testing.assert_allclose(viewer.logged[-1][:15, :3], rollout.body_pos[-1, 0], atol=1e-6)  # the character ...
    np.testing.assert_allclose(
        viewer.logged[-1][15:30, :3], rollout.ref_body_pos[-1, 0], atol=1e-6
    )  # ... and its ghost
    np.testing.assert_allclose(viewer.colors[-1], database_color("zombie"), atol=1e-6)
    np.testing.assert_allclose(viewer.camera_pos[:2], rollout.body_pos[-1, 0, 0, :2] - [0.0, 4.0], atol=1e-5)  # follows


def test_a_played_policy_builds_no_training_machinery(setup):
    """A trained policy opened to play (eval, play, export) is a Player: its learners carry the
    checkpoint's weights, and it holds no PPO, rollout storage, optimiser or discriminator
    trainer (whose replay is ~0.9 GB at N = 4,096)."""
    from racon_warp.learning.checkpoint import load_checkpoint
    from racon_warp.learning.player import Player
    from racon_warp.learning.policy import load_policy

    player = load_policy(setup["ckpt"]).open(2, databases=setup["dbs"])
    assert type(player) is Player and not any(
        hasattr(player, name) for name in ("controller", "disc_trainer", "run_iteration")
    )
    saved = load_checkpoint(setup["ckpt"])["controller"]["actor_state_dict"]
    ours = player.learners.controller_actor.state_dict()
    assert saved.keys() == ours.keys() and all(torch.equal(saved[k], ours[k]) for k in saved)
    extras = player.play_step()
    assert torch.isfinite(extras["body_pos"]).all() and bool(extras["retrieved"].all())


def test_the_play_summary_reads_as_a_newcomer_expects(setup, capsys):
    """'1 character' (not '1 characters'), the time the steps took, no note for developers
    ('capture graphs again') when a plug-in database is added, and no database switch logged at
    step 0 that the script did not ask for."""
    path = script(setup["dir"], [ISSUE_SCRIPT[0], {"t": 0.1, "db": setup["zombie"]}], name="one.json", duration_s=0.2)
    assert main(["play", setup["ckpt"], "--headless", "--script", path, "--db", *setup["dbs"], "--quiet"]) == 0
    out, err = capsys.readouterr()
    assert re.fullmatch(r"played 6 steps \(0\.2 s\) x 1 character in \d+\.\d s; retrievals: locomotion 1\n", out), out
    assert f"added database 'zombie' ({setup['zombie_clips']} clips)\n" in err and "capture graphs" not in err, err
    assert "step 3: switching to database 'zombie'" in err and "step 0: switching" not in err, err


def test_every_play_like_command_watches_for_kernel_compiles(setup, tmp_path, capsys, monkeypatch):
    """play, export usd/video (each phase: simulate, render) and eval start a compile notice
    before the work that may compile kernels, so a first run says it is compiling (the first
    video export compiled Newton's render kernel for 15 s without a word)."""
    from racon_warp.cli import console
    from racon_warp.cli import eval as eval_cli
    from racon_warp.cli import play as play_cli

    started = []

    class Watched(console.CompileNotice):
        def start(self):
            started.append(self)
            return super().start()

    for module in (play_cli, eval_cli):
        monkeypatch.setattr(module, "CompileNotice", Watched)
    path = script(tmp_path, ISSUE_SCRIPT[:1], duration_s=0.1)
    dbs = ["--db", *setup["dbs"]]
    for argv, phases in (
        (["play", setup["ckpt"], "--headless", "--script", path, *dbs], 1),
        (["export", "video", setup["ckpt"], "--script", path, "--out", str(tmp_path / "a.gif"), *dbs], 2),
        (["eval", setup["ckpt"], *dbs, "--num-envs", "2", "--seconds", "0.1"], 1),
    ):
        started.clear()
        assert main(argv) == 0, capsys.readouterr().err
        assert len(started) == phases and all(n.enabled for n in started), argv
        capsys.readouterr()


@pytest.mark.parametrize("sent", ["SIGINT", "SIGTERM"])
def test_ctrl_c_or_kill_ends_a_viewed_play_like_closing_its_window(
    setup, tmp_path, capsys, monkeypatch, signals_as_at_a_terminal, sent
):
    """A signal in the middle of a frame (here: while the frame is drawn) ends ``racon play``
    after that frame: exit 0, the summary, the --log written, the viewer closed, and a line that
    says which signal ended it. A KeyboardInterrupt raised where the signal landed would have
    been lost inside a __del__ now and then (a served play that ran on after its Ctrl-C)."""
    import signal

    from racon_warp.export import viewer as viewer_module

    monkeypatch.setattr(viewer_module, "check_viewer_available", lambda: None)
    viewer = FakeViewer(10**6, presses={}, held=lambda k: set())
    end_frame = viewer.end_frame

    def end_frame_signalled():
        end_frame()
        if viewer.frame == 12:
            signal.raise_signal(getattr(signal, sent))

    viewer.end_frame = end_frame_signalled
    real = viewer_module.run_viewer
    monkeypatch.setattr(viewer_module, "run_viewer", lambda *a, **k: real(*a, viewer=viewer, **k))
    log = tmp_path / "retrievals.jsonl"
    assert main(["play", setup["ckpt"], "--db", *setup["dbs"], "--log", str(log), "--quiet"]) == 0
    out, err = capsys.readouterr()
    assert viewer.closed and viewer.frame == 12
    assert out.startswith("played 12 steps (0.4 s) x 1 character") and f"; log {log}" in out, out
    assert f"{sent}: the play ends after 12 steps" in err, err
    assert log.read_text().count("\n") >= 1  # the retrieval at step 0
