"""Untrusted files run no code, bad numbers are refused at the boundary, and every user error is
one ``racon: error:`` line with exit status 2 (the cases of issue 13, run in-process)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from racon_warp.cli import main, user_message
from racon_warp.errors import RaconError
from racon_warp.fileio.files import atomic_write, make_temp_dir
from racon_warp.learning.checkpoint import (
    CHECKPOINT_VERSION,
    CheckpointError,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from racon_warp.motion import MotionError, load_motion
from racon_warp.motion.database import MotionDatabase

from ..conftest import motion_file
from ..motion_writers import write_amp_npy


def run(capsys, *argv) -> tuple[int, list[str]]:
    """``racon ARGV`` in this process: exit status and the lines it wrote to stderr."""
    capsys.readouterr()
    code = main([str(a) for a in argv])
    return code, capsys.readouterr().err.strip().splitlines()


def assert_one_error(code: int, err: list[str], needle: str) -> None:
    errors = [line for line in err if line.startswith("racon: error:")]
    assert code == 2, err
    assert len(errors) == 1 and needle in errors[0], err
    assert not any("Traceback" in line or "usage:" in line for line in err), err


class Payload:
    """Pickles as a call that creates ``marker``: what a malicious file would run."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.fixture
def marker(tmp_path):
    path = tmp_path / "PAYLOAD_RAN"
    yield path
    assert not path.exists(), "a payload in a data file ran"


@pytest.fixture(scope="module")
def walk():
    return load_motion(motion_file("deepmimic/humanoid3d_walk.txt")).resampled(30).ground_aligned()


@pytest.fixture(scope="module")
def db_path(walk, tmp_path_factory):
    return MotionDatabase.build("walk", [walk]).save(tmp_path_factory.mktemp("db") / "walk.npz")


def listing(folder) -> set[str]:
    return {p.name for p in folder.iterdir()}


# -- code execution from data files -----------------------------------------------------------
def test_amp_npy_payload_is_refused_as_a_file_and_in_a_folder(capsys, tmp_path, marker):
    evil = tmp_path / "motions" / "evil.npy"
    evil.parent.mkdir()
    shutil.copy(motion_file("deepmimic/humanoid3d_walk.txt"), evil.parent / "walk.txt.gz")
    np.save(evil, np.array({"rotation": Payload(marker), "fps": 30}, dtype=object), allow_pickle=True)
    with pytest.raises(MotionError, match="evil.npy: AMP motion file refused: pickled object of type posix.system"):
        load_motion(evil)
    for source in (evil, evil.parent):
        code, err = run(
            capsys, "db", "build", "test", "--from", source, "--out", tmp_path / "out" / "db.npz", "--quiet"
        )
        assert_one_error(code, err, "evil.npy: AMP motion file refused: pickled object of type posix.system")
        assert not (tmp_path / "out").exists() or not listing(tmp_path / "out")


@pytest.mark.filterwarnings(
    "ignore:the matrix subclass:PendingDeprecationWarning"
)  # the crafted fixture is an np.matrix on purpose
def test_amp_npy_payload_inside_an_array_is_refused(tmp_path, marker):
    # the payload as an element of a nested object array, and as an ndarray subclass
    np.save(
        tmp_path / "nested.npy",
        np.array({"x": np.array([Payload(marker)], dtype=object)}, dtype=object),
        allow_pickle=True,
    )
    with pytest.raises(MotionError, match="refused: pickled object of type posix.system"):
        load_motion(tmp_path / "nested.npy")
    np.save(tmp_path / "matrix.npy", np.array({"rotation": np.matrix([[1.0]])}, dtype=object), allow_pickle=True)
    with pytest.raises(MotionError, match="refused: pickled object of type numpy.*matrix"):
        load_motion(tmp_path / "matrix.npy")


@pytest.fixture(scope="module")
def amp_path(walk, tmp_path_factory):
    """An AMP ``.npy`` of the repository's walk (no third-party AMP files are in the repository)."""
    path = tmp_path_factory.mktemp("amp") / "amp_humanoid_walk.npy"
    write_amp_npy(walk, path)
    return path


def test_real_amp_files_still_load_identically(amp_path):
    path = amp_path
    m = load_motion(path)
    reference = np.load(path, allow_pickle=True).item()  # trusted file: the reference reader
    np.testing.assert_allclose(m.root_pos, reference["root_translation"]["arr"], atol=1e-6)
    assert m.fps == float(reference["fps"]) and m.num_frames == len(reference["rotation"]["arr"])


