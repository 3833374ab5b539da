"""Issue 34, play scripts: times, speeds, directions and durations within named limits, and
every refusal one short line naming the file."""

from __future__ import annotations

import json

import pytest

from racon_warp.limits import MAX_MESSAGE_CHARS, MAX_SCRIPT_S

SCRIPTS = [
    (
        '{"commands": [{"t": 1%s, "speed": 1}]}' % ("0" * 400),
        "entry 0: 't' must be in [0, 3600.0] s (MAX_SCRIPT_S), got a 401-digit integer",
    ),
    ('{"commands": [{"t": 1e308, "speed": 1}]}', "entry 0: 't' must be in [0, 3600.0] s (MAX_SCRIPT_S), got 1e+308"),
    ('{"commands": [{"t": 0, "speed": 1e308}]}', "entry 0: 'speed' must be in [0, 20.0] m/s (MAX_SPEED), got 1e+308"),
    (
        '{"commands": [{"t": 0, "direction_deg": 1e308}]}',
        "entry 0: 'direction_deg' must be in [-3600.0, 3600.0] deg (MAX_DIRECTION_DEG), got 1e+308",
    ),
    (
        '{"commands": [{"t": 0, "speed": 1}], "duration_s": 1e12}',
        "'duration_s' must be in [0, 3600.0] s (MAX_SCRIPT_S), got 1000000000000.0",
    ),
    (
        '{"commands": [{"t": 0, "speed": 1}], "duration_s": 1e5}',
        "'duration_s' must be in [0, 3600.0] s (MAX_SCRIPT_S), got 100000.0",
    ),
    ('{"commands": {"t": "%s"}}' % ("x" * 10_000_000), "'commands' must be a non-empty list, got {'t': 'xxxxxxx"),
]


@pytest.mark.parametrize(
    "text, needle",
    SCRIPTS,
    ids=["int 10^400", "t 1e308", "speed 1e308", "direction 1e308", "duration 1e12", "duration 1e5", "10 MB echoed"],
)
def test_play_script_values_are_checked_against_named_limits(tmp_path, text, needle):
    from racon_warp.rollout.script import ScriptError, load_script

    path = tmp_path / "s.json"
    path.write_text(text)
    with pytest.raises(ScriptError) as e:
        load_script(path)
    message = str(e.value)
    assert message.startswith(f"{path}: ") and needle in message and len(message) <= MAX_MESSAGE_CHARS, message[:300]


def test_a_script_of_an_hour_plays_and_one_beyond_is_refused(tmp_path):
    from racon_warp.rollout.script import ScriptError, load_script

    path = tmp_path / "s.json"
    path.write_text(json.dumps({"commands": [{"t": 0, "speed": 1}], "duration_s": MAX_SCRIPT_S.value}))
    assert load_script(path).track().num_steps == 108_000
    path.write_text(json.dumps({"commands": [{"t": 0, "speed": 1}], "duration_s": MAX_SCRIPT_S.value + 1}))
    with pytest.raises(ScriptError, match="MAX_SCRIPT_S"):
        load_script(path)


def test_a_non_utf8_script_names_its_file(tmp_path, capsys):
    from racon_warp.rollout.script import ScriptError, load_script

    for name in ("s.json", "s.yaml"):
        path = tmp_path / name
        path.write_bytes(b'{"commands": [{"t": 0, "speed": 1}]}\xff')
        with pytest.raises(
            ScriptError, match=rf"^{path}: not a text file \(play script expected; byte 36 is not UTF-8\)"
        ):
            load_script(path)
