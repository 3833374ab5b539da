"""Pieces shared by the ``racon`` subcommands: the help formatter, argument types, progress
bars and the Warp start-up notices.

Only the standard library is imported at the top: building the parser and printing ``--help``
must not load Warp, torch or Newton (``racon --help`` answers in a fraction of a second).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import re
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path


class Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Shows each option's default, except where there is none to show (no value, an empty
    string, an off flag) or the help text already says what the default is."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default is None or action.default is False or action.default == "":
            return text
        return super()._get_help_string(action)


def add_command(sub, name: str, func, formatter, help: str, description: str | None = None) -> argparse.ArgumentParser:
    """Register subcommand ``name`` on ``sub`` (an ``add_subparsers`` result), run as
    ``func(args) -> int`` (the exit status); returns its parser for the arguments."""
    parser = sub.add_parser(name, help=help, description=description, formatter_class=formatter)
    parser.set_defaults(func=func)
    return parser


def add_group(sub, name: str, formatter, help: str, dest: str, metavar: str):
    """Register ``name`` on ``sub`` as a group of subcommands (``racon bench sim``); returns the
    group's ``add_subparsers``, which requires one of them (``dest`` holds which, ``metavar``
    names it in ``--help``)."""
    return sub.add_parser(name, help=help, formatter_class=formatter).add_subparsers(
        dest=dest, metavar=metavar, required=True
    )


def _whole_number(text: str, minimum: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < minimum:
        raise argparse.ArgumentTypeError(
            f"must be > {minimum - 1}, got {value}" if minimum else f"must be >= 0, got {value}"
        )
    return value


def positive_int(text: str) -> int:
    """argparse type: a whole number > 0."""
    return _whole_number(text, 1)


def positive_int_up_to(maximum: int, limit: str):
    """argparse type: a whole number in 1..``maximum``, the bound named ``limit`` in its refusal
    (a count that sizes an allocation, such as the frames a play records)."""

    def parse(text: str) -> int:
        value = _whole_number(text, 1)
        if value > maximum:
            raise argparse.ArgumentTypeError(f"must be at most {maximum:,} ({limit}), got {text[:40]}")
        return value

    return parse


def non_negative_float(text: str) -> float:
    """argparse type: a finite number >= 0 (``nan``, ``inf`` and negatives are refused)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


def device_name(text: str) -> str:
    """argparse type of ``--device``: ``cpu``, ``cuda`` or ``cuda:N``, checked at parse time,
    before Warp or torch load (seconds): a CUDA device on a Linux machine without any trace of an
    NVIDIA driver (``/proc/driver/nvidia``, ``/dev/nvidiactl``), or an index beyond the GPUs the
    driver lists (``/proc/driver/nvidia/gpus``), is refused here. Anything less certain is left to
    Warp, which checks again when the device is opened."""
    m = re.fullmatch(r"cpu|cuda(?::(\d+))?", text)
    if m is None:
        raise argparse.ArgumentTypeError(f"unknown device {text!r}; use cpu, cuda or cuda:N")
    if text.startswith("cuda") and sys.platform.startswith("linux"):
        if not Path("/proc/driver/nvidia").exists() and not Path("/dev/nvidiactl").exists():
            raise argparse.ArgumentTypeError(
                f"unknown device {text!r}: this machine has no CUDA device (no NVIDIA driver); use cpu"
            )
        gpus = Path("/proc/driver/nvidia/gpus")
        count = len(list(gpus.iterdir())) if gpus.is_dir() else 0
        if count and m[1] is not None and int(m[1]) >= count:
            raise argparse.ArgumentTypeError(
                f"unknown device {text!r}: this machine has {count} CUDA device(s), cuda:0 to cuda:{count - 1}"
            )
    return text


def start_warp() -> None:
    """Initialise Warp for a command (``racon`` does it before running any): quiet unless
    ``RACON_DEBUG`` is set, no CUDA-driver warning on a machine without a GPU."""
    from ..warp_setup import init_warp

    init_warp(verbose=bool(os.environ.get("RACON_DEBUG")))


