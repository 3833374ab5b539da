"""Issue 34, outputs: racon replaces only what it wrote and writes nothing through a link, so
the user's files stay byte for byte."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from racon_warp.cli import main

from ..conftest import motion_file
from ..readers.test_hostile_files import refused

pytestmark = pytest.mark.usefixtures("fresh_log_handlers")


def test_a_user_npz_with_database_member_names_is_not_replaced(tmp_path, capsys):
    """Member names are not a mark: an ``.npz`` of the user's holding ``schema_version``,
    ``feature_names`` and ``keys`` was taken for a database and replaced without --overwrite."""
    user = tmp_path / "mine.npz"
    np.savez(user, schema_version=np.array(3), feature_names=np.array(["a"]), keys=np.zeros((2, 2)))
    before = user.read_bytes()
    src = motion_file("deepmimic/humanoid3d_walk.txt")
    refused(
        capsys,
        f"{user} exists and is not a motion database written by racon; pass --overwrite to replace it",
        "db",
        "build",
        "walk",
        "--from",
        src,
        "--out",
        user,
    )
    assert user.read_bytes() == before
    ours = tmp_path / "ours.npz"
    assert main(["db", "build", "walk", "--from", str(src), "--out", str(ours), "--quiet"]) == 0
    assert (
        main(["db", "build", "walk", "--from", str(src), "--out", str(ours), "--quiet"]) == 0
    )  # racon's own is rebuilt in place


def test_a_user_file_that_looks_like_a_temporary_is_kept(tmp_path):
    from racon_warp.motion.database import MotionDatabase
    from racon_warp.motion.registry import build_database

    user = tmp_path / ".walk.npz.backup.tmp"
    user.write_bytes(b"the user's")
    os.utime(user, (time.time() - 3600, time.time() - 3600))
    db = build_database("walk", [motion_file("deepmimic/humanoid3d_walk.txt")])
    db.save(tmp_path / "walk.npz")
    assert user.read_bytes() == b"the user's"
    assert MotionDatabase.load(tmp_path / "walk.npz").num_clips == db.num_clips


def test_a_run_folder_log_that_is_a_link_is_refused_before_the_run(tmp_path):
    """``racon train --resume DIR --out DIR`` appended to wherever DIR/metrics.jsonl pointed."""
    from racon_warp.errors import RaconError
    from racon_warp.learning.logger import RunLogger, open_log

    outside = tmp_path / "outside.txt"
    outside.write_text("the user's\n")
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.jsonl").symlink_to(outside)
    with pytest.raises(RaconError, match=rf"{run / 'metrics.jsonl'} is a symbolic link"):
        RunLogger(run)
    with pytest.raises(RaconError, match="is a symbolic link"):
        open_log(run / "metrics.jsonl")  # and the append itself never follows one
    (run / "metrics.jsonl").unlink()
    os.link(outside, run / "metrics.jsonl")
    with pytest.raises(RaconError, match="has other hard links"):
        RunLogger(run)
    assert outside.read_text() == "the user's\n"
