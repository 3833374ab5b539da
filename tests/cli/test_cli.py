"""The ``racon`` command line, run in-process through :func:`racon_warp.cli.main`."""

import json
import subprocess
import sys

import pytest

from racon_warp import cli


def run(capsys, *args):
    """Exit status, stdout and stderr of ``racon ARGS``; argparse's own errors exit via SystemExit."""
    try:
        code = cli.main(list(args))
    except SystemExit as e:
        code = e.code
    out = capsys.readouterr()
    return code, out.out, out.err


def test_bench_sim_json_is_finite(capsys):
    code, out, err = run(capsys, "bench", "sim", "--device", "cpu", "--num-envs", "2", "--frames", "5", "--json")
    assert code == 0, err
    result = json.loads(out)
    assert result["num_envs"] == 2 and result["device"] == "cpu" and result["substeps"] == 4
    assert result["solver"] == "mujoco-warp"
    assert 0 < result["env_steps_per_s"] < float("inf")


@pytest.mark.parametrize(
    "args, needle",
    [
        (("bench", "sim", "--device", "tpu"), "unknown device 'tpu'"),
        (("bench", "sim", "--num-envs", "0"), "must be > 0"),
        (("db", "info", "nothing"), "unknown database 'nothing'"),
        (("db", "build", "mine", "--from", "no/such/dir", "--out", "x.npz"), "motion source not found: no/such/dir"),
        (("train", "--config", "nope", "--out", "x"), "unknown config 'nope'; choose one of racon, "),
    ],
)
def test_bad_input_is_one_line_exit_2(capsys, args, needle):
    code, _, err = run(capsys, *args)
    assert code == 2, err
    assert needle in err and "Traceback" not in err


def test_missing_database_file_is_one_line(capsys, tmp_path):
    code, _, err = run(capsys, "db", "info", str(tmp_path / "x.npz"))
    assert code == 2 and "not found" in err and err.count("\n") == 1


def walk_parsers(parser, path=()):
    yield path, parser
    for action in parser._actions:
        if action.choices and hasattr(action, "_name_parser_map"):
            for name, sub in action._name_parser_map.items():
                yield from walk_parsers(sub, (*path, name))


def test_help_states_each_default_once():
    parsers = list(walk_parsers(cli.build_parser()))
    assert {p for p, _ in parsers} >= {
        ("bench", "sim"), ("bench", "knn"), ("db", "build"), ("train",), ("export", "policy"), ("export", "usd"), ("export", "video"),
        ("play",), ("plot",), ("eval",),
    }  # fmt: skip
    for path, parser in parsers:
        for action in parser._actions:
            text = parser.formatter_class(prog="racon")._expand_help(action) if action.help else ""
            assert text.count("default") <= 1 and "(default: )" not in text and "(default: None)" not in text, (
                path,
                text,
            )


