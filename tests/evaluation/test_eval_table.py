"""The paper's table layout from a report: which rows exist and which cells stay empty."""

import json
import math

from racon_warp.evaluation.table import json_ready, markdown, paper_tables


def metrics(mve, fid):
    m = dict(mve=mve, speed_along=0.8, command_speed=1.0, heading_error_deg=10.0, facing_error_deg=12.0, trate=5.0, len=97.5,
             falls_per_minute=0.3, fid=fid, mmodality=7.0, windows=40, assigned_db_fraction=100.0, episodes=4, falls=1)  # fmt: skip
    return m


def report():
    racon = {**metrics(0.5, 3.25), "retr_mve": 0.75, "retr_heading_error_deg": 20.0}
    amp = metrics(0.9, float("nan"))  # no windows survived: FID undefined
    entry = lambda label, m, retr: {  # noqa: E731
        "label": label, "config": label, "checkpoint": f"{label}.pt", "uses_retrieval": retr, "steps": 300,
        "metrics": {"locomotion": m, "overall": m}, "timing": {"rollout_s": 1.0, "build_s": 1.0, "env_steps_per_s": 2400.0},
    }  # fmt: skip
    real = {
        "fid": 0.064,
        "fid_interval": [0.051, 0.084],
        "fid_held_out": 7.08,
        "mmodality": 7.8,
        "windows": 4389,
        "split_windows": [1164, 1116],
    }
    return {
        "suite": "in-range", "seconds": 10.0, "seed": 0, "num_envs": 8, "device": "cpu", "databases": ["locomotion"],
        "env_fractions": {"locomotion": 1.0}, "real_motion": {"locomotion": real, "overall": real},
        "checkpoints": [entry("racon", racon, True), entry("amp", amp, False)],
    }  # fmt: skip


def test_rows_follow_the_papers_tables():
    rows = paper_tables(report())["locomotion"]
    assert [r["method"] for r in rows] == ["Real Motion", "racon", "racon (s_retr)", "amp"]  # AMP retrieves nothing
    real, racon, retr, amp = rows
    assert (
        real["mve"] is None
        and real["trate"] is None
        and real["fid"] == 0.064
        and real["fid_interval"] == [0.051, 0.084]
        and real["mmodality"] == 7.8
    )
    assert racon["mve"] == 0.5 and racon["len"] == 97.5 and racon["fid"] == 3.25
    assert retr["mve"] == 0.75 and retr["trate"] is None and retr["fid"] is None
    assert math.isnan(amp["fid"])


def test_markdown_and_strict_json():
    r = report()
    md = markdown(r)
    assert "| Method | MVE(m/s) ↓ | TRate(%) ↓ | Len(%) ↑ | FID ↓ | MModality |" in md
    assert "| Real Motion | - | - | - | 0.064 (0.051–0.084) | 7.800 |" in md  # the floor and its interval
    assert "| Real Motion | locomotion |" in md and "| 7.080 |" in md  # the held-out halves, among every metric
    assert "| racon (s_retr) | 0.750 | - | - | - | - |" in md
    assert "| amp | 0.900 | 5.00 | 97.50 | n/a | 7.000 |" in md
    text = json.dumps(json_ready({**r, "tables": paper_tables(r)}), allow_nan=False)
    assert json.loads(text)["checkpoints"][1]["metrics"]["locomotion"]["fid"] is None