def test_checkpoint_payload_is_refused(capsys, tmp_path, marker):
    evil = tmp_path / "evil.pt"
    torch.save({"version": 1, "controller": Payload(marker)}, evil)
    with pytest.raises(CheckpointError, match="evil.pt: checkpoint refused: pickled object of type posix.system"):
        load_checkpoint(evil)
    code, err = run(capsys, "export", "policy", evil, "--out", tmp_path / "exported")
    assert_one_error(code, err, "checkpoint refused: pickled object of type posix.system")
    assert err[-1].endswith("posix.system")
    code, err = run(capsys, "train", "--resume", evil, "--out", tmp_path / "run", "--iterations", "1")
    assert_one_error(code, err, "checkpoint refused: pickled object of type posix.system")
    assert not (tmp_path / "exported").exists() and not (tmp_path / "run").exists()


def test_npz_with_a_pickled_object_is_refused(capsys, db_path, tmp_path, marker):
    z = dict(np.load(db_path))
    z["keys"] = np.array([Payload(marker)], dtype=object)
    np.savez(tmp_path / "evil_db.npz", **z)
    np.savez(
        tmp_path / "evil_amass.npz",
        poses=np.array([Payload(marker)], dtype=object),
        trans=np.zeros((1, 3)),
        mocap_framerate=np.array(30.0),
    )
    with pytest.raises(RaconError, match="evil_db.npz: field 'keys': holds Python objects"):
        MotionDatabase.load(tmp_path / "evil_db.npz")
    with pytest.raises(RaconError, match="evil_amass.npz: field 'poses': holds Python objects"):
        load_motion(tmp_path / "evil_amass.npz")
    code, err = run(capsys, "db", "info", tmp_path / "evil_db.npz")
    assert_one_error(code, err, "holds Python objects")


# -- bad numbers -------------------------------------------------------------------------------
def test_database_with_nan_keys_is_refused_before_training(capsys, db_path, tmp_path):
    z = dict(np.load(db_path))
    z["keys"][[0, 3, 6, 9, 12]] = np.nan
    np.savez(tmp_path / "nan.npz", **z)
    code, err = run(capsys, "db", "info", tmp_path / "nan.npz")
    assert_one_error(code, err, "nan.npz: field 'keys', clip 0: value nan is not finite")
    code, err = run(
        capsys, "train", "--databases", tmp_path / "nan.npz", "--out", tmp_path / "run", "--iterations", "1", "--quiet"
    )
    assert_one_error(code, err, "nan.npz: field 'keys', clip 0")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    "field, change, needle",
    [
        ("root_pos", lambda v: v.__setitem__((7, 2), np.inf), "field 'root_pos', frame 7: value inf"),
        ("body_rot", lambda v: v.__setitem__((3, 1, 0), 1e30), "field 'body_rot', frame 3"),
        ("root_rot", lambda v: v.__setitem__((4, 3), 3.0), "frame 4: field 'root_rot' is not a unit quaternion"),
        ("clip_start", lambda v: v.__setitem__(-1, 10_000), "field 'clip_start', clip"),
        ("frame_motion", lambda v: v.__setitem__(0, 5), "field 'frame_motion' holds motion indices"),
        ("contacts", lambda v: None, "field 'contacts' must be one of feet, hands, got 'tail'"),
        ("keys", lambda v: None, None),  # control: unchanged loads
    ],
)
def test_database_fields_are_validated(db_path, tmp_path, field, change, needle):
    z = dict(np.load(db_path))
    z[field] = np.array("tail") if field == "contacts" else z[field].copy()
    change(z[field])
    np.savez(tmp_path / "x.npz", **z)
    if needle is None:
        assert MotionDatabase.load(tmp_path / "x.npz").num_clips == len(z["keys"])
        return
    with pytest.raises(MotionError, match=f"x.npz: {needle}"):
        MotionDatabase.load(tmp_path / "x.npz")


def test_database_without_keys_names_the_file(capsys, db_path, tmp_path):
    z = dict(np.load(db_path))
    del z["keys"]
    np.savez(tmp_path / "nokeys.npz", **z)
    code, err = run(capsys, "db", "info", tmp_path / "nokeys.npz")
    assert_one_error(code, err, f"{tmp_path / 'nokeys.npz'}: field 'keys' is missing")


