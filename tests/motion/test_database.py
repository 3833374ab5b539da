import json

import numpy as np
import pytest
import torch

from racon_warp import cli
from racon_warp.motion import MotionError, load_motion
from racon_warp.motion.database import MotionDatabase
from racon_warp.motion.features import FEATURE_DIM, retrieval_features
from racon_warp.motion.registry import (
    DEFAULT_MOTIONS,
    EXAMPLES,
    PYPI_SOURCE,
    RECIPES,
    build_database,
    database_path,
    motion_files,
    resolve_database,
)

from ..conftest import motion_file


def test_locomotion_database_from_the_default_motion_set(tmp_path, capsys):
    """A fresh clone builds the locomotion database offline from racon_warp/assets/motions alone."""
    out = tmp_path / "loco.npz"
    assert cli.main(["db", "build", "locomotion", "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    assert cli.main(["db", "info", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["clips"] >= 4000 and summary["key_dim"] == FEATURE_DIM
    for label in ("walk", "run", "jog", "long_walk1", "long_walk1_mirror", "long_walk3", "turn_left0", "0walk_forward"):
        assert label in summary["labels"], label
    assert not {"zombie_walk", "long_zombie", "cartwheel", "stealthy_walk"} & set(summary["labels"])
    db = MotionDatabase.load(out)
    db.save(tmp_path / "again.npz")
    again = MotionDatabase.load(tmp_path / "again.npz")
    for name in ("keys", "clip_start", "root_pos", "root_rot", "dofs", "body_pos", "frame_motion"):
        assert np.array_equal(getattr(db, name), getattr(again, name)), name
        assert getattr(db, name).dtype == getattr(again, name).dtype
    assert db.summary() == again.summary()


def test_keys_equal_the_runtime_feature_function():
    walk = load_motion(motion_file("deepmimic/humanoid3d_walk.txt")).resampled(30).ground_aligned()
    db = MotionDatabase.build("walk", [walk], stride=2)
    k = 3
    s = db.clip_start[k]
    key_ids = walk.skeleton.key_body_ids
    t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float64))[None]  # noqa: E731
    q = retrieval_features(
        t(walk.root_pos[s]),
        t(walk.root_rot[s]),
        t(walk.root_lin_vel[s]),
        t(walk.root_ang_vel[s]),
        t(walk.body_pos[s][key_ids]),
        t(walk.root_lin_vel[s : s + 15].mean(0)),
    )
    np.testing.assert_allclose(db.keys[k], q[0].numpy(), atol=1e-5)
    assert db.num_clips == len(range(0, walk.num_frames - 15, 2))


def test_bad_database_files(tmp_path):
    walk = load_motion(motion_file("deepmimic/humanoid3d_walk.txt"))
    db = MotionDatabase.build("walk", [walk])
    path = db.save(tmp_path / "walk.npz")
    z = dict(np.load(path))
    z["schema_version"] = np.array(99)
    np.savez(tmp_path / "old.npz", **z)
    with pytest.raises(MotionError, match="schema version 99"):
        MotionDatabase.load(tmp_path / "old.npz")
    z = dict(np.load(path))
    z["skeleton"] = np.array("0123456789abcdef")
    np.savez(tmp_path / "other.npz", **z)
    with pytest.raises(MotionError, match="another skeleton"):
        MotionDatabase.load(tmp_path / "other.npz")
    with pytest.raises(KeyError, match="unknown database 'dragons'"):
        resolve_database("dragons")


def test_failed_build_leaves_no_file(tmp_path, capsys):
    bad = tmp_path / "broken.txt"
    bad.write_text('{"Frames": [[0.03, 1, 2]]}')
    out = tmp_path / "db.npz"
    assert cli.main(["db", "build", "mine", "--from", str(bad), "--out", str(out), "--quiet"]) == 2
    assert "broken.txt: frame 0: expected 44 numbers" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == [bad]


