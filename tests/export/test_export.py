"""Exporters on recorded arrays (no policy): USD stages, rendered frames, GIF/MP4, plots."""

import dataclasses
import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from racon_warp import quat
from racon_warp.character.skeleton import ASSET_PATH
from racon_warp.export.style import database_color, ghost_color
from racon_warp.rollout.trajectory import Trajectory

from ..conftest import motion_file

POS_TOL = 1e-4  # [m]


@pytest.fixture(scope="module")
def walk_db():
    from racon_warp.motion import load_motion
    from racon_warp.motion.database import MotionDatabase

    return MotionDatabase.build(
        "locomotion",
        [load_motion(motion_file("deepmimic/long/humanoid3d_long_walk1.txt")).resampled(30).ground_aligned()],
    )


def two_database_rollout(db, frames=60):
    """A replay whose second half uses database 1 (cartwheel)."""
    r = Trajectory.from_database(db, frames, ghost_offset=(0.2, -0.5, 0.0), database_names=("locomotion", "cartwheel"))
    database = r.database.copy()
    database[frames // 2 :] = 1
    return dataclasses.replace(r, database=database)


# -- USD ----------------------------------------------------------------------------------------
def test_usd_round_trip(walk_db, tmp_path):
    from pxr import Gf, Usd, UsdGeom

    from racon_warp.export.usd import write_usd

    r = two_database_rollout(walk_db)
    path = write_usd(r, tmp_path / "walk.usda")
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == 30 and stage.GetEndTimeCode() == 59
    char = stage.GetPrimAtPath("/World/Character_0")
    clip = char.GetAttribute("racon:clipId")
    assert clip.GetNumTimeSamples() == 60
    assert [clip.Get(t) for t in (0, 13, 14, 59)] == [int(r.clip[t, 0]) for t in (0, 13, 14, 59)]
    assert r.clip[13, 0] != r.clip[14, 0]  # a new clip every 14 frames
    assert (
        char.GetAttribute("racon:database").Get(29) == "locomotion"
        and char.GetAttribute("racon:database").Get(30) == "cartwheel"
    )
    for root, pos in (("Character_0", r.body_pos), ("Ghost_0", r.ref_body_pos)):
        for b, name in enumerate(r.body_names):
            prim = stage.GetPrimAtPath(f"/World/{root}/{name}")
            assert prim.GetAttribute("xformOp:translate").GetNumTimeSamples() == 60
            assert prim.GetAttribute("xformOp:orient").GetNumTimeSamples() == 60
            cache = UsdGeom.XformCache(Usd.TimeCode(45))
            got = np.array(cache.GetLocalToWorldTransform(prim).ExtractTranslation())
            np.testing.assert_allclose(got, pos[45, 0, b], atol=POS_TOL)
    geom = UsdGeom.Gprim(stage.GetPrimAtPath("/World/Character_0/torso/torso_geom"))
    assert tuple(geom.GetDisplayColorAttr().Get(29)[0]) == pytest.approx(database_color("locomotion"), abs=1e-6)
    assert tuple(geom.GetDisplayColorAttr().Get(30)[0]) == pytest.approx(database_color("cartwheel"), abs=1e-6)
    ghost = UsdGeom.Gprim(stage.GetPrimAtPath("/World/Ghost_0/torso/torso_geom"))
    assert ghost.GetDisplayOpacityAttr().Get()[0] == pytest.approx(0.35)
    assert tuple(ghost.GetDisplayColorAttr().Get(0)[0]) == pytest.approx(ghost_color("locomotion"), abs=1e-6)
    assert isinstance(ghost.GetDisplayColorAttr().Get(0)[0], Gf.Vec3f)
    from pxr import UsdValidation

    registry = UsdValidation.ValidationRegistry()
    errors = UsdValidation.ValidationContext(registry.GetOrLoadAllValidators()).Validate(stage)
    assert [e.GetMessage() for e in errors] == []  # USD's own validators (schema types, extents, stage metadata)


def test_usd_colour_samples_and_spacing(walk_db):
    from pxr import Usd, UsdGeom

    from racon_warp.export.usd import _change_points, build_stage

    np.testing.assert_array_equal(_change_points(np.array([0, 0, 0, 1, 1, 0, 0])), [0, 2, 3, 4, 5, 6])
    one = two_database_rollout(walk_db, 20)
    stage = build_stage(one.select([0, 0]), spacing=2.0)  # two copies of the character
    color = UsdGeom.Gprim(stage.GetPrimAtPath("/World/Character_1/head/head_geom")).GetDisplayColorAttr()
    assert color.GetTimeSamples() == [0.0, 9.0, 10.0, 19.0]
    for t, name in ((0, "locomotion"), (9, "locomotion"), (10, "cartwheel"), (19, "cartwheel")):
        assert tuple(color.Get(t)[0]) == pytest.approx(database_color(name), abs=1e-6)
    for e in (0, 1):
        cache = UsdGeom.XformCache(Usd.TimeCode(5))
        got = np.array(
            cache.GetLocalToWorldTransform(stage.GetPrimAtPath(f"/World/Ghost_{e}/head")).ExtractTranslation()
        )
        np.testing.assert_allclose(got, one.ref_body_pos[5, 0, 2] + [0.0, 2.0 * e, 0.0], atol=POS_TOL)


def test_usd_geometry_matches_the_mjcf(walk_db, tmp_path):
    """Capsule end points, sphere centres and box corners from the stage equal the MJCF's
    ``fromto``/``pos``/``size``, read independently from the XML and posed by the body frames."""
    from pxr import Usd, UsdGeom

    from racon_warp.export.usd import write_usd

    r = Trajectory.from_database(walk_db, 3)
    stage = Usd.Stage.Open(str(write_usd(r, tmp_path / "g.usdc")))
    frame = 2
    cache = UsdGeom.XformCache(Usd.TimeCode(frame))
    checked = 0
    for body in ET.parse(ASSET_PATH).getroot().iter("body"):
        b = r.body_names.index(body.get("name"))
        geom_xml = body.find("geom")
        prim = stage.GetPrimAtPath(f"/World/Character_0/{body.get('name')}/{geom_xml.get('name')}_geom")
        m = np.array(cache.GetLocalToWorldTransform(prim)).T  # USD matrices are row-vector

        def to_world(p, b=b):
            return (
                quat.rotate(r.body_rot[frame, 0, b].astype(np.float64), np.asarray(p, float)) + r.body_pos[frame, 0, b]
            )

        kind = geom_xml.get("type")
        if kind == "capsule":
            a, c = np.array(geom_xml.get("fromto").split(), float).reshape(2, 3)
            cap = UsdGeom.Capsule(prim)
            assert cap.GetRadiusAttr().Get() == pytest.approx(float(geom_xml.get("size")))
            h = cap.GetHeightAttr().Get() / 2
            ends = sorted([(m @ [0, 0, -h, 1])[:3], (m @ [0, 0, h, 1])[:3]], key=lambda p: p[2])
            want = sorted([to_world(a), to_world(c)], key=lambda p: p[2])
            np.testing.assert_allclose(ends, want, atol=POS_TOL)
        elif kind == "sphere":
            assert UsdGeom.Sphere(prim).GetRadiusAttr().Get() == pytest.approx(float(geom_xml.get("size")))
            np.testing.assert_allclose(
                (m @ [0, 0, 0, 1])[:3],
                to_world(np.array((geom_xml.get("pos") or "0 0 0").split(), float)),
                atol=POS_TOL,
            )
        else:
            half = np.array(geom_xml.get("size").split(), float)
            centre = np.array(geom_xml.get("pos").split(), float)
            np.testing.assert_allclose((m @ [1, -1, 1, 1])[:3], to_world(centre + half * [1, -1, 1]), atol=POS_TOL)
        checked += 1
    assert checked == 15


def test_usd_bad_output_leaves_nothing(walk_db, tmp_path, monkeypatch):
    from pxr import Sdf

    from racon_warp.export.usd import write_usd

    r = Trajectory.from_database(walk_db, 2)
    with pytest.raises(ValueError, match="does not exist"):
        write_usd(r, tmp_path / "nope" / "a.usda")
    with pytest.raises(ValueError, match="must end in .usd or .usda or .usdc"):
        write_usd(r, tmp_path / "a.txt")
    monkeypatch.setattr(Sdf.Layer, "Export", lambda self, path: False)
    with pytest.raises(ValueError, match="could not write"):
        write_usd(r, tmp_path / "a.usda")
    assert list(tmp_path.iterdir()) == []  # neither the output nor its temporary file


def test_trajectory_shapes_are_checked(walk_db):
    r = Trajectory.from_database(walk_db, 4)
    with pytest.raises(ValueError, match=r"Trajectory.clip must have shape \(4, 1\) \(T=4, N=1\), got \(4, 2\)"):
        dataclasses.replace(r, clip=np.zeros((4, 2), np.int32))
    with pytest.raises(ValueError, match="database indices must lie in"):
        dataclasses.replace(r, database=np.full((4, 1), 3, np.int32))


# -- video --------------------------------------------------------------------------------------
def test_camera_and_stick_geometry():
    from racon_warp.export.video import VideoConfig, follow_camera, look_at_quat, stick_position

    eye, target = np.array([0.0, -4.0, 1.6]), np.array([0.0, 0.0, 0.9])
    q = look_at_quat(eye, target)
    forward = quat.rotate(q, np.array([0.0, 0.0, -1.0]))  # the sensor camera looks along -z
    np.testing.assert_allclose(forward, (target - eye) / np.linalg.norm(target - eye), atol=1e-9)
    np.testing.assert_allclose(quat.rotate(q, np.array([1.0, 0.0, 0.0])), [1, 0, 0], atol=1e-9)  # +x is screen right
    assert stick_position(np.array([0.0, 1.0]), 2.0, eye, target, 4.0) == pytest.approx(
        (0.0, 0.5)
    )  # away from the camera: up
    assert stick_position(np.array([1.0, 0.0]), 8.0, eye, target, 4.0) == pytest.approx(
        (1.0, 0.0)
    )  # clipped at full deflection
    roots = np.zeros((60, 3))
    roots[30:, 0] = 2.0
    cfg = VideoConfig(smoothing_s=0.5)
    eye, target = follow_camera(roots, 30.0, cfg)
    alpha = 1 - np.exp(-1 / 15)  # first-order lag of 0.5 s at 30 Hz
    assert target[29, 0] == 0.0  # lags, then catches up
    np.testing.assert_allclose(target[30:, 0], 2.0 * (1 - (1 - alpha) ** np.arange(1, 31)), rtol=1e-9)
    np.testing.assert_allclose(eye[:, 1] - target[:, 1], -4.0)


def test_rendered_frames_show_character_colour_and_ghost(walk_db):
    from racon_warp.export.video import TrajectoryRenderer, VideoConfig, follow_camera

    cfg = VideoConfig(width=96, height=72, shadows=False)
    renderer = TrajectoryRenderer(cfg)
    r = Trajectory.from_database(walk_db, 1)
    eye, target = follow_camera(r.body_pos[:, 0, 0], 30.0, cfg)
    pos, rot = r.body_pos[0, 0], r.body_rot[0, 0]
    away = pos + np.array([0.0, 100.0, 0.0], np.float32)  # ghost far behind: invisible
    near = pos + np.array([0.3, -0.8, 0.0], np.float32)  # ghost between character and camera
    plain = renderer.render(pos, rot, away, rot, "locomotion", eye[0], target[0])
    ghosted = renderer.render(pos, rot, near, rot, "locomotion", eye[0], target[0])
    cart = renderer.render(pos, rot, away, rot, "cartwheel", eye[0], target[0])
    assert plain.shape == (72, 96, 3) and plain.dtype == np.uint8

    def share(img, color):
        c = np.asarray(color) / np.linalg.norm(color)
        rgb = img.reshape(-1, 3).astype(float) + 1e-6
        return float(np.mean((rgb / np.linalg.norm(rgb, axis=1, keepdims=True)) @ c > 0.995))

    blue, orange = database_color("locomotion"), database_color("cartwheel")
    assert share(plain, blue) > 0.01 and share(plain, orange) < 0.002
    assert share(cart, orange) > 0.01 and share(cart, blue) < 0.002
    changed = np.any(ghosted != plain, axis=-1)
    assert 0.005 < changed.mean() < 0.5  # the ghost covers some pixels ...
    # ... translucently: the changed pixels stay within reach of what was behind them
    diff = np.abs(ghosted.astype(int) - plain.astype(int))[changed]
    assert diff.max() < 0.5 * 255


def test_overlay_and_video_files(tmp_path, walk_db):
    from PIL import Image

    from racon_warp.export.video import draw_overlay, ffmpeg_executable, gif_durations_ms, write_video

    assert gif_durations_ms(90, 30.0)[:3] == [30, 40, 30] and sum(gif_durations_ms(90, 30.0)) == 3000
    blank = np.full((120, 160, 3), 200, np.uint8)
    a = draw_overlay(blank, database="zombie", speed=1.0, stick=(0.0, 1.0), time_s=0.0, clip=3)
    b = draw_overlay(blank, database="zombie", speed=1.0, stick=(1.0, 0.0), time_s=0.0, clip=3)
    c = draw_overlay(blank, database="cartwheel", speed=1.0, stick=(0.0, 1.0), time_s=0.0, clip=3)
    assert np.any(a != blank) and np.any(a[60:] != b[60:]) and np.any(a[:30] != c[:30])  # stick moves; swatch recolours
    np.testing.assert_array_equal(
        a[6, 6], np.round(255 * np.array(database_color("zombie")))
    )  # the swatch (pad 3, size 6 at this scale)
    frames = [np.full((64, 80, 3), k * 20, np.uint8) for k in range(10)]
    gif = write_video(frames, tmp_path / "v.gif", 30.0)
    with Image.open(gif) as im:
        assert im.n_frames == 10 and im.size == (80, 64)
    if ffmpeg_executable() is not None:
        mp4 = write_video(frames, tmp_path / "v.mp4", 30.0)
        assert mp4.stat().st_size > 0
    with pytest.raises(ValueError, match="must end in .gif or .mp4"):
        write_video(frames, tmp_path / "v.avi", 30.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.gif"] + (["v.mp4"] if ffmpeg_executable() else [])


# -- plots --------------------------------------------------------------------------------------
def test_plot_from_jsonl_and_tensorboard(tmp_path):
    from PIL import Image
    from torch.utils.tensorboard import SummaryWriter

    from racon_warp.export.plot import load_run_scalars, panel_tags, plot_run

    run = tmp_path / "run"
    (run / "tensorboard").mkdir(parents=True)
    writer = SummaryWriter(log_dir=str(run / "tensorboard"))
    for it in range(1, 6):
        writer.add_scalar("reward/r_g", 0.1 * it, it)
        writer.add_scalar("disc/accuracy_demo", 0.9, it)
        writer.add_scalar("episode/mean_length_s", 2.0 + it, it)
    writer.close()
    with open(run / "metrics.jsonl", "w") as f:
        for it in range(1, 6):
            f.write(
                json.dumps(
                    {"iteration": it, "reward/r_g": 1.0 * it, "perf/env_steps_per_s": 1000.0, "note": "text is skipped"}
                )
                + "\n"
            )
    series = load_run_scalars(run)
    np.testing.assert_allclose(series["reward/r_g"][1], [1, 2, 3, 4, 5])  # JSONL wins over TensorBoard
    np.testing.assert_allclose(series["episode/mean_length_s"][1], [3, 4, 5, 6, 7], rtol=1e-6)
    titles = [p.title for p, _ in panel_tags(series)]
    assert titles == [
        "Rewards (mean per step)",
        "Episode length [s]",
        "Discriminator accuracy",
        "Throughput [env-steps/s]",
    ]
    out = plot_run(run)
    with Image.open(out) as im:
        assert out == run / "curves.png" and im.size[0] > 600


def test_plot_bad_runs(tmp_path):
    from racon_warp.export.plot import load_run_scalars, plot_run

    with pytest.raises(FileNotFoundError, match="run folder not found"):
        load_run_scalars(tmp_path / "none")
    with pytest.raises(ValueError, match="no training scalars"):
        load_run_scalars(tmp_path)
    (tmp_path / "metrics.jsonl").write_text('{"iteration": 1, "reward/r_g": 1}\n{"reward/r_g": 2}\n')
    with pytest.raises(ValueError, match=r"metrics.jsonl: line 2: expected an object with an 'iteration' key"):
        plot_run(tmp_path)
    assert not (tmp_path / "curves.png").exists()


def test_database_colours_are_stable():
    from racon_warp.motion.registry import DatabaseRef

    # by the key a database is known by: a plug-in file is its stem wherever it lies
    assert database_color("zombie") == database_color(DatabaseRef.parse("/data/plugins/zombie.npz").key)
    assert database_color("my_dance") == database_color("my_dance") != database_color("locomotion")
    assert database_color("my_dance") != database_color("my_walk")
    assert all(0 <= c <= 1 for c in ghost_color("my_dance"))


def test_plot_panels_are_readable():
    """Counts and shares never share an axis (the 'Episodes' panel drew ~40 episodes and 0-1
    shares together, the shares flat on the floor); every y axis names its unit; share panels
    span [0, 1]; no legend lies over its curves."""
    from racon_warp.export.plot import draw_run, panel_tags

    its = np.arange(1, 6)
    series = {
        "episode/finished": (its, 40.0 + its), "episode/fall_share": (its, 0.1 * its), "episode/reference_far_share": (its, 0.9 - 0.1 * its),
        "episode/terminations_per_env": (its, 2.0 + 0 * its), "controller/value": (its, 35.0 - its), "controller/entropy": (its, 14.0 + 0 * its),
        "controller/surrogate": (its, 0.01 * its), "retrieval/distinct_clips": (its, 50.0 + its), "retrieval/weight_mean": (its, 1.0 + 0 * its),
        "disc/accuracy_demo": (its, 0.9 - 0.1 * its),
    }  # fmt: skip
    panels = {tag: panel for panel, tags in panel_tags(series) for tag in tags}
    assert set(panels) == set(series)
    for a, b in (("episode/finished", "episode/fall_share"), ("controller/value", "controller/entropy"), ("controller/value", "controller/surrogate"),
                 ("retrieval/distinct_clips", "retrieval/weight_mean"), ("episode/finished", "episode/terminations_per_env")):  # fmt: skip
        assert panels[a] is not panels[b], (a, b)
    fig = draw_run(series, "run")
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    for ax in (ax for ax in fig.axes if ax.get_visible()):
        assert ax.get_ylabel(), ax.get_title()
        if "share" in ax.get_ylabel():
            assert ax.get_ylim()[0] <= 0.0 and ax.get_ylim()[1] >= 1.0, ax.get_title()
        legend = ax.get_legend().get_window_extent(renderer)
        assert not legend.overlaps(ax.get_window_extent(renderer)), ax.get_title()
