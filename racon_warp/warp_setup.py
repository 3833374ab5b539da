"""Warp start-up for the command line and the tests: quiet, and without the CUDA-driver warning
on a machine that has no NVIDIA driver (the kernel preload is :mod:`racon_warp.warp_preload`).

Warp's native library looks for the driver when Warp initialises (``dlopen("libcuda.so")``, then
``libcuda.so.1``; ``nvcuda.dll`` on Windows) and, failing that, prints ``Warp CUDA warning:
Could not find or load the NVIDIA CUDA driver`` to the process's stderr; no Warp setting turns
it off. :func:`init_warp` makes the same check first and, only when it fails, initialises Warp
with stderr captured and passes on every line except that warning.
"""

from __future__ import annotations

import ctypes
import logging
import os
import sys
import tempfile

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
