"""Warp start-up: the module-level kernel modules compiled in parallel before first use
(``PRELOAD_MODULES``, loaded by :func:`racon_warp.warp_preload.preload_world_modules`) are exactly
the module-level ones a simulation loads, so that the preload neither compiles a module no run
needs nor leaves one for first use."""

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import warp as wp

from racon_warp.warp_preload import PRELOAD_MODULES

ROOT = Path(__file__).resolve().parents[2]


@wp.kernel
def _fill_kernel(value: float, out: wp.array[float]):
    out[wp.tid()] = value


@wp.kernel(module="unique")
def _empty_kernel(value: float, out: wp.array[float]):
    out[wp.tid()] = value


# Build an environment and step it through two retrieval decisions and a forced reset of every
# character (the paths a training iteration takes), with the preload off and Warp logging each
# module it loads. What resolving the databases loads first (building them on a cold cache runs
# forward kinematics) is not the simulation's: the log is read from MARK on.
MARK = "-- simulation starts --"
_STEPS = f"""
MARK = {MARK!r}
import torch
from racon_warp.cli.console import start_warp
start_warp()
from racon_warp.learning.configs import get_config
from racon_warp.motion.registry import resolve_databases
from racon_warp.task.env import RaconEnv
databases = resolve_databases(["locomotion", "cartwheel"])  # builds them (and loads FK) on a cold cache
print(MARK, flush=True)
env = RaconEnv(get_config("racon").env, databases, 4, "cpu", seed=0)
g = torch.Generator().manual_seed(0)
for t in range(2 * env.interval):
    if t % env.interval == 0:
        env.decision_obs()
        env.retrieve(torch.randn(env.num_envs, env.num_retriever_actions, generator=g))
    env.controller_obs()
    env.step(0.3 * torch.randn(env.num_envs, env.num_actions, generator=g))
env.reset(torch.ones(env.num_envs, dtype=torch.bool), env._reset_uniform)
"""


def _is_python_module(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


@pytest.mark.slow
def test_preloaded_modules_are_the_ones_a_simulation_loads():
    env = {**os.environ, "RACON_PRELOAD": "0", "RACON_DEBUG": "1", "PYTHONPATH": str(ROOT)}
    run = subprocess.run([sys.executable, "-c", _STEPS], cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    assert MARK in run.stdout, run.stdout[-2000:]
    log = run.stdout.split(MARK, 1)[1]
    loaded = set(re.findall(r"Module (\S+) (?:[0-9a-f]{7} )?load on device 'cpu'", log))
    assert loaded, "Warp logged no module load: the log format changed"
    # module-level kernels live in the Warp module named after their Python module; per-model
    # closures and "unique" kernels in modules of their own
    module_level = {name for name in loaded if _is_python_module(name)}
    assert module_level - set(PRELOAD_MODULES) == set(), "loaded at first use, not preloaded"
    assert set(PRELOAD_MODULES) - module_level == set(), "preloaded, but no simulation step loads them"


def test_recorded_launches_run_nothing_and_name_their_modules():
    """Inside `_launches_recorded`, a launch (plain or tiled) records its kernel's module, device
    and block size and writes nothing, unless it has no threads (then Warp loads nothing either);
    a conditional loop runs its body once (no kernel sets its condition); outside, launches run
    again."""
    from racon_warp.warp_preload import _launches_recorded
    from racon_warp.warp_setup import init_warp

    init_warp()
    out = wp.zeros(4, dtype=float, device="cpu")
    flag = wp.ones(1, dtype=int, device="cpu")
    bodies = []
    with _launches_recorded() as launched:
        wp.launch(_fill_kernel, dim=4, inputs=[2.0], outputs=[out], device="cpu")
        wp.launch(_empty_kernel, dim=0, inputs=[2.0], outputs=[out], device="cpu")  # no threads: loads nothing
        wp.launch_tiled(_fill_kernel, dim=[4], inputs=[3.0], outputs=[out], device="cpu", block_dim=1)
        wp.capture_while(flag, while_body=lambda: bodies.append("body"))
    assert out.numpy().tolist() == [0.0] * 4, "a recorded launch ran"
    assert bodies == ["body"]
    assert {(name, device, dim) for name, device, dim in launched} == {(_fill_kernel.module.name, "cpu", 1)}
    wp.launch(_fill_kernel, dim=4, inputs=[2.0], outputs=[out], device="cpu")
    assert out.numpy().tolist() == [2.0] * 4, "launches stay recorded after the block"
    dirty = wp.full(4096, 7.0, dtype=float, device="cpu")
    del dirty  # its memory, 7s, is what a plain wp.empty of that size may hand out next
    with _launches_recorded():
        assert not wp.empty(4096, dtype=float, device="cpu").numpy().any(), "a dry pass must read zeros, not garbage"


def test_world_preload_survives_a_failing_throwaway_build(monkeypatch, caplog):
    """If the throwaway world cannot be built (the preload is only a speed-up), the preload
    warns, still loads the listed module-level modules, and leaves launching restored."""
    import logging

    from warp._src.context import Module

    from racon_warp import warp_preload, warp_setup

    warp_setup.init_warp()
    monkeypatch.delenv("RACON_PRELOAD", raising=False)
    monkeypatch.setattr(warp_preload, "_preloaded", set())
    loaded, real_load = [], Module.load

    def load_spy(self, device, block_dim=None, *args, **kwargs):
        loaded.append(self.name)
        return real_load(self, device, block_dim, *args, **kwargs)

    def broken_build():
        raise RuntimeError("no such asset")

    monkeypatch.setattr(Module, "load", load_spy)
    with caplog.at_level(logging.WARNING, logger="racon_warp.warp_preload"):
        count, _ = warp_preload.preload_world_modules("cpu", broken_build)
    assert count == len(PRELOAD_MODULES) and sorted(loaded) == sorted(PRELOAD_MODULES)
    assert any("no such asset" in r.getMessage() for r in caplog.records)
    out = wp.zeros(2, dtype=float, device="cpu")
    wp.launch(_fill_kernel, dim=2, inputs=[1.0], outputs=[out], device="cpu")
    assert out.numpy().tolist() == [1.0, 1.0], "launching was left recorded"
