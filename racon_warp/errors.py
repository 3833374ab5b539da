"""The project's one error type for problems the user can fix (a bad file, flag or name).

``racon`` prints these (and ``OSError``) as one line, ``racon: error: <what>, <which
file/argument>``, and exits with status 2; a ``MemoryError`` too, naming the file being read
(:class:`racon_warp.limits.reading`): every value a file gives is checked against a limit and
the machine's memory first, so one that still runs out is a machine too small, not a bug. Anything else that escapes a command is a bug and keeps
its traceback: validation of what a user gives (flags, configuration keys, files, databases)
raises these, while checks of our own callers' arguments (a shape passed between modules) raise
``ValueError``.
"""

from __future__ import annotations


class RaconError(ValueError):
    """A user-facing problem; the message names the file, argument, frame or field at fault."""


class RaconTypeError(RaconError, TypeError):
    """A user-given value of the wrong type (a configuration key, a file's field); also a ``TypeError``."""


class CheckpointError(RaconError):
    """A checkpoint file that is not one of ours, is damaged, or does not fit this run."""


class TrainingDivergedError(RaconError, FloatingPointError):
    """Training stayed non-finite after its rollbacks with lowered learning rates."""


class UnknownNameError(RaconError, KeyError):
    """An unknown configuration, database or other name (also a ``KeyError`` for lookups)."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


__all__ = ["CheckpointError", "RaconError", "RaconTypeError", "TrainingDivergedError", "UnknownNameError"]
