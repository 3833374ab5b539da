"""The play-script format: sampling at the control rate and strict validation."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from racon_warp.rollout.script import DEFAULT_TAIL_S, ScriptError, entry_step, load_script, parse_script


def write(tmp_path, data, name="s.json"):
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


def test_track_holds_values_and_switches_at_their_steps(tmp_path, monkeypatch):
    plug = tmp_path / "z.npz"
    plug.write_bytes(b"")  # only its existence is checked here
    # a file of the same name in the working directory does not win over the script's folder
    (tmp_path / "cwd").mkdir()
    (tmp_path / "cwd" / "z.npz").write_bytes(b"")
    monkeypatch.chdir(tmp_path / "cwd")
    script = load_script(write(tmp_path, {"commands": [
        {"t": 0.0, "direction_deg": 0, "speed": 1.0},
        {"t": 3.0, "db": "z.npz"},
        {"t": 4.0, "direction_deg": 90, "speed": 1.2},
    ]}))  # fmt: skip
    assert script.duration_s == 4.0 + DEFAULT_TAIL_S
    track = script.track()
    assert track.num_steps == 180
    assert track.switches == {90: str(plug)}  # relative paths resolve from the script's folder
    np.testing.assert_allclose(track.direction[119], [1.0, 0.0], atol=1e-7)
    np.testing.assert_allclose(track.direction[120], [0.0, 1.0], atol=1e-7)
    assert track.speed[0] == 1.0 and track.speed[119] == 1.0 and track.speed[120] == pytest.approx(1.2)
    assert script.databases == (str(plug),)


def test_values_carry_over_and_start_standing(tmp_path):
    script = parse_script({"commands": [{"t": 0.5, "speed": 2.0}, {"t": 1.0, "direction_deg": 180}], "duration_s": 2})
    track = script.track()
    assert track.num_steps == 60
    assert track.speed[14] == 0.0 and track.speed[15] == 2.0 and track.speed[59] == 2.0
    np.testing.assert_allclose(track.direction[29], [1, 0], atol=1e-7)
    np.testing.assert_allclose(track.direction[30], [-1, 0], atol=1e-6)
    assert entry_step(0.5) == 15 and entry_step(1 / 30) == 1 and entry_step(0.034) == 2
    assert math.isclose(script.track(10).speed[-1], 0.0)  # shorter than the script: entries past the end are ignored


@pytest.mark.parametrize(
    "data, needle",
    [
        ({"commands": [{"t": 0, "speed": 1, "sped": 2}]}, "entry 0: unknown key(s) 'sped'"),
        ({"commands": [{"t": 0, "speed": 1}, {"t": 0, "speed": 2}]}, "entry 1: 't' must increase"),
        ({"commands": [{"t": 1, "speed": 1}, {"t": 0.5, "speed": 2}]}, "entry 1: 't' must increase"),
        (
            {"commands": [{"t": 0.01, "speed": 1}, {"t": 0.02, "speed": 2}]},
            "entry 1: 't' = 0.02 s falls on the same control step",
        ),
        ({"commands": [{"t": -1, "speed": 1}]}, "entry 0: 't' must be in [0, 3600.0] s (MAX_SCRIPT_S), got -1"),
        ({"commands": [{"speed": 1}]}, "entry 0: missing 't'"),
        ({"commands": [{"t": 0, "speed": -0.5}]}, "entry 0: 'speed' must be in [0, 20.0] m/s"),
        ({"commands": [{"t": 0, "speed": "fast"}]}, "entry 0: 'speed' must be a number"),
        ({"commands": [{"t": 0, "direction_deg": True}]}, "entry 0: 'direction_deg' must be a number"),
        ({"commands": [{"t": 0}]}, "entry 0: sets nothing"),
        ({"commands": [{"t": 0, "db": ""}]}, "entry 0: 'db' must be a database name"),
        ({"commands": [{"t": 0, "db": "missing.npz"}]}, "entry 0: database file not found: missing.npz"),
        ({"commands": [5]}, "entry 0: must be an object"),
        ({"commands": []}, "'commands' must be a non-empty list"),
        ({"commands": [{"t": 0, "speed": 1}], "loop": True}, "unknown top-level key(s) 'loop'"),
        ({"commands": [{"t": 2, "speed": 1}], "duration_s": 1}, "'duration_s' (1.0 s) must be after"),
        ([1, 2], "must be an object with a 'commands' list"),
    ],
)
def test_malformed_scripts_name_file_and_entry(tmp_path, data, needle):
    path = write(tmp_path, data)
    with pytest.raises(ScriptError) as e:
        load_script(path)
    assert str(e.value).startswith(f"{path}: ") and needle in str(e.value), str(e.value)


def test_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="play script not found"):
        load_script(tmp_path / "none.json")
    with pytest.raises(ScriptError, match="not valid play script JSON"):
        load_script(write(tmp_path, "{commands: ["))
    try:
        import yaml  # noqa: F401
    except ImportError:
        with pytest.raises(ScriptError, match="YAML scripts need PyYAML"):
            load_script(write(tmp_path, "commands: []", name="s.yaml"))


def test_the_shipped_demo_script_parses(tmp_path, monkeypatch):
    """``examples/demo.json``, which the ``--help`` examples name, is a valid script: walk, turn,
    speed up, then switch to the zombie plug-in (``zombie.npz``, built in the working directory
    as the README's tour does; only its existence is checked here)."""
    demo = Path(__file__).resolve().parents[2] / "examples" / "demo.json"
    (tmp_path / "zombie.npz").write_bytes(b"")
    monkeypatch.chdir(tmp_path)
    script = load_script(demo)
    assert script.duration_s == 10.0
    assert script.databases == ("zombie.npz",)
    track = script.track()
    assert track.num_steps == 300
    assert list(track.switches.values()) == ["zombie.npz"]
    np.testing.assert_allclose(track.direction[0], [1.0, 0.0], atol=1e-7)
    np.testing.assert_allclose(track.direction[-1], [0.0, 1.0], atol=1e-7)
    assert track.speed[0] > 0 and track.speed.max() > track.speed[0]
