"""What the user sees on stderr around progress bars: log lines on their own line above a bar."""

import io
import logging
import re
import sys
from pathlib import Path

from tqdm import tqdm

from racon_warp.cli.main import _StderrHandler


def test_log_lines_go_above_a_running_progress_bar(monkeypatch):
    """A log line written while a bar is on screen is a line of its own (not glued to the end of
    the bar, as ``...5/5 [...]racon: checkpoint ...`` was), and the bar is drawn again after it."""
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter("racon: %(message)s"))
    log = logging.getLogger("racon_warp.test_console")
    log.addHandler(handler)
    monkeypatch.setattr(log, "propagate", False)
    monkeypatch.setattr(log, "level", logging.INFO)
    try:
        bar = tqdm(total=5, desc="train", file=sys.stderr)
        bar.update(5)
        log.info("checkpoint runs/tour/model_last.pt (iteration 5)")
        drawn_before = err.getvalue().count("5/5")
        bar.close()
    finally:
        log.removeHandler(handler)
    text = err.getvalue()
    assert "racon: checkpoint runs/tour/model_last.pt (iteration 5)" in re.split(r"[\r\n]", text), text
    assert text.count("5/5") > drawn_before  # redrawn below the line


def test_compiler_warnings_never_reach_the_user(tmp_path):
    """What Warp's in-process C++ compiler writes to file descriptor 2 (a clang warning with its
    source excerpt, as Newton's render kernel gives on the first video export) is dropped; other
    native output and Python's own stderr lines still arrive, in a real process on a real fd 2."""
    import os
    import subprocess

    import racon_warp

    code = r"""
import os, sys
from racon_warp.cli.console import compiler_output_hidden
with compiler_output_hidden():
    print("racon: compiling Warp kernels ...", file=sys.stderr)
    os.write(2, b"/root/.cache/warp/wp_render.cpp:9897:30: warning: implicit conversion from 'long' to 'const wp::int32' changes value from 4293450445 to -1516851 [-Wconstant-conversion]\n")
    os.write(2, b" 9897 |     const wp::int32 var_68 = 4293450445;\n      |                     ~~~~~~   ^~~~~~~~~~\n")
    os.write(2, b"/root/.cache/warp/wp_render.cpp:10127:9: note: in instantiation of function template specialization requested here\n")
    os.write(2, b"2 warnings generated.\n")
    os.write(2, b"native library: something else\n")
print("racon: done", file=sys.stderr)
"""
    env = {**os.environ, "PYTHONPATH": str(Path(racon_warp.__file__).parents[1])}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stderr.splitlines() == [
        "racon: compiling Warp kernels ...",
        "native library: something else",
        "racon: done",
    ], r.stderr


def test_log_lines_start_a_line_of_their_own_after_a_compile_notice(tmp_path, monkeypatch):
    """On a terminal the compile notice rewrites one line without ending it; a log line written
    meanwhile starts on a line of its own (it was glued to the notice: ``... 5 sracon: world of
    64 characters ...``), and the notice goes on below it."""
    import time

    import warp as wp

    from racon_warp.cli.console import CompileNotice
    from racon_warp.cli.main import say

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    err = Terminal()
    monkeypatch.setattr(sys, "stderr", err)
    monkeypatch.setattr(wp.config, "kernel_cache_dir", str(tmp_path))
    with CompileNotice(interval_s=0.02):
        (tmp_path / "wp_new_89abcde_p4242_t1").mkdir()
        time.sleep(0.1)
        say("racon: world of 64 characters on cpu")
        time.sleep(0.1)
    lines = err.getvalue().split("\n")
    assert "racon: world of 64 characters on cpu" in lines, lines
    assert lines[-1] == "" and lines[-2].startswith("racon: compiled 0 Warp kernel modules"), lines


def test_every_option_of_every_command_says_what_it_does():
    """``--help`` explains every option (``racon play --help`` showed ``--seed SEED`` bare), and
    ``racon --help`` shows an example of every command a newcomer runs first."""
    import argparse

    from racon_warp.cli import build_parser

    def parsers(parser, path=("racon",)):
        yield path, parser
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    yield from parsers(sub, (*path, name))

    bare = [f"{' '.join(path)} {a.option_strings[-1]}" for path, p in parsers(build_parser()) for a in p._actions
            if a.option_strings and a.help in (None, "") and not isinstance(a, argparse._HelpAction)]  # fmt: skip
    assert not bare, bare
    top = build_parser().format_help()
    for command in ("db build", "train", "eval", "play", "export video", "plot"):
        assert f"  racon {command} " in top, command


def test_bench_says_what_its_first_step_and_its_falls_mean(capsys):
    """The benchmark's first step is 'kernel compilation' only when kernels were compiled, and
    its falls are said to be expected (random joint targets, no policy), not a failure."""
    from racon_warp.cli import main

    assert main(["bench", "sim", "--num-envs", "2", "--frames", "3"]) == 0
    out = capsys.readouterr().out
    first = next(line for line in out.splitlines() if "first step" in line)
    assert "kernel modules compiled" in first or "warm-up; kernels from Warp's cache" in first, first
    assert "(expected: random joint targets, no policy)" in next(
        line for line in out.splitlines() if "fallen" in line
    ), out
