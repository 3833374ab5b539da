"""The ``racon`` command: the parser of every subcommand, the error style and the exit status.

Every subcommand prints one clear line and exits with status 2 on bad input (unknown device,
malformed file, wrong shape: a :class:`~racon_warp.errors.RaconError` or an ``OSError``), never a
traceback; any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import sys

from ..errors import RaconError
from ..limits import file_being_read, shorten
from .console import (
    Formatter,
    compiler_output_hidden,
    end_compile_notice_lines,
    start_warp,
    stop_compile_notices,
)

__all__ = ["UsageError", "build_parser", "main", "say", "user_message"]


class UsageError(RaconError):
    """A bad command line (unknown flag, bad value), reported like every other user error."""


class _Parser(argparse.ArgumentParser):
    """argparse with the project's error style: one line, no usage dump (``--help`` has it)."""

    def error(self, message: str):
        what, argument = message, ""
        if message.startswith("argument ") and ": " in message:
            argument, what = message[len("argument ") :].split(": ", 1)
        raise UsageError(f"{what}, argument {argument}" if argument else message)


def build_parser() -> argparse.ArgumentParser:
    """The ``racon`` parser. Each command group comes from an ``add_*_parser(subparsers, formatter)``
    hook of its module in this package; those import only the standard library at the top, so
    building the parser (and ``--help``) loads neither Warp nor torch."""
    from .bench import add_bench_parser
    from .db import add_db_parser
    from .eval import add_eval_parser
    from .export import add_export_parser
    from .play import add_play_parser
    from .plot import add_plot_parser
    from .results import add_results_parser
    from .train import add_train_parser

    parser = _Parser(
        prog="racon",
        description=(
            "racon_warp: physically simulated humanoids that follow gamepad commands in the style of\n"
            "motion clips retrieved at run time (RACon), on Newton and Warp.\n\n"
            "Examples:\n"
            "  racon bench sim --device cpu --num-envs 16 --frames 60\n"
            "  racon bench sim --device cuda:0 --num-envs 4096 --frames 300 --json\n"
            "  racon db build locomotion --out loco.npz\n"
            "  racon db build zombie --from examples/zombie --out zombie.npz\n"
            "  racon train --config racon --num-envs 4096 --device cuda:0 --iterations 1000 --out runs/racon\n"
            "  racon eval runs/racon/model_last.pt --num-envs 64\n"
            "  racon eval runs/racon/model_last.pt --db loco.npz zombie.npz --suite turns --out results/\n"
            "  racon export policy runs/racon/model_last.pt --out exported/\n"
            "  racon play runs/racon/model_last.pt --headless --script examples/demo.json --log retrievals.jsonl\n"
            "  racon play runs/racon/model_last.pt --web --port 8080   (then ssh -L 8080:localhost:8080 HOST)\n"
            "  racon export usd runs/racon/model_last.pt --script examples/demo.json --out demo.usda\n"
            "  racon export video runs/racon/model_last.pt --script examples/demo.json --out demo.gif\n"
            "  racon results runs/racon runs/amp runs/drecon --num-envs 64 --out docs/results.md\n"
            "  racon plot runs/racon\n"
        ),
        formatter_class=Formatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    for add_parser in (
        add_bench_parser,
        add_db_parser,
        add_train_parser,
        add_export_parser,
        add_play_parser,
        add_eval_parser,
        add_results_parser,
        add_plot_parser,
    ):
        add_parser(sub, Formatter)
    return parser


def _flags(parser: argparse.ArgumentParser) -> set[str]:
    """Every option string of ``parser`` and its subcommands."""
    out = set()
    for action in parser._actions:
        out.update(action.option_strings)
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                out |= _flags(sub)
    return out


def user_message(error: BaseException, flags: set[str] = frozenset()) -> str:
    """The one line ``racon`` prints for a user error: the message, with internal configuration
    names (``WorldConfig.substeps``, ``RetrievalConfig.metric``) turned into the flag that sets
    them (``--substeps``, ``--retrieval-metric``) or the plain field name."""
    if isinstance(error, OSError) and error.strerror:
        text = f"{error.strerror.lower()}, {error.filename}" if error.filename else error.strerror.lower()
    else:
        text = str(error)

    def plain(m: re.Match) -> str:
        field = m[2].replace("_", "-")
        for flag in (f"--{field}", f"--{m[1].lower()}-{field}"):
            if flag in flags:
                return flag
        return f"setting {m[2]!r}"

    line = re.sub(r"\b([A-Z]\w*)Config\.(\w+)", plain, text.splitlines()[0] if text else type(error).__name__)
    return shorten(line)


def say(line: str) -> None:
    """Write one line to ``sys.stderr`` above any progress bar on screen: tqdm clears its bar,
    the line is written, the bar is drawn again below it (written plainly, the line would be
    glued to the end of the bar)."""
    end_compile_notice_lines()  # the same for a compile notice's line
    tqdm = sys.modules.get("tqdm")  # a bar can only be on screen once tqdm was imported
    if tqdm is not None and getattr(tqdm.tqdm, "_instances", None):
        tqdm.tqdm.write(line, file=sys.stderr)
    else:
        print(line, file=sys.stderr)


class _StderrHandler(logging.StreamHandler):
    """Log lines to whatever ``sys.stderr`` is when they are written (callers and tests may swap
    it), above any progress bar (:func:`say`)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            say(self.format(record))
        except Exception:
            self.handleError(record)

    def __init__(self):
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:
        pass


def main(argv: list[str] | None = None) -> int:
    """The ``racon`` command. Returns the exit status: 0, 2 for any user error (one line on
    stderr, ``racon: error: <what>, <which file/argument>``), 130 on Ctrl-C. Warp starts only
    after the command line parsed (quiet unless ``RACON_DEBUG``; see :func:`console.start_warp`)."""
    library = logging.getLogger("racon_warp")
    if not any(
        isinstance(h, _StderrHandler) for h in library.handlers
    ):  # once, though main() may run many times in one process
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter("racon: %(message)s"))
        library.addHandler(handler)
    library.setLevel(logging.DEBUG if os.environ.get("RACON_DEBUG") else logging.INFO)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help
        return e.code if isinstance(e.code, int) else 0
    except UsageError as e:
        print(f"racon: error: {shorten(str(e))}", file=sys.stderr)
        return 2
    try:
        precheck = getattr(args, "precheck", None)
        if precheck is not None:  # typos and missing files answered before Warp and torch load (seconds)
            precheck(args)
        start_warp()  # after parsing: --help and usage errors never load Warp
        if os.environ.get("RACON_DEBUG"):
            return args.func(args)
        with compiler_output_hidden():
            try:
                return args.func(args)
            finally:
                stop_compile_notices()  # its last line goes to the terminal, not the redirected stderr
    except (RaconError, OSError) as e:
        # RaconError: our validation of what the user gave; OSError: files and folders. Anything
        # else is a bug and keeps its traceback (racon_warp.errors)
        say(f"racon: error: {user_message(e, _flags(parser))}")
        if os.environ.get("RACON_DEBUG"):
            raise
        return 2
    except MemoryError as e:  # a value that passed every limit still asked for more than the machine had
        where = file_being_read(e)
        print(
            f"racon: error: {where + ': ' if where else ''}out of memory (the machine could not allocate what {'this file asks for' if where else 'this command needs'})",
            file=sys.stderr,
        )
        if os.environ.get("RACON_DEBUG"):
            raise
        return 2
    except KeyboardInterrupt:  # Ctrl-C: files being written were left as they were (atomic writes)
        say("racon: interrupted")
        return 130
    finally:
        stop_compile_notices()
