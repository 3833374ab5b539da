"""A newcomer's typos and missing files are answered before Warp or torch start (their import
takes seconds): one line, exit 2, within a second."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import racon_warp
from racon_warp.cli import main

FAST_S = 1.0
"""Longest answer to a typo [s] (the issue's bar; Warp and torch alone take several)."""


def answer_without_torch(tmp_path, *argv):
    """(exit status, stderr, seconds, whether torch or warp was imported) of ``racon ARGV`` in a
    fresh interpreter, run in ``tmp_path``."""
    code = (
        "import json, sys, time; from racon_warp.cli import main; t = time.perf_counter(); "
        f"rc = main({list(argv)!r}); "
        "print(json.dumps([rc, time.perf_counter() - t, [m for m in ('torch', 'warp', 'newton') if m in sys.modules]]))"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(racon_warp.__file__).parents[1])}  # this checkout, from another folder
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, env=env, timeout=120)
    rc, seconds, heavy = json.loads(r.stdout.strip().splitlines()[-1])
    return rc, r.stderr, seconds, heavy


@pytest.fixture
def folder(tmp_path):
    (tmp_path / "loco.npz").write_bytes(b"PK\x05\x06" + bytes(18))  # an empty zip: not a checkpoint
    (tmp_path / "notes.pt").write_text("my notes")
    (tmp_path / "run").mkdir()
    (tmp_path / "demo.json").write_text('{"commands": [{"t": 0.0, "direction_deg": 0, "speed": 1.0}]}')
    return tmp_path


@pytest.mark.parametrize(
    "argv, needle",
    [
        (("eval", "typo.pt"), "checkpoint not found: typo.pt"),
        (("eval", "notes.pt"), "notes.pt: not a racon checkpoint (not a file written by torch.save)"),
        (("eval", "loco.npz"), "loco.npz: not a racon checkpoint (a zip file, but not one written by torch.save)"),
        (("eval", "run"), "no checkpoint in run (no model_*.pt"),
        (("eval", "notes.pt", "--db", "zombi"), "not a racon checkpoint"),
        (("play", "typo.pt", "--headless", "--script", "demo.json"), "checkpoint not found: typo.pt"),
        (("export", "video", "typo.pt", "--script", "demo.json", "--out", "a.gif"), "checkpoint not found"),
        (("export", "policy", "typo.pt", "--out", "x"), "checkpoint not found"),
        (("train", "--databases", "zombi", "--out", "r"), "unknown database 'zombi'"),
        (("train", "--resume", "typo.pt", "--out", "r"), "checkpoint not found: typo.pt"),
        (("db", "info", "zombie.npx"), "database file not found: zombie.npx"),
    ],
)
def test_typos_are_refused_before_warp_and_torch_start(folder, argv, needle):
    rc, err, seconds, heavy = answer_without_torch(folder, *argv)
    assert rc == 2 and err.startswith("racon: error: ") and needle in err and err.count("\n") == 1, err
    assert heavy == [] and seconds <= FAST_S, (heavy, seconds)


def test_an_unknown_database_of_a_real_checkpoint_is_refused_before_torch(tmp_path):
    """``racon eval CKPT --db zombi`` with a checkpoint that passes the quick look: the database
    name is refused before torch starts, and so is a missing play script."""
    import zipfile

    with zipfile.ZipFile(tmp_path / "ckpt.pt", "w") as z:  # the layout torch.save writes
        z.writestr("archive/data.pkl", b".")
    rc, err, seconds, heavy = answer_without_torch(tmp_path, "eval", "ckpt.pt", "--db", "zombi")
    assert rc == 2 and "unknown database 'zombi'" in err and heavy == [] and seconds <= FAST_S, (err, heavy, seconds)
    rc, err, _, heavy = answer_without_torch(tmp_path, "play", "ckpt.pt", "--headless", "--script", "nope.json")
    assert rc == 2 and "play script not found: nope.json" in err and heavy == [], err


def test_a_file_given_as_a_database_says_what_it_is(capsys, tmp_path):
    """A missing path is 'not found', an existing file of another kind is 'not a motion
    database', a plain word is an unknown name."""
    (tmp_path / "clip.txt").write_text("x")
    for value, needle in (
        (str(tmp_path / "zombie.npx"), "database file not found"),
        (str(tmp_path / "clip.txt"), "is not a motion database"),
        ("zombi", "unknown database 'zombi'"),
    ):
        assert main(["db", "info", value]) == 2
        assert needle in capsys.readouterr().err