def test_constant_features_normalise_to_finite_values(walk):
    db = MotionDatabase.build("walk", [walk])
    db.keys[:, 0] = 0.25  # a feature constant over the database
    assert np.isfinite((db.keys - db.key_mean) / db.key_std).all()
    assert db.key_std[0] == pytest.approx(1e-3)


def fake_checkpoint(**changes) -> dict:
    """A checkpoint that meets the schema, with tiny networks (no environment needed)."""
    from racon_warp.character import load_skeleton, skeleton_fingerprint

    def learner():
        return {
            "actor_state_dict": {
                "mlp.0.weight": torch.ones(2, 3),
                "obs_normalizer._mean": torch.zeros(3),
                "obs_normalizer._std": torch.ones(3),
            },
            "critic_state_dict": {"mlp.0.weight": torch.ones(1, 3)},
            "optimizer_state_dict": {
                "state": {0: {"exp_avg": torch.zeros(2, 3), "step": torch.tensor(3.0)}},
                "param_groups": [{"lr": 1e-3, "params": [0]}],
            },
        }

    state = {
        "version": CHECKPOINT_VERSION, "iteration": 4, "config": {"name": "racon"}, "skeleton": skeleton_fingerprint(load_skeleton()),
        "state_dim": 10, "obs_dims": {"controller": 3, "retriever": 3}, "action_dims": {"controller": 28, "retriever": 21}, "databases": {"locomotion": {"contacts": "feet"}},
        "controller": learner(), "retriever": learner(), "discriminator": {"net.0.weight": torch.ones(2, 2)}, "disc_optimizer": {"state": {}, "param_groups": [{"lr": 1e-4}]},
        "retrieval": {"key_mean": [0.0, 1.0], "key_std": [1.0, 0.5], "metric": "weighted"},
    }  # fmt: skip
    state.update(changes)
    return state


def test_checkpoint_schema_and_finite_weights(capsys, tmp_path):
    good = save_checkpoint(fake_checkpoint(), tmp_path / "good.pt")
    assert load_checkpoint(good, expect_config="racon")["iteration"] == 4
    nan_weights = fake_checkpoint()
    nan_weights["controller"]["actor_state_dict"]["mlp.0.weight"][1, 2] = float("nan")
    nan_norm = fake_checkpoint()
    nan_norm["retriever"]["actor_state_dict"]["obs_normalizer._std"][0] = float("inf")
    no_skeleton = fake_checkpoint()
    del no_skeleton["skeleton"]
    cases = [
        (nan_weights, "key 'controller.actor_state_dict.mlp.0.weight' holds non-finite values"),
        (nan_norm, "key 'retriever.actor_state_dict.obs_normalizer._std' holds non-finite values"),
        (no_skeleton, "key 'skeleton' is missing"),
        (
            fake_checkpoint(retrieval={"key_mean": [0.0], "key_std": [float("nan")], "metric": "literal"}),
            "key 'retrieval.key_std[0]' must be > 0",
        ),
        (
            fake_checkpoint(retrieval={"key_mean": [0.0], "key_std": [1.0], "metric": "cosine"}),
            "key 'retrieval.metric' must be one of literal, weighted, got 'cosine'",
        ),
        (
            fake_checkpoint(databases={"loco": {"contacts": "tail"}}),
            "key 'databases.loco' must be {'contacts': 'feet' or 'hands'}",
        ),
        (fake_checkpoint(iteration="4"), "key 'iteration' must be int, got str"),
        (fake_checkpoint(version=0), "checkpoint version 0"),
    ]
    for i, (state, needle) in enumerate(cases):
        path = tmp_path / f"bad{i}.pt"
        with open(path, "wb") as f:  # written around save_checkpoint, which refuses these
            torch.save(state, f)
        with pytest.raises(
            CheckpointError,
            match="^" + str(path).replace(".", r"\.") + ": .*" + needle.replace("[", r"\[").replace(".", r"\."),
        ):
            load_checkpoint(path)
        with pytest.raises(CheckpointError):
            save_checkpoint(state, tmp_path / f"refused{i}.pt")
        assert not (tmp_path / f"refused{i}.pt").exists()
    code, err = run(capsys, "export", "policy", tmp_path / "bad0.pt", "--out", tmp_path / "exported")
    assert_one_error(code, err, "holds non-finite values")
    code, err = run(capsys, "train", "--resume", tmp_path / "bad0.pt", "--out", tmp_path / "run")
    assert_one_error(code, err, "holds non-finite values")
    code, err = run(capsys, "train", "--resume", tmp_path / "bad2.pt", "--out", tmp_path / "run")
    assert_one_error(code, err, f"{tmp_path / 'bad2.pt'}: key 'skeleton' is missing")
    assert not (tmp_path / "exported").exists() and not (tmp_path / "run").exists()


