import json
import subprocess
import sys


def run(*args):
    return subprocess.run([sys.executable, "-m", "racon_warp.cli", *args], capture_output=True, text=True, timeout=900)


def test_bench_sim_json_is_finite():
    r = run("bench", "sim", "--device", "cpu", "--num-envs", "2", "--frames", "5", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["num_envs"] == 2 and out["device"] == "cpu" and out["substeps"] == 4
    assert out["solver"] == "mujoco-warp"
    assert 0 < out["env_steps_per_s"] < float("inf")


def test_bad_input_is_one_line_exit_2(tmp_path):
    for args, needle in [
        (("bench", "sim", "--device", "tpu"), "unknown device 'tpu'"),
        (("bench", "sim", "--num-envs", "0"), "must be > 0"),
        (("db", "info", "nothing"), "unknown database 'nothing'"),
        (("db", "info", str(tmp_path / "x.npz")), "not found"),
    ]:
        r = run(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert needle in r.stderr
        assert "Traceback" not in r.stderr


def test_help_teaches():
    r = run("--help")
    assert r.returncode == 0 and "racon bench sim" in r.stdout
