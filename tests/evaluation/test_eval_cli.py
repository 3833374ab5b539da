"""``racon eval`` in-process: an untrained checkpoint on CPU prints every metric; bad input is one
``racon: error:`` line, exit 2, and no output file."""

import json
import math

import pytest

from racon_warp.cli import main
from racon_warp.evaluation.table import ALL_COLUMNS, PAPER_COLUMNS
from racon_warp.learning.configs import get_config
from racon_warp.learning.policy import load_policy
from racon_warp.motion import load_motion
from racon_warp.motion.database import MotionDatabase
from racon_warp.task.config import DatabaseConfig
from racon_warp.task.env import RaconEnv

from ..conftest import motion_file, trainer_of

pytestmark = pytest.mark.slow  # builds worlds and trains, plays or evaluates through them

TASK_METRICS = (
    "mve",
    "speed_along",
    "command_speed",
    "trate",
    "len",
    "falls_per_minute",
    "retr_mve",
    "assigned_db_fraction",
)
EVERY_METRIC = TASK_METRICS + (
    "mve_settled",
    "heading_error_deg",
    "facing_error_deg",
    "retr_heading_error_deg",
    "fid",
    "mmodality",
    "windows",
    "episodes",
    "falls",
)


@pytest.fixture(scope="module")
def untrained(tmp_path_factory):
    """Two databases and the checkpoint of an untrained RACon policy."""
    out = tmp_path_factory.mktemp("eval")
    dbs = {}
    for name, files in (
        ("locomotion", ("deepmimic/humanoid3d_walk.txt", "deepmimic/long/humanoid3d_long_walk1.txt")),
        ("cartwheel", ("deepmimic/humanoid3d_cartwheel.txt",)),
    ):
        db = MotionDatabase.build(name, [load_motion(motion_file(f)).resampled(30).ground_aligned() for f in files])
        db.save(out / f"{name}.npz")
        dbs[name] = db
    paths = [str(out / f"{n}.npz") for n in dbs]
    cfg = get_config("racon").with_env(databases=DatabaseConfig(names=tuple(paths)))
    ckpt = trainer_of(cfg, RaconEnv(cfg.env, dbs, 2), None).checkpoints.save(out / "untrained.pt", optimizers=False)
    return str(ckpt), paths