# -- tracebacks and the error style -----------------------------------------------------------
def test_garbled_and_truncated_files_are_one_line(capsys, tmp_path, db_path, amp_path):
    amp = amp_path.read_bytes()
    (tmp_path / "cut.npy").write_bytes(amp[: len(amp) // 2])
    garbled = bytearray(amp)
    garbled[200:260] = bytes(range(60))
    (tmp_path / "garbled.npy").write_bytes(bytes(garbled))
    (tmp_path / "cut.npz").write_bytes(db_path.read_bytes()[:5000])
    (tmp_path / "cut.pt").write_bytes(b"PK\x03\x04" + b"\0" * 100)
    for argv, needle in [
        (("db", "build", "x", "--from", tmp_path / "cut.npy"), "cut.npy: not a readable AMP motion file"),
        (("db", "build", "x", "--from", tmp_path / "garbled.npy"), "garbled.npy:"),
        (("db", "info", tmp_path / "cut.npz"), "cut.npz: not a readable motion database"),
        (("export", "policy", tmp_path / "cut.pt"), "cut.pt: not a racon checkpoint"),
    ]:
        extra = ("--out", tmp_path / "out" / "x.npz", "--quiet") if argv[0] == "db" and argv[1] == "build" else ()
        extra = ("--out", tmp_path / "out") if argv[0] == "export" else extra
        code, err = run(capsys, *argv, *extra)
        assert_one_error(code, err, needle)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "text, needle",
    [
        (b"[" * 100_000, "RecursionError"),
        (b"1" * 5000, "digits"),
        (b'{"Frames": [\xff]}', "not a text file"),
        (b'{"Frames": [[0.03', "truncated"),
    ],
)
def test_json_beyond_the_parser_s_limits_is_our_error(tmp_path, text, needle):
    (tmp_path / "m.txt").write_bytes(text)
    with pytest.raises(MotionError, match=needle):
        load_motion(tmp_path / "m.txt")


def test_bad_flags_are_one_line_without_usage(capsys, tmp_path):
    for argv, needle in [
        (("train", "--iterations", "0", "--out", tmp_path / "run"), "must be > 0, got 0, argument --iterations"),
        (
            ("train", "--num-envs", "many", "--out", tmp_path / "run"),
            "expected a whole number, got 'many', argument --num-envs",
        ),
        (("train", "--checkpoint-every", "-1", "--out", tmp_path / "run"), "argument --checkpoint-every"),
        (
            ("train", "--time-limit-min", "nan", "--out", tmp_path / "run"),
            "must be a finite number >= 0, got nan, argument --time-limit-min",
        ),
        (
            ("train", "--database-weights", "1", "-1", "--out", tmp_path / "run"),
            "must be a finite number >= 0, got -1, argument --database-weights",
        ),
        (
            ("train", "--database-weights", "1", "2", "3", "4", "5", "--out", tmp_path / "run"),
            "racon: error: --database-weights needs one weight",
        ),
        (("bench", "sim", "--solver", "magic"), "invalid choice: 'magic'"),
        (("db", "frobnicate"), "invalid choice: 'frobnicate'"),
        (("train", "--config", "nope", "--out", tmp_path / "run"), "unknown config 'nope'"),
        (("db", "info", "dragons"), "unknown database 'dragons'"),
        # the frames a play records size its recording: an hour of control at most, refused by name
        (
            ("play", "ckpt.pt", "--headless", "--frames", "1000000000000"),
            "must be at most 108,000 (an hour of control, MAX_SCRIPT_S), got 1000000000000, argument --frames",
        ),
        (
            ("export", "video", "ckpt.pt", "--script", "s.json", "--frames", "108001", "--out", tmp_path / "a.gif"),
            "must be at most 108,000 (an hour of control, MAX_SCRIPT_S), got 108001, argument --frames",
        ),
    ]:
        code, err = run(capsys, *argv)
        assert_one_error(code, err, needle)
        assert err == [e for e in err if e.startswith("racon: error:")], err
        assert "Config." not in err[0], err  # no internal class names
    assert not (tmp_path / "run").exists()
    assert main(["--help"]) == 0


def test_user_messages_use_flags_not_class_names():
    flags = {"--num-envs"}
    assert user_message(ValueError("WorldConfig.num_envs must be > 0, got 0"), flags) == "--num-envs must be > 0, got 0"
    assert (
        user_message(ValueError("RewardConfig.w_pose must be >= 0, got -1"), flags)
        == "setting 'w_pose' must be >= 0, got -1"
    )
    assert user_message(PermissionError(13, "Permission denied", "/root/x.npz")) == "permission denied, /root/x.npz"


def test_programming_errors_keep_their_traceback(monkeypatch):
    import racon_warp.cli.db as db_cli

    def broken(args):
        raise TypeError("a bug")

    monkeypatch.setattr(db_cli, "cmd_list", broken)
    with pytest.raises(TypeError, match="a bug"):
        main(["db", "list"])


# -- files respect the umask ------------------------------------------------------------------
@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o002, 0o664), (0o077, 0o600)])
def test_written_files_respect_the_umask(walk, tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        db = MotionDatabase.build("walk", [walk]).save(tmp_path / "db.npz")
        ckpt = save_checkpoint(fake_checkpoint(), tmp_path / "model_1.pt")
        staging = make_temp_dir(tmp_path)
    finally:
        os.umask(old)
    assert db.stat().st_mode & 0o777 == mode
    assert ckpt.stat().st_mode & 0o777 == mode
    assert staging.stat().st_mode & 0o777 == mode | 0o111 & ~umask
    assert listing(tmp_path) == {"db.npz", "model_1.pt", staging.name}


def test_failed_atomic_write_leaves_nothing(tmp_path):
    (tmp_path / "keep.bin").write_bytes(b"old")

    def fail(f):
        f.write(b"partial")
        raise RuntimeError("disk full")

    for name in ("keep.bin", "new.bin"):
        with pytest.raises(RuntimeError):
            atomic_write(tmp_path / name, fail)
    assert listing(tmp_path) == {"keep.bin"} and (tmp_path / "keep.bin").read_bytes() == b"old"


def test_temporaries_of_killed_writers_are_removed_by_the_next_write(tmp_path):
    """Only names atomic_write makes (``.racon-tmp-`` and 8 random characters) are ever
    removed: a user's old file that merely looks like a temporary stays byte for byte."""
    stale, live = tmp_path / ".db.npz.racon-tmp-abc123xy.tmp", tmp_path / ".db.npz.racon-tmp-def456xy.tmp"
    users = [
        tmp_path / ".db.npz.abc123.tmp",
        tmp_path / ".db.npz.racon-tmp-mine.tmp",
        tmp_path / ".db.npz.racon-tmp-ABCDEFGH.tmp",
    ]
    for p in (stale, live, *users):
        p.write_bytes(b"partial")
    for p in (stale, *users):
        os.utime(p, (time.time() - 3600, time.time() - 3600))
    atomic_write(tmp_path / "db.npz", lambda f: f.write(b"complete"))
    assert listing(tmp_path) == {"db.npz", live.name, *(p.name for p in users)}
    assert all(p.read_bytes() == b"partial" for p in users)


# -- durability -------------------------------------------------------------------------------
def test_only_the_last_k_periodic_checkpoints_are_kept(tmp_path):
    for it in (1, 2, 3, 10, 20, 30, 40):
        save_checkpoint(fake_checkpoint(iteration=it), tmp_path / f"model_{it}.pt", keep_last=3)
    save_checkpoint(fake_checkpoint(iteration=40), tmp_path / "model_last.pt", keep_last=3)
    assert listing(tmp_path) == {"model_20.pt", "model_30.pt", "model_40.pt", "model_last.pt"}


WRITER = textwrap.dedent(
    """
    import sys, torch
    from racon_warp.learning.checkpoint import save_checkpoint
    from tests.cli.test_user_errors import fake_checkpoint
    out = sys.argv[1]
    big = torch.randn(4_000_000)  # 16 MB: a save takes long enough to be killed in the middle
    it = 1
    while True:
        state = fake_checkpoint(iteration=it)
        state["discriminator"] = {"w": big}
        save_checkpoint(state, out + "/model_last.pt")
        if it == 1:
            print("saved", flush=True)
        it += 1
    """
)


@pytest.mark.slow
def test_kill_mid_save_leaves_the_last_complete_checkpoint(tmp_path):
    root = str(Path(__file__).resolve().parents[2])
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, *sys.path]))
    interrupted = 0
    for attempt in range(6):
        folder = tmp_path / f"run{attempt}"
        folder.mkdir()
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(folder)], stdout=subprocess.PIPE, env=env, text=True)
        try:
            assert proc.stdout.readline().strip() == "saved"
            time.sleep(0.1 + 0.07 * attempt)
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
        temps = [p for p in folder.iterdir() if p.name.endswith(".tmp")]
        interrupted += bool(temps)
        ckpt = load_checkpoint(folder / "model_last.pt")  # complete, whatever the moment of the kill
        assert ckpt["iteration"] >= 1 and ckpt["discriminator"]["w"].numel() == 4_000_000
        assert latest_checkpoint(folder) == folder / "model_last.pt"
        if interrupted >= 2:
            break
    assert interrupted >= 1, "no kill landed inside a save: the test proved nothing"