def test_help_is_quick_and_imports_nothing_heavy():
    """``racon --help`` and every subcommand's help build without Warp, torch or Newton (those
    imports take seconds); checked in a fresh interpreter."""
    code = (
        "import sys, contextlib, io\n"
        "from racon_warp import cli\n"
        "for args in (['--help'], ['bench', 'sim', '--help'], ['db', 'build', '--help'], ['train', '--help'], ['export', 'policy', '--help'],\n"
        "             ['export', 'usd', '--help'], ['export', 'video', '--help'], ['play', '--help'], ['plot', '--help'], ['eval', '--help']):\n"
        "    with contextlib.redirect_stdout(io.StringIO()) as out:\n"
        "        try: cli.main(args)\n"
        "        except SystemExit: pass\n"
        "    assert 'usage: racon' in out.getvalue(), args\n"
        "print(sorted(m for m in ('warp', 'torch', 'newton', 'rsl_rl', 'numpy') if m in sys.modules))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_config_names_match_the_configurations():
    from racon_warp.cli.train import CONFIG_NAMES
    from racon_warp.learning.configs import CONFIGS

    assert CONFIG_NAMES == tuple(CONFIGS)


def test_warp_starts_without_the_cuda_driver_warning():
    """On a machine without the NVIDIA driver Warp's native library prints a warning when it
    initialises; init_warp() keeps it out and passes every other line on."""
    code = "from racon_warp.warp_setup import init_warp; init_warp(); import warp; print(warp.get_device('cpu'))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "cpu", r.stderr
    assert "CUDA warning" not in r.stderr and "initialized" not in r.stdout


def test_compile_notice_reports_new_kernel_modules(tmp_path, monkeypatch, capsys):
    """While Warp builds modules (``<dir>_p<pid>_t<thread>`` renamed to ``<dir>`` when done) the
    notice says so with a count; with nothing to build it stays silent."""
    import time

    import warp as wp

    from racon_warp.cli.console import CompileNotice

    monkeypatch.setattr(wp.config, "kernel_cache_dir", str(tmp_path))
    (tmp_path / "wp_cached_1234567").mkdir()
    with CompileNotice(interval_s=0.02):
        time.sleep(0.1)
    assert capsys.readouterr().err == ""
    with CompileNotice(interval_s=0.02):
        (tmp_path / "wp_new_89abcde_p4242_t1").mkdir()
        time.sleep(0.1)
        (tmp_path / "wp_new_89abcde_p4242_t1").rename(tmp_path / "wp_new_89abcde")
        time.sleep(0.1)
    err = capsys.readouterr().err
    assert "compiling Warp kernels" in err and "0 modules done" in err
    assert err.rstrip().endswith("compiled 1 Warp kernel module in 0 s (cached for the next run)")


def test_outputs_never_clobber_what_racon_did_not_write(capsys, tmp_path):
    """db build --out refuses somebody else's file, a folder and a device node or pipe before
    any work, and leaves them as they were; a racon database is rebuilt in place; --overwrite
    replaces a regular file but never a non-regular one. The exporters' outputs the same way."""
    import os

    from racon_warp.fileio.files import check_output_file
    from racon_warp.motion.database import is_database_file

    from ..conftest import motion_file

    src = motion_file("deepmimic/humanoid3d_walk.txt")
    notes = tmp_path / "notes.npz"
    notes.write_text("my notes")
    build = ("db", "build", "mine", "--from", str(src), "--quiet", "--out")
    code, _, err = run(capsys, *build, str(notes))
    assert (
        code == 2 and "is not a motion database written by racon; pass --overwrite" in err and err.count("\n") == 1
    ), err
    assert notes.read_text() == "my notes"
    code, _, err = run(capsys, *build, str(tmp_path))
    assert code == 2 and "must end in .npz" in err, err
    folder = tmp_path / "dir.npz"
    folder.mkdir()
    code, _, err = run(capsys, *build, str(folder))
    assert code == 2 and "it is a folder" in err, err
    fifo = tmp_path / "pipe.npz"
    os.mkfifo(fifo)
    code, _, err = run(capsys, *build, str(fifo), "--overwrite")
    assert code == 2 and "not a regular file" in err and fifo.exists() and not fifo.is_file(), err
    db = tmp_path / "db.npz"
    assert run(capsys, *build, str(db))[0] == 0 and is_database_file(db)
    assert run(capsys, *build, str(db))[0] == 0  # our own database: rebuilt without --overwrite
    assert run(capsys, *build, str(notes), "--overwrite")[0] == 0 and is_database_file(notes)
    gif = tmp_path / "clip.gif"
    gif.write_bytes(b"GIF89a someone's")
    with pytest.raises(Exception, match="pass --overwrite"):
        check_output_file(gif, "video", suffixes=(".gif",), overwrite=False)
    assert check_output_file(gif, "video", suffixes=(".gif",), overwrite=True) == gif


def test_deeply_nested_json_is_one_error_line(capsys, tmp_path):
    """A play script or metrics.jsonl nested beyond Python's stack is refused like any malformed
    file (one line, exit 2), not a RecursionError traceback."""
    deep = "[" * 100_000 + "]" * 100_000
    script = tmp_path / "deep.json"
    script.write_text(deep)
    code, _, err = run(
        capsys, "export", "usd", str(tmp_path / "none.pt"), "--script", str(script), "--out", str(tmp_path / "x.usda")
    )
    assert code == 2 and "deep.json: not valid play script JSON: RecursionError" in err and err.count("\n") == 1, err
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "metrics.jsonl").write_text('{"iteration": 1, "x": 1.0}\n' + deep + "\n")
    code, _, err = run(capsys, "plot", str(run_dir))
    assert code == 2 and "line 2: not valid metrics JSON: RecursionError" in err and err.count("\n") == 1, err


def test_device_is_checked_before_warp_loads(monkeypatch):
    """--device is refused at parse time (no Warp or torch import): a malformed name always; a
    CUDA device only where the machine shows no NVIDIA driver, or an index beyond its GPUs."""
    import argparse
    from pathlib import Path

    from racon_warp.cli.console import device_name

    assert device_name("cpu") == "cpu"
    for bad in ("tpu", "cuda:x", "gpu:0", "cuda:-1"):
        with pytest.raises(argparse.ArgumentTypeError, match="use cpu, cuda or cuda:N"):
            device_name(bad)
    present = {"/proc/driver/nvidia", "/proc/driver/nvidia/gpus"}
    monkeypatch.setattr(Path, "exists", lambda p: str(p) in present)
    monkeypatch.setattr(Path, "is_dir", lambda p: str(p) in present)
    monkeypatch.setattr(Path, "iterdir", lambda p: iter([p / "0000:01:00.0", p / "0000:02:00.0"]))
    monkeypatch.setattr(sys, "platform", "linux")
    assert device_name("cuda:1") == "cuda:1" and device_name("cuda") == "cuda"
    with pytest.raises(argparse.ArgumentTypeError, match="has 2 CUDA device"):
        device_name("cuda:2")
    present.clear()
    with pytest.raises(argparse.ArgumentTypeError, match="no CUDA device"):
        device_name("cuda:0")
