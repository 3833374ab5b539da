"""The training campaign's committed checkpoint (``checkpoints/locomotion/model.pt``) keeps
loading through the current reader and keeps walking: a short CPU evaluation on the in-range
suite has no character fall and follows the commanded speed. A refactor that breaks the
checkpoint format, the observation layout or the policy's inputs fails here (or ships a
converter). The full acceptance evaluation (N = 16, 10 s) is in docs/training.md."""

import json
from pathlib import Path

import pytest

from racon_warp.cli import main

CHECKPOINT = Path(__file__).resolve().parents[2] / "checkpoints" / "locomotion" / "model.pt"


@pytest.mark.slow
@pytest.mark.skipif(not CHECKPOINT.exists(), reason="no campaign checkpoint committed yet")
def test_committed_checkpoint_walks_where_it_is_told(capsys):
    code = main(
        [
            "eval",
            str(CHECKPOINT),
            "--db",
            "locomotion",
            "--suite",
            "in-range",
            "--num-envs",
            "8",
            "--seconds",
            "4",
            "--device",
            "cpu",
            "--quiet",
            "--json",
        ]
    )
    captured = capsys.readouterr()
    assert code == 0, captured.err
    report = json.loads(captured.out)
    (entry,) = report["checkpoints"]
    metrics = entry["metrics"]["locomotion"]
    assert entry["config"] == "racon" and entry["iteration"] >= 945
    assert metrics["len"] >= 95.0 and metrics["trate"] <= 5.0, metrics  # nobody falls
    assert metrics["mve"] <= 0.35, metrics  # [m/s], the acceptance bound of the 10 s evaluation
    assert metrics["speed_along"] >= 0.8 * metrics["command_speed"], metrics