def test_a_run_folder_s_newest_checkpoint_is_chosen_by_name_and_only_it_is_read(capsys, tmp_path, monkeypatch):
    """The highest model_<it>.pt, or model_last.pt unless a periodic one was written after it;
    nothing is read to choose, and a damaged newest file is refused by name (no silent fallback
    to an older one: atomic writes leave no partial file behind)."""
    from racon_warp.learning import checkpoint as checkpoint_module

    reads = []
    read_archive = checkpoint_module.read_archive
    monkeypatch.setattr(checkpoint_module, "read_archive", lambda path: reads.append(path.name) or read_archive(path))
    for it in (10, 20):
        save_checkpoint(fake_checkpoint(iteration=it), tmp_path / f"model_{it}.pt")
    assert latest_checkpoint(tmp_path) == tmp_path / "model_20.pt" and reads == []
    save_checkpoint(fake_checkpoint(iteration=20), tmp_path / "model_last.pt")
    assert latest_checkpoint(tmp_path) == tmp_path / "model_last.pt"
    save_checkpoint(fake_checkpoint(iteration=30), tmp_path / "model_30.pt")  # a resumed run, stopped before its end
    assert latest_checkpoint(tmp_path) == tmp_path / "model_30.pt" and reads == []
    cut = (tmp_path / "model_30.pt").read_bytes()
    (tmp_path / "model_30.pt").write_bytes(cut[: len(cut) // 2])  # as a non-atomic writer would leave it
    code, err = run(capsys, "train", "--config", "amp", "--resume", tmp_path, "--out", tmp_path / "run")
    assert_one_error(code, err, str(tmp_path / "model_30.pt"))
    assert reads == ["model_30.pt"]


def test_ctrl_c_is_one_line_and_exit_130(monkeypatch, capsys):
    """SIGINT (KeyboardInterrupt) anywhere in a command: one line, status 130, no traceback."""
    import racon_warp.cli.db as db_cli

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(db_cli, "cmd_list", interrupted)
    assert main(["db", "list"]) == 130
    assert capsys.readouterr().err == "racon: interrupted\n"


def test_a_mistyped_configuration_is_one_error_line(capsys, tmp_path):
    """A checkpoint whose configuration tree does not build (a mistyped databases entry) is
    refused when it is read, for every command, naming the file and the key."""
    bad = tmp_path / "bad.pt"
    save_checkpoint(fake_checkpoint(config={"name": "racon", "env": {"databases": {"names": "locomotion"}}}), bad)
    for argv in (
        ["eval", str(bad), "--num-envs", "2"],
        ["eval", str(bad), "--db", "locomotion", "--num-envs", "2"],
        ["export", "policy", str(bad), "--out", str(tmp_path / "p")],
    ):
        code, err = run(capsys, *argv)
        assert_one_error(code, err, f"{bad}: key 'config': configuration key 'env.databases.names' must be a list")
    assert not (tmp_path / "p").exists()
