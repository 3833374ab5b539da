"""Ctrl-C and ``kill`` as a request to end an open-ended command (a play in a viewer or a
browser) cleanly: the command finishes its frame, then writes its log and summary.

Python's own Ctrl-C raises ``KeyboardInterrupt`` wherever the main thread happens to be, and one
raised inside a ``__del__`` or a weakref callback (Warp frees arrays that way on every step) is
printed as "Exception ignored" and lost, so a single Ctrl-C could leave a play running. Here the
signal only sets a flag that the loop reads once a frame; a second signal raises
``KeyboardInterrupt`` at once, for a loop that no longer comes round.

A supervisor that signals every process of a job (systemd's control group, SLURM's cancel) can
reach a torchrun worker twice within milliseconds, directly and through torchrun: a repeat within
:data:`REPEAT_S` is the same request, not the second one.
"""

from __future__ import annotations

import os
import signal
import sys
import time

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""Ctrl-C at the terminal, and ``kill PID`` (a served play in the background, a container's stop)."""
REPEAT_S = 1.0
"""Seconds [s] after the first signal within which another one is the same request."""


def _stderr_fd() -> int:
    """The descriptor ``sys.stderr`` writes to: the terminal's copy while ``racon`` hides the
    compiler's output on descriptor 2 (:func:`~.console.compiler_output_hidden`). A handler writes
    to it directly: ``sys.stderr.write`` from a handler that interrupted another write to it
    raises (a reentrant call), and a logging lock could be held by the code interrupted."""
    try:
        return sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):  # a test's capture, no stderr
        return 2


class StopRequest:
    """``with StopRequest() as stop: while not stop.requested: ...``; ``stop.requested`` names the
    first signal (``"SIGINT"``, ``"SIGTERM"``), else ``None``.

    A signal that was ignored when the block began stays ignored: a job started with ``&`` from a
    script has SIGINT ignored by its shell, and Ctrl-C meant for the script must not end it. So
    does one whose handler Python did not install (it could not be put back). Handlers are
    installed in the main thread only (elsewhere the block changes nothing)."""

    def __init__(self, signals: tuple[signal.Signals, ...] = STOP_SIGNALS, clock=time.monotonic, notice: str = ""):
        """``notice``: what the command does now, said on stderr as the first signal arrives (a
        training iteration may take a while, and a second Ctrl-C would stop it unsaved)."""
        self.signals = signals
        self.notice = notice
        self.requested: str | None = None
        self._clock = clock
        self._first_s = 0.0
        self._previous: dict[signal.Signals, object] = {}

    def is_set(self) -> bool:
        """Whether a stop was asked (what a loop reads once a frame or iteration)."""
        return self.requested is not None

    def _handle(self, signum: int, frame) -> None:
        now = self._clock()
        if self.requested is None:
            self.requested, self._first_s = signal.Signals(signum).name, now
            if self.notice:
                os.write(_stderr_fd(), f"\nracon: {self.requested}: {self.notice}\n".encode())
        elif now - self._first_s > REPEAT_S:  # the second: the loop did not come round to the first
            raise KeyboardInterrupt

    def __enter__(self) -> StopRequest:
        for sig in self.signals:
            try:
                previous = signal.getsignal(sig)
                if previous is signal.SIG_IGN or previous is None:
                    continue
                signal.signal(sig, self._handle)
            except ValueError:  # not the main thread: signals stay as they are
                return self
            self._previous[sig] = previous
        return self

    def __exit__(self, *exc) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        self._previous.clear()


__all__ = ["REPEAT_S", "STOP_SIGNALS", "StopRequest"]