def test_zombie_is_a_plugin_outside_the_default_set():
    with pytest.raises(ValueError, match="not part of the default motion set.*examples/zombie"):
        build_database("zombie")
    assert not motion_files([DEFAULT_MOTIONS], RECIPES["zombie"].patterns)
    db = build_database("zombie", [EXAMPLES / "zombie"])
    assert set(db.clip_labels) == {"zombie_walk", "long_zombie"}


def test_every_default_recipe_finds_its_files():
    """Each named database with a default source has files in racon_warp/assets/motions; licence files and
    the skeleton description (``_characters``) are never taken for motions."""
    for name, recipe in RECIPES.items():
        if recipe.default_source:
            assert motion_files([DEFAULT_MOTIONS], recipe.patterns), name
    every = motion_files([DEFAULT_MOTIONS])
    assert len(every) == 18 and not [f for f in every if "LICENSE" in f.name or "_characters" in f.parts]


def test_named_database_cache_follows_the_recipe(tmp_path, monkeypatch):
    """The cache file of a named database changes with its recipe, so a stale build is never reused."""
    from dataclasses import replace

    from racon_warp.motion import registry

    monkeypatch.setattr(registry, "CACHE_DIR", tmp_path)
    before = database_path("cartwheel")
    assert before.parent == tmp_path / "databases" and before.name.startswith("cartwheel-")
    db = resolve_database("cartwheel")
    assert before.is_file() and db.num_clips == MotionDatabase.load(before).num_clips
    monkeypatch.setitem(registry.RECIPES, "cartwheel", replace(RECIPES["cartwheel"], description="changed"))
    assert database_path("cartwheel") != before


def test_pypi_source_is_only_fetched_on_request(tmp_path, monkeypatch):
    """``pypi:pybullet`` is the one source that downloads; the default build never calls it."""
    from racon_warp.motion import registry

    calls = []
    monkeypatch.setattr(registry, "pybullet_data_root", lambda: calls.append(1) or DEFAULT_MOTIONS)
    build_database("cartwheel")
    assert calls == []
    assert build_database("cartwheel", [PYPI_SOURCE]).num_clips > 0 and calls == [1]


def test_database_refs_are_told_apart_once(tmp_path, monkeypatch):
    """A registry name, a .npz file and a folder of motion files are told apart in one place,
    known by one key each; a missing file fails its check before anything loads; a checkpoint's
    training databases from another machine fall back to the registry database of their name."""
    from racon_warp.errors import UnknownNameError
    from racon_warp.motion.registry import DatabaseRef, resolve_databases, training_database_refs

    from ..conftest import motion_file

    folder = tmp_path / "zombie_clips"
    folder.mkdir()
    (folder / "humanoid3d_zombie_walk.txt.gz").write_bytes(
        motion_file("deepmimic/humanoid3d_zombie_walk.txt").read_bytes()
    )
    monkeypatch.chdir(tmp_path)
    (tmp_path / "locomotion").mkdir()  # a folder named like a recipe: the name still wins
    refs = [DatabaseRef.parse(t) for t in ("locomotion", "runs/mine.npz", str(folder), "./locomotion")]
    assert [(r.kind, r.key) for r in refs] == [
        ("name", "locomotion"),
        ("file", "mine"),
        ("folder", "zombie_clips"),
        ("folder", "locomotion"),
    ]
    with pytest.raises(UnknownNameError, match="unknown database 'nosuch': use one of locomotion"):
        DatabaseRef.parse("nosuch")
    with pytest.raises(FileNotFoundError, match="--db: database file not found: runs/mine.npz"):
        refs[1].check("--db: ")
    dbs = resolve_databases([str(folder)])
    assert list(dbs) == ["zombie_clips"] and dbs["zombie_clips"].num_clips > 0
    here = training_database_refs(["/elsewhere/locomotion.npz", str(folder)], "ckpt.pt")
    assert [(r.kind, r.key) for r in here] == [("name", "locomotion"), ("folder", "zombie_clips")]
    with pytest.raises(
        FileNotFoundError,
        match="ckpt.pt: its training database '/elsewhere/loco.npz' is not here; name the databases with --db",
    ):
        training_database_refs(["/elsewhere/loco.npz"], "ckpt.pt")
