"""Warp start-up for the command line and the tests: quiet, without the CUDA-driver warning on a
machine that has no NVIDIA driver, and with the kernel modules every simulation needs compiled
in parallel (:func:`preload_modules`).

Warp's native library looks for the driver when Warp initialises (``dlopen("libcuda.so")``, then
``libcuda.so.1``; ``nvcuda.dll`` on Windows) and, failing that, prints ``Warp CUDA warning:
Could not find or load the NVIDIA CUDA driver`` to the process's stderr; no Warp setting turns
it off. :func:`init_warp` makes the same check first and, only when it fails, initialises Warp
with stderr captured and passes on every line except that warning.
"""

from __future__ import annotations

import ctypes
import importlib
import logging
import os
import sys
import tempfile
import time

log = logging.getLogger(__name__)

DRIVER_WARNING = "Warp CUDA warning: Could not find or load the NVIDIA CUDA driver"
_DRIVER_NAMES = {"linux": ("libcuda.so", "libcuda.so.1"), "win32": ("nvcuda.dll",)}


def cuda_driver_missing() -> bool:
    """Whether Warp will fail to load the CUDA driver here (and say so on stderr)."""
    names = _DRIVER_NAMES.get(sys.platform)
    if names is None:  # no CUDA build of Warp (macOS): nothing is printed
        return False
    for name in names:
        try:
            ctypes.CDLL(name)
            return False
        except OSError:
            pass
    return True


def init_warp(*, verbose: bool = False) -> None:
    """Initialise Warp once: log level WARNING unless ``verbose`` (no start-up banner on stdout,
    which would spoil ``--json`` output), forward-only kernels (``wp.config.enable_backward``
    off), without the driver warning where no driver exists. Call it before importing Newton."""
    import warp as wp

    wp.config.log_level = wp.LOG_INFO if verbose else wp.LOG_WARNING
    # Nothing here differentiates through Warp: modules created from now on (Newton's, imported
    # later) generate no adjoint code, which shortens their first compilation; MuJoCo-Warp's and
    # ours say so themselves.
    wp.config.enable_backward = False
    if not cuda_driver_missing() or sys.stderr is None:
        wp.init()
        return
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no stderr to filter (a detached process)
        wp.init()
        return
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            wp.init()
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        lines = captured.read().decode(errors="replace").splitlines(keepends=True)
    sys.stderr.write("".join(line for line in lines if not line.startswith(DRIVER_WARNING)))


PRELOAD_MODULES = (
    "newton._src.geometry.bvh", "newton._src.solvers.mujoco.kernels", "newton._src.sim.articulation",
    "mujoco_warp._src.constraint", "mujoco_warp._src.derivative", "mujoco_warp._src.forward", "mujoco_warp._src.passive",
    "mujoco_warp._src.set_const", "mujoco_warp._src.smooth", "mujoco_warp._src.solver", "mujoco_warp._src.support",
    "racon_warp.retrieval.clip_kernels", "racon_warp.retrieval.kernels", "racon_warp.sim.env_kernels", "racon_warp.sim.kernels",
)  # fmt: skip
"""The Warp modules of module-level kernels that building and stepping a :class:`RaconEnv` on the
mujoco-warp solver loads (``tests/test_warp_setup.py`` keeps the list exact on CPU). They are
two thirds of a cold start's compilation (24 of 35 s on a 2-core CPU); the rest are MuJoCo-Warp's
per-model kernels, which exist only once the first step creates them."""

_preloaded: set[str] = set()


def preload_modules(device) -> float:
    """Compile :data:`PRELOAD_MODULES` for ``device`` (or load them from Warp's kernel cache), in
    parallel threads, one per core (at most 16); returns the seconds it took.

    First use would compile them one after another as the world's build and first step reach
    them; Warp compiles a module's native code outside the GIL, so threads run those compilations
    side by side (on a 2-core CPU the 15 modules take 15 s instead of 24 s; a cold start, 50 s
    instead of 59 s). Once per device and process; ``RACON_PRELOAD=0`` turns it off."""
    import warp as wp

    key = str(device)
    if key in _preloaded or os.environ.get("RACON_PRELOAD", "1") == "0":
        return 0.0
    _preloaded.add(key)
    t0 = time.perf_counter()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    try:
        for name in PRELOAD_MODULES:
            importlib.import_module(name)
        wp.force_load(device, modules=[wp.get_module(name) for name in PRELOAD_MODULES], max_workers=min(cores, 16))
    except Exception as e:  # noqa: BLE001 (a speed-up only: first use loads, and reports, what is needed)
        log.warning("preloading Warp modules failed (%s: %s); they load at first use", type(e).__name__, str(e)[:300])
    return time.perf_counter() - t0
