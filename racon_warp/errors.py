"""The project's one error type for problems the user can fix (a bad file, flag or name).

``racon`` prints these as one line, ``racon: error: <what>, <which file/argument>``, and exits
with status 2. Anything else that escapes a command is a bug and keeps its traceback.
"""

from __future__ import annotations


class RaconError(ValueError):
    """A user-facing problem; the message names the file, argument, frame or field at fault."""


class UnknownNameError(RaconError, KeyError):
    """An unknown configuration, database or other name (also a ``KeyError`` for lookups)."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


__all__ = ["RaconError", "UnknownNameError"]