def run(capsys, *args):
    code = main(["eval", *args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_untrained_checkpoint_on_cpu_prints_every_metric(untrained, capsys, tmp_path):
    ckpt, dbs = untrained
    out = tmp_path / "results"
    code, stdout, stderr = run(
        capsys, ckpt, "--db", *dbs, "--num-envs", "8", "--seconds", "2", "--device", "cpu", "--out", str(out)
    )
    assert code == 0, stderr
    assert sorted(p.name for p in out.iterdir()) == ["eval.json", "eval.md"]
    assert stdout == (out / "eval.md").read_text()  # the tables printed are the tables written
    first = (out / "eval.json").read_text()
    code, _, stderr = run(capsys, ckpt, "--db", *dbs, "--num-envs", "8", "--seconds", "2", "--out", str(out))
    assert code == 0, stderr  # racon's own earlier reports are replaced without --overwrite
    (out / "eval.json").write_text("{}")  # ... a file racon did not write is not
    code, _, stderr = run(capsys, ckpt, "--db", *dbs, "--num-envs", "8", "--seconds", "2", "--out", str(out))
    assert code == 2 and "eval.json exists and is not a report written by racon; pass --overwrite" in stderr, stderr
    (out / "eval.json").write_text(first)
    report = json.loads(
        (out / "eval.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} is not JSON")
    )  # undefined metrics are null
    assert report["databases"] == ["locomotion", "cartwheel"] and report["num_envs"] == 8
    (entry,) = report["checkpoints"]
    assert entry["steps"] == 60 and entry["config"] == "racon"
    for db in ("locomotion", "cartwheel", "overall"):
        m = entry["metrics"][db]
        assert set(EVERY_METRIC) <= set(m), (db, set(EVERY_METRIC) - set(m))
        assert set(m) <= set(report["units"]), set(m) - set(report["units"])  # every metric says its unit
        for k in TASK_METRICS:
            assert math.isfinite(m[k]), (db, k, m[k])
        assert 0 <= m["trate"] <= 100 and 0 < m["len"] <= 100
        assert m["assigned_db_fraction"] == 100.0  # every reference came from the character's database
        assert m["episodes"] == (8 if db == "overall" else 4)
    real = report["real_motion"]
    assert math.isfinite(real["locomotion"]["fid"]) and math.isfinite(real["overall"]["mmodality"])
    assert [r["method"] for r in report["tables"]["overall"]] == ["Real Motion", "racon", "racon (s_retr)"]
    table = stdout
    for _, header, _ in PAPER_COLUMNS + ALL_COLUMNS:
        assert header in table
    assert "| Real Motion |" in table and "## Database `cartwheel`" in table


def test_bad_input_is_one_error_line_exit_2_and_no_output(untrained, capsys, tmp_path):
    ckpt, dbs = untrained
    not_ckpt = tmp_path / "notes.pt"
    not_ckpt.write_text("hello")
    a_file = tmp_path / "taken"
    a_file.write_text("")
    out = tmp_path / "out"
    base = ["--num-envs", "8", "--seconds", "1", "--quiet"]
    cases = [
        ([str(tmp_path / "missing.pt"), "--db", *dbs, "--out", str(out)], "checkpoint not found"),
        ([str(not_ckpt), "--db", *dbs, "--out", str(out)], "racon checkpoint"),
        ([ckpt, "--db", "dragons", "--out", str(out)], "unknown database 'dragons'"),
        ([ckpt, "--db", str(tmp_path / "nowhere.npz"), "--out", str(out)], "--db: database file not found"),
        ([ckpt, "--db", *dbs, "--out", str(a_file)], "taken is not a folder"),
        ([ckpt, "--db", *dbs, "--out", str(a_file / "sub")], "taken is not a folder"),
        ([ckpt, "--db", *dbs, "--device", "tpu", "--out", str(out)], "unknown device 'tpu'"),
    ]
    for args, needle in cases:
        code, stdout, stderr = run(capsys, *args, *base)
        lines = [line for line in stderr.splitlines() if line.strip()]
        assert code == 2, (args, stderr)
        assert len(lines) == 1 and lines[0].startswith("racon: error:") and needle in lines[0], (needle, stderr)
        assert stdout == "" and not out.exists()
    # a checkpoint whose networks this version cannot load (found once the environment is built)
    import torch

    state = torch.load(ckpt, weights_only=False)
    layer = state["controller"]["actor_state_dict"]
    first = next(k for k in layer if k.endswith("weight"))
    layer[first] = layer[first][:, :-3]
    torch.save(state, tmp_path / "other.pt")
    code, stdout, stderr = run(
        capsys,
        str(tmp_path / "other.pt"),
        "--db",
        dbs[0],
        "--num-envs",
        "2",
        "--seconds",
        "1",
        "--quiet",
        "--out",
        str(out),
    )
    errors = [line for line in stderr.splitlines() if line.startswith("racon: error:")]
    assert (
        code == 2
        and len(errors) == 1
        and "does not match this configuration's networks" in errors[0]
        and "size mismatch" in errors[0]
    ), stderr
    assert "Traceback" not in stderr and stdout == "" and not out.exists()
    code, _, stderr = run(capsys, ckpt, "--db", *dbs, "--num-envs", "1", "--seconds", "1", "--quiet")
    assert code == 2 and "--num-envs (1) must be at least the number of databases (2)" in stderr
    code, _, stderr = run(capsys, ckpt, "--suite", "circles")
    assert code == 2 and "invalid choice: 'circles'" in stderr and len(stderr.strip().splitlines()) == 1


def count_reads(monkeypatch) -> list[str]:
    """The checkpoint files read from now on (each read is one ``read_archive``)."""
    from racon_warp.learning import checkpoint

    reads, read = [], checkpoint.read_archive
    monkeypatch.setattr(
        checkpoint, "read_archive", lambda path, *a, **k: reads.append(str(path)) or read(path, *a, **k)
    )
    return reads


def test_two_checkpoints_side_by_side_in_one_table_and_repeatable(untrained, capsys, monkeypatch):
    ckpt, dbs = untrained
    reads = count_reads(monkeypatch)
    code, stdout, stderr = run(
        capsys, ckpt, ckpt, "--db", dbs[0], "--num-envs", "4", "--seconds", "1", "--suite", "turns", "--json", "--quiet"
    )
    assert code == 0, stderr
    assert reads == [ckpt, ckpt]  # each checkpoint given is read once: checked, then evaluated from what was read
    report = json.loads(stdout)
    first, second = report["checkpoints"]
    assert first["label"] != second["label"] and ckpt in first["label"]  # same config name: told apart by path
    assert first["metrics"] == second["metrics"]  # same seed, same suite: the same numbers
    methods = [r["method"] for r in report["tables"]["locomotion"]]
    assert methods == [
        "Real Motion",
        first["label"],
        f"{first['label']} (s_retr)",
        second["label"],
        f"{second['label']} (s_retr)",
    ]


def test_reports_are_written_together_or_not_at_all(tmp_path, monkeypatch):
    import os

    from racon_warp.cli.eval import write_reports

    out = tmp_path / "r"
    paths = write_reports(out, {"eval.json": "{}\n", "eval.md": "# t\n"})
    assert sorted(p.name for p in out.iterdir()) == ["eval.json", "eval.md"] and paths[0].read_text() == "{}\n"
    assert oct(paths[0].stat().st_mode & 0o777) == oct(0o666 & ~_umask())
    real_replace, calls = os.replace, []

    def failing_replace(a, b):
        calls.append(b)
        if len(calls) == 2:
            raise OSError("disk full")
        real_replace(a, b)

    monkeypatch.setattr(os, "replace", failing_replace)
    fresh = tmp_path / "fresh"
    with pytest.raises(OSError, match="disk full"):
        write_reports(fresh, {"eval.json": "{}\n", "eval.md": "# t\n"})
    assert list(fresh.iterdir()) == []  # neither the first report nor any temporary file


def _umask():
    import os

    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_rollout_drives_the_environment_with_the_suite(untrained):
    import numpy as np
    import torch

    from racon_warp import quat_torch
    from racon_warp.evaluation import clip_speeds, make_schedule, rollout

    ckpt, dbs = untrained
    runner = load_policy(ckpt).open(4, device="cpu", databases=dbs, seed=0)
    env = runner.env
    assigned = torch.tensor([1, 0, 1, 0])
    pools = [clip_speeds(db) for db in env.databases.values()]
    schedule = make_schedule(
        "turns",
        num_steps=2 * env.interval,
        speed_pools=pools,
        env_database=assigned.numpy(),
        interval=env.interval,
        seed=3,
    )
    traj = rollout(runner, assigned, schedule)
    assert traj.num_steps == 2 * env.interval and traj.num_envs == 4
    # the environment holds the suite's last command; the recording is the command it held
    torch.testing.assert_close(env.commands.direction, traj.command_direction[-1])
    torch.testing.assert_close(env.commands.speed, traj.command_speed[-1])
    # directions are anchored to each character's heading after its reset: the first is straight
    # ahead (the heading one step later, after 1/30 s of motion, is within a few degrees)
    heading = quat_torch.yaw(traj.root_rot[0])
    command = torch.atan2(traj.command_direction[0, :, 1], traj.command_direction[0, :, 0])
    assert (torch.remainder(command - heading + torch.pi, 2 * torch.pi) - torch.pi).abs().max() < 0.25
    alive = ~traj.dones.cumsum(0).bool()
    assert (traj.database[alive] == assigned.expand_as(traj.database)[alive]).all()  # every reference from its database
    assert np.isfinite(traj.root_pos.numpy()).all() and (traj.root_pos[0, :, 2] > 0.3).all()


def test_stopping_once_every_episode_ended_changes_no_metric(untrained):
    import torch

    from racon_warp.evaluation import clip_speeds, make_schedule, rollout, trajectory_metrics, trajectory_windows

    ckpt, dbs = untrained
    results = []
    for stop in (True, False):
        runner = load_policy(ckpt).open(4, device="cpu", databases=dbs, seed=0)
        env = runner.env
        env.max_episode_length = 20  # every first episode is over by step 20 (a fall or a time-out)
        schedule = make_schedule("in-range", num_steps=4 * env.interval, speed_pools=[clip_speeds(db) for db in env.databases.values()],
                                 env_database=[0, 1, 0, 1], interval=env.interval)  # fmt: skip
        steps = []
        traj = rollout(runner, torch.tensor([0, 1, 0, 1]), schedule, progress=steps.append, stop_when_all_ended=stop)
        results.append((len(steps), trajectory_metrics(traj), trajectory_windows(traj).embedding))
    (ran_short, short, short_windows), (ran_full, full, full_windows) = results
    assert ran_short == 2 * 14 and ran_full == 4 * 14  # stopped at the first decision after step 20
    assert short.keys() == full.keys()
    for k in short:
        torch.testing.assert_close(short[k], full[k], equal_nan=True, msg=k)
    torch.testing.assert_close(short_windows, full_windows)


def test_the_report_says_how_many_steps_ran_and_measures_the_rate(untrained):
    """Untrained characters all fall long before 10 s, so the rollout stops early: the report
    says how many of the planned steps ran and why, and its env-steps/s are steps run x N over
    the rollout's own wall time (not the planned 300 steps, a rate about 5x too high)."""
    import time

    from racon_warp.evaluation.evaluate import DatabaseSet, EvalConfig, evaluate
    from racon_warp.evaluation.table import markdown
    from racon_warp.motion.registry import resolve_database

    ckpt, dbs = untrained
    n, calls = 4, []
    dbset = DatabaseSet(sources=tuple(dbs), databases=tuple(resolve_database(s) for s in dbs))
    report = evaluate(
        [ckpt],
        dbset,
        num_envs=n,
        config=EvalConfig(seconds=10.0),
        progress=lambda i, t: calls.append((t, time.perf_counter())),
    )
    (entry,) = report["checkpoints"]
    assert entry["steps"] == 300 and entry["steps_run"] == len(calls) < 300, (entry["steps_run"], len(calls))
    assert "first episode had ended" in entry["stopped_early"]
    timing = entry["timing"]
    assert timing["env_steps_per_s"] == pytest.approx(entry["steps_run"] * n / timing["rollout_s"])
    stepping_s = calls[-1][1] - calls[0][1]  # wall time from the first step's end to the last's
    assert stepping_s <= timing["rollout_s"] <= 1.1 * stepping_s * len(calls) / (len(calls) - 1) + 0.05
    assert f"{entry['steps_run']} of 300 steps (stopped early: every character's first episode had ended" in markdown(
        report
    )
