"""The CLI's error boundary: our validation (RaconError) and OSError are one ``racon: error:``
line with exit status 2 (and a MemoryError, a machine too small rather than a bug:
``tests/readers/test_hostile_files.py``); any other exception is a bug and keeps its traceback."""

import pytest

from racon_warp.cli import main
from racon_warp.cli import train as train_module
from racon_warp.errors import RaconError, RaconTypeError, TrainingDivergedError


def _command_raising(monkeypatch, error: BaseException) -> None:
    def command(args):
        raise error

    monkeypatch.setattr(train_module, "cmd_train", command)  # the parser takes it when main() builds it


@pytest.mark.parametrize(
    "error",
    [
        RaconError("--num-envs must be > 0, got 0"),
        FileNotFoundError(2, "No such file or directory", "runs/x"),
        TrainingDivergedError("iteration 3: loss is not finite"),
    ],
    ids=["validation", "file", "diverged"],
)
def test_a_user_error_is_one_line_and_exit_2(error, monkeypatch, capsys):
    _command_raising(monkeypatch, error)
    assert main(["train", "--out", "unused"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("racon: error: ") and "Traceback" not in err[0]


@pytest.mark.parametrize(
    "error", [ValueError("an internal invariant broke"), TypeError("a caller passed a list"), FloatingPointError("0/0")]
)
def test_a_bug_keeps_its_traceback(error, monkeypatch, capsys):
    _command_raising(monkeypatch, error)
    with pytest.raises(type(error), match=str(error)):
        main(["train", "--out", "unused"])
    assert "racon: error:" not in capsys.readouterr().err


def test_validation_raises_the_project_s_error_type():
    """What a user sets (configuration values and types, flags) fails as RaconError, which stays
    a ValueError (or TypeError) for callers that catch those."""
    from racon_warp.learning.configs import PPOConfig, TrainConfig, apply_overrides, get_config

    with pytest.raises(RaconError, match=r"PPOConfig.gamma must be in \(0, 1\]"):
        PPOConfig(gamma=2.0)
    with pytest.raises(
        RaconError, match=r"PPOConfig.hidden_dims\[0\] must be a size in \[1, 8192\] units \(MAX_NETWORK_WIDTH\)"
    ):
        PPOConfig(hidden_dims=(200_000,))  # the limits of issue 34 are validation too
    with pytest.raises(RaconError, match="override 'controller.lr=1'"):
        apply_overrides(get_config("racon"), ["controller.lr=1"])
    with pytest.raises(RaconTypeError, match="configuration key 'seed' must be int") as info:
        TrainConfig.from_dict({"seed": "zero"})
    assert isinstance(info.value, TypeError) and issubclass(RaconError, ValueError)
