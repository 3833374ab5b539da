"""``racon results`` on untrained checkpoints of every configuration, the training record read
from ``metrics.jsonl``, and the Real Motion FID floor below an untrained policy on every default
database (CPU)."""

import json
import math

import numpy as np
import pytest

from racon_warp.cli import main
from racon_warp.evaluation.evaluate import DatabaseSet, EvalConfig, evaluate
from racon_warp.evaluation.results import RESULTS_MARKER, training_record
from racon_warp.learning.configs import CONFIGS
from racon_warp.learning.logger import RunLogger
from racon_warp.motion.registry import RECIPES, build_database
from racon_warp.task.config import DatabaseConfig
from racon_warp.task.env import RaconEnv

from ..conftest import trainer_of

pytestmark = pytest.mark.slow  # builds worlds and trains, plays or evaluates through them

DEFAULT_DATABASES = tuple(name for name, recipe in RECIPES.items() if recipe.default_source)
LOGGED_ITERATIONS = 2


@pytest.fixture(scope="module")
def untrained(tmp_path_factory):
    """The default databases (.npz) and one untrained checkpoint per configuration, each in its
    own run folder; the ``racon`` one claims iteration 2 and has a metrics.jsonl."""
    out = tmp_path_factory.mktemp("results")
    dbs = {}
    for name in DEFAULT_DATABASES:
        dbs[name] = build_database(name)
        dbs[name].save(out / f"{name}.npz")
    paths = tuple(str(out / f"{n}.npz") for n in dbs)
    checkpoints = {}
    for name, config in CONFIGS.items():
        cfg = config.with_env(databases=DatabaseConfig(names=paths))
        runner = trainer_of(cfg, RaconEnv(cfg.env, dbs, 2), None)
        if name == "racon":
            runner.iteration = LOGGED_ITERATIONS
        checkpoints[name] = str(runner.checkpoints.save(out / name / "model_last.pt", optimizers=False))
    # iteration 2 logged twice (a continued run, on another machine): the last counts
    logged = [(1, 1000.0, 2.0, "NVIDIA H100"), (2, 9999.0, 7.0, "cpu"), (2, 500.0, 2.0, "NVIDIA H200")]
    log = [
        {"iteration": i, "perf/env_steps_per_s": rate, "perf/iteration_s": s, "device": card}
        for i, rate, s, card in logged
    ]
    (out / "racon" / "metrics.jsonl").write_text("".join(json.dumps(row) + "\n" for row in log))
    return checkpoints, paths, dbs


def test_training_record_sums_the_logged_iterations(tmp_path):
    ckpt = tmp_path / "model_3.pt"
    rows = [
        {"iteration": 1, "perf/env_steps_per_s": 100.0, "perf/iteration_s": 1.5},
        {"iteration": 2, "perf/env_steps_per_s": 50.0, "perf/iteration_s": 4.0},
    ]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows) + "not json\n")
    record = training_record(ckpt, 2)
    assert record.env_steps == 100 * 1.5 + 50 * 4 and record.wall_s == 5.5 and record.note == ""
    assert record.cards == ()  # a log written before racon train recorded its device
    missing = training_record(ckpt, 3)
    assert missing.env_steps is None and missing.wall_s is None and "lacks 1 of its 3 iterations" in missing.note
    assert "no metrics.jsonl" in training_record(tmp_path / "elsewhere" / "model_last.pt", 2).note
    RunLogger(tmp_path, device="cpu").log(
        3, {"perf/env_steps_per_s": 10.0, "perf/iteration_s": 1.0}, np.zeros(0, np.int64)
    )
    assert training_record(ckpt, 3).cards == ("cpu",)  # what racon train writes now


def test_results_page_has_the_real_motion_row_and_one_row_per_configuration(untrained, capsys, tmp_path):
    checkpoints, dbs, _ = untrained
    out = tmp_path / "docs" / "results.md"
    args = [
        "results",
        *checkpoints.values(),
        "--db",
        *dbs,
        "--num-envs",
        str(len(dbs)),
        "--seconds",
        "1",
        "--device",
        "cpu",
        "--out",
        str(out),
    ]
    assert main(args) == 0, capsys.readouterr().err
    page = out.read_text()
    assert page.startswith(RESULTS_MARKER) and "suite `paper`, seed 0" in page
    overall = page.split("## Overall")[1].split("## Checkpoints")[0]
    rows = [
        line.split(" | ")[0].lstrip("| ")
        for line in overall.splitlines()
        if line.startswith("| ") and not line.startswith("| Method")
    ]
    assert rows[0] == "Real Motion"
    assert [r for r in rows[1:] if not r.endswith("(s_retr)")] == list(CONFIGS)  # every configuration, in order
    for name in DEFAULT_DATABASES:
        assert f"## Database `{name}`" in page
    listed = page.split("## Checkpoints")[1]
    racon = next(line for line in listed.splitlines() if line.startswith("| racon |"))
    assert (
        f"| {LOGGED_ITERATIONS} | 3,000 | 0 min 04 s | NVIDIA H100, NVIDIA H200 |" in racon
    )  # 1000/s * 2 s + 500/s * 2 s
    amp = next(line for line in listed.splitlines() if line.startswith("| amp |"))
    assert "| n/a | n/a | not recorded |" in amp  # no log beside it
    assert sum(line.startswith("| ") for line in listed.splitlines()) == len(CONFIGS) + 1
    stderr = capsys.readouterr().err
    assert f"wrote {out}" in stderr
    # our own page is replaced without --overwrite; a page racon did not write is refused, untouched
    one = ["results", checkpoints["racon"], "--db", *dbs, "--num-envs", "3", "--seconds", "0.5", "--quiet"]
    assert main([*one, "--out", str(out)]) == 0 and "| drecon |" not in out.read_text()
    capsys.readouterr()
    mine = tmp_path / "mine.md"
    mine.write_text("my notes\n")
    code = main([*one, "--out", str(mine)])
    err = capsys.readouterr().err
    assert (
        code == 2
        and err
        == f"racon: error: {mine} exists and is not a results page written by racon; pass --overwrite to replace it\n"
    )
    assert mine.read_text() == "my notes\n"
    code = main(["results", checkpoints["racon"], "--db", "dragons", "--out", str(tmp_path / "r.md"), "--quiet"])
    assert code == 2 and "unknown database 'dragons'" in capsys.readouterr().err and not (tmp_path / "r.md").exists()
    code = main(["results", checkpoints["racon"], "--out", str(tmp_path / "r.txt")])
    assert code == 2 and "must end in .md" in capsys.readouterr().err


def test_real_motion_fid_is_below_an_untrained_policy_on_every_default_database(untrained):
    checkpoints, paths, dbs = untrained
    dbset = DatabaseSet(sources=paths, databases=tuple(dbs.values()))
    report = evaluate(
        [checkpoints["racon"]], dbset, num_envs=8 * len(paths), device="cpu", config=EvalConfig(seconds=4.0)
    )
    (entry,) = report["checkpoints"]
    for name in (*DEFAULT_DATABASES, "overall"):
        real, untrained_fid = report["real_motion"][name], entry["metrics"][name]["fid"]
        assert math.isfinite(untrained_fid), (name, entry["metrics"][name]["windows"])
        assert real["fid_interval"][1] < untrained_fid, (name, real, untrained_fid)  # the floor's whole interval