class CompileNotice:
    """Says on stderr, while it happens, that Warp kernels are being compiled (the first use of a
    kernel module on a machine, minutes on a small CPU), with the
    modules finished so far and the elapsed time; silent when the kernel cache holds them.

    It watches Warp's kernel cache folder (``wp.config.kernel_cache_dir``): Warp builds a module
    in ``<module dir>_p<pid>_t<thread>`` and renames it to ``<module dir>`` when done. Start it
    after :func:`start_warp`; stop it (or leave the ``with`` block) before a progress bar starts.
    """

    running: set[CompileNotice] = set()
    """Notices started and not stopped yet; ``racon`` stops them when a command ends, also by an error."""

    def __init__(self, enabled: bool = True, interval_s: float = 1.0, log_every_s: float = 15.0):
        self.enabled = enabled
        self.interval_s = interval_s
        self.log_every_s = log_every_s
        self._last_line_s = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._shown = False
        self.compiled = 0
        self._line_open = False  # on a terminal: the notice's line has no newline yet
        """Kernel modules Warp compiled (not found in its cache) while the notice ran; set by :meth:`stop`."""

    def __enter__(self) -> CompileNotice:
        return self.start()

    def start(self) -> CompileNotice:
        """Start watching (``with CompileNotice():`` does it)."""
        if not self.enabled:
            return self
        import warp as wp

        self._dir = wp.config.kernel_cache_dir
        if not self._dir or not os.path.isdir(self._dir):
            return self
        self._before = set(os.listdir(self._dir))
        self._start = time.perf_counter()
        self._tty = sys.stderr.isatty()
        self._thread = threading.Thread(target=self._watch, name="racon-compile-notice", daemon=True)
        self._thread.start()
        CompileNotice.running.add(self)
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _counts(self) -> tuple[int, int]:
        new = set(os.listdir(self._dir)) - self._before
        building = sum(1 for n in new if "_p" in n and n.rsplit("_p", 1)[1].split("_t")[0].isdigit())
        return len(new) - building, building

    def _watch(self) -> None:
        while not self._stop.wait(self.interval_s):
            done, building = self._counts()
            if not (done or building):
                continue
            elapsed = time.perf_counter() - self._start
            line = f"racon: compiling Warp kernels (first use on this machine; cached in {self._dir}): {done} modules done, {elapsed:.0f} s"
            if self._tty:
                sys.stderr.write("\r" + line)
                self._line_open = True
            elif elapsed - self._last_line_s >= self.log_every_s or not self._shown:
                sys.stderr.write(line + " ...\n")  # not a terminal (a log file): a line now and then
                self._last_line_s = elapsed
            sys.stderr.flush()
            self._shown = True

    def stop(self) -> None:
        CompileNotice.running.discard(self)
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join()
        self._thread = None
        self.compiled = done = self._counts()[0]
        if self._shown:
            self.end_line()  # finish the line the notice kept rewriting
            modules = "1 Warp kernel module" if done == 1 else f"{done} Warp kernel modules"
            sys.stderr.write(
                f"racon: compiled {modules} in {time.perf_counter() - self._start:.0f} s (cached for the next run)\n"
            )
            sys.stderr.flush()

    def end_line(self) -> None:
        """End the notice's terminal line, so that the next line written starts on its own (the
        notice writes its next update on a line below)."""
        if self._line_open:
            sys.stderr.write("\n")
            self._line_open = False


_DIAGNOSTIC = re.compile(r"^\S+\.(?:cpp|cu|cc|c|h|hpp)(?::\d+)+: (?:warning|note|error|fatal error): ")
"""The first line of a C++ compiler's diagnostic (``file.cpp:9897:30: warning: ...``)."""
_DIAGNOSTIC_MORE = re.compile(
    r"^\s*\d*\s*\|.*$|^\s*\d+ (?:warnings?|errors?)(?: and \d+ (?:warnings?|errors?))? generated\.$"
)
"""Lines that belong to the diagnostic above them: source excerpts (``9897 |  ...``, ``     |  ^~~``) and clang's ``N warnings generated.``"""


def without_compiler_diagnostics(text: str) -> str:
    """``text`` without the C++ compiler's diagnostics and their source excerpts."""
    kept, inside = [], False
    for line in text.splitlines(keepends=True):
        if _DIAGNOSTIC.match(line):
            inside = True
        elif not (inside and _DIAGNOSTIC_MORE.match(line.rstrip("\n"))):
            inside = False
            kept.append(line)
    return "".join(kept)


def _writes_to_fd2(stream) -> bool:
    try:
        return stream.fileno() == 2
    except (AttributeError, OSError, ValueError):  # a test's capture, a closed stream
        return False


@contextlib.contextmanager
def compiler_output_hidden() -> Iterator[None]:
    """Keep the warnings of the C++ compiler that Warp runs on kernel sources on the CPU (clang, in
    this process, writing to file descriptor 2: ``-Wconstant-conversion`` warnings of Newton's
    render kernel with source excerpts) from the user, with nothing else lost.

    File descriptor 2 is redirected to a temporary file for the block; Python's own ``sys.stderr``
    (log lines, progress bars, the compile notice) keeps writing to the terminal through a copy of
    the original descriptor. When the block ends, whatever native code wrote there other than
    compiler diagnostics is passed on."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (AttributeError, OSError, ValueError):  # no stderr (a detached process)
        yield
        return
    python_stderr = sys.stderr if _writes_to_fd2(sys.stderr) else None
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        if python_stderr is not None:
            sys.stderr = open(
                os.dup(saved), "w", buffering=1, encoding=python_stderr.encoding, errors=python_stderr.errors
            )
        try:
            yield
        finally:
            if python_stderr is not None:
                sys.stderr.close()
                sys.stderr = python_stderr
            os.dup2(saved, 2)
            os.close(saved)
            captured.seek(0)
            rest = without_compiler_diagnostics(captured.read().decode(errors="replace"))
            if rest:
                sys.stderr.write(rest)
                sys.stderr.flush()


def end_compile_notice_lines() -> None:
    """Before writing a line to stderr: end the line of every running compile notice."""
    for notice in list(CompileNotice.running):
        notice.end_line()


def stop_compile_notices() -> None:
    for notice in list(CompileNotice.running):
        notice.stop()


class LazyBar:
    """A tqdm progress bar on stderr that appears at its first update, ending a running
    :class:`CompileNotice` first (so the two never share a line)."""

    def __init__(
        self, total: int | None, desc: str, unit: str, enabled: bool = True, notice: CompileNotice | None = None
    ):
        self._kwargs = dict(total=total, desc=desc, unit=unit, disable=not enabled, file=sys.stderr)
        self._notice = notice
        self.bar = None

    def update(self, n: int = 1, **postfix) -> None:
        if self.bar is None:
            if self._notice is not None:
                self._notice.stop()
            from tqdm import tqdm

            # the first update starts the clock: counted as done before it (initial), not as
            # done in the microsecond since the bar appeared (a 5,000 it/s first reading)
            self.bar = tqdm(initial=n, **self._kwargs)
        else:
            self.bar.update(n)
        if postfix:
            self.bar.set_postfix(**postfix)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
