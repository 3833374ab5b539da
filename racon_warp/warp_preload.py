"""The kernel preload: every Warp module a simulation needs, compiled in parallel before first
use (:func:`preload_world_modules` before the world is built, :func:`preload_step_modules`
before its first step), where first use would compile them one after another.

It names the per-model kernels that MuJoCo-Warp and Newton create in factory functions by
running a throwaway build and step with every launch recorded instead of performed
(:func:`_launches_recorded`), which replaces ``wp.launch`` and friends for the duration of the
block through Warp's private module ``warp._src.context``. That is the only place the project
touches Warp's private API, and it runs only on the Warp release it was written for
(:data:`RECORDING_WARP`); on another, the preload is off and the kernels compile at first use.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import os
import time
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

log = logging.getLogger(__name__)

RECORDING_WARP = "1.19."
"""The Warp release whose private launch path (``warp._src.context``: ``_normalize_launch_dim``,
``_resolve_launch_block_dim``, ``launch``) :func:`_launches_recorded` mirrors."""


def recording_supported() -> bool:
    """Whether the installed Warp is the release :func:`_launches_recorded` was written for."""
    import warp as wp

    return wp.config.version.startswith(RECORDING_WARP)


def _preload_on() -> bool:
    """The preload runs unless ``RACON_PRELOAD=0`` or another Warp release is installed (said once)."""
    if os.environ.get("RACON_PRELOAD", "1") == "0":
        return False
    if not recording_supported():
        if not _said_off:
            import warp as wp

            log.info(
                "Warp %s: the kernel preload records launches the way Warp %sx does, so it is off; kernels compile at first use",
                wp.config.version,
                RECORDING_WARP,
            )
            _said_off.append(True)
        return False
    return True


_said_off: list[bool] = []
"""Non-empty once the preload has said it is off for this Warp release."""


def _load_workers() -> int:
    """Threads for parallel module loads: one per core this process may use, at most 16."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(cores, 16))


PRELOAD_MODULES = (
    "newton._src.geometry.bvh", "newton._src.solvers.mujoco.kernels", "newton._src.sim.articulation",
    "mujoco_warp._src.constraint", "mujoco_warp._src.derivative", "mujoco_warp._src.forward", "mujoco_warp._src.passive",
    "mujoco_warp._src.set_const", "mujoco_warp._src.smooth", "mujoco_warp._src.solver", "mujoco_warp._src.support",
    "racon_warp.retrieval.clip_kernels", "racon_warp.retrieval.kernels", "racon_warp.task.kernels", "racon_warp.sim.kernels",
)  # fmt: skip
"""The Warp modules of module-level kernels that building and stepping a :class:`RaconEnv` on the
mujoco-warp solver loads (``tests/world/test_warp_setup.py`` keeps the list exact on CPU), the
environment's included, which a world alone does not launch. The other modules a world loads
are per-model kernels that exist only once their factories have run (:func:`preload_world_modules`)."""

_preloaded: set[str] = set()


def preload_world_modules(
    device, dry_build: Callable[[], None], modules: tuple[str, ...] = PRELOAD_MODULES
) -> tuple[int, float]:
    """Compile (or read from Warp's kernel cache), in parallel, every kernel module that
    building and stepping a world on ``device`` loads, before it is built; returns (modules
    loaded, seconds). Once per device and process.

    First use would compile them one after another as the build and the first step reach them.
    Two kinds: ``modules`` (:data:`PRELOAD_MODULES`: module-level kernels, the environment's
    included), and the per-model kernels that MuJoCo-Warp and Newton create in factory
    functions which only the build (MuJoCo-Warp's model conversion, e.g. its tile Cholesky
    factorisation of the mass matrix) and the first step (the solver's) call, so they cannot be
    named beforehand. For those, ``dry_build`` builds and steps a throwaway world with every
    launch recorded instead of performed (:func:`_launches_recorded`): that runs the factories,
    and the recorded modules are the ones the real world will load (a per-model kernel is keyed
    by the model's sizes, which a throwaway world of two characters shares with a larger one,
    except where a size counts the worlds: :func:`preload_step_modules` catches those before the
    real first step). All go to one pool, so the largest compile beside the others.

    The modules compile in threads of this process, one per core (at most 16), which Warp's code
    generation, Python under the GIL, lets overlap only partly (docs/benchmarks.md, "Cold
    start"). ``RACON_PRELOAD=0`` turns the preload off, and so does a Warp release other than
    the one the launch recording was written for (:func:`recording_supported`). A failure only
    warns: the modules then load at first use."""
    import warp as wp

    device = wp.get_device(device)
    key = str(device)
    if key in _preloaded or not _preload_on():
        return 0, 0.0
    _preloaded.add(key)
    t0 = time.perf_counter()
    try:
        listed = _world_modules(device, dry_build, modules)
        _load_in_parallel(listed.values())
    except Exception as e:  # noqa: BLE001 (a speed-up only: first use loads, and reports, what is needed)
        log.warning("preloading Warp modules failed (%s: %s); they load at first use", type(e).__name__, str(e)[:300])
        return 0, time.perf_counter() - t0
    return len(listed), time.perf_counter() - t0


def _world_modules(device, dry_build: Callable[[], None], modules: tuple[str, ...]) -> dict:
    """``{(module name, device name, block_dim): (module, device, block_dim)}`` of ``modules``
    and of what ``dry_build`` launches (recorded, not run; if it fails, a warning and the list
    alone)."""
    import warp as wp
    from warp._src import context

    block_dim = context._resolve_launch_block_dim(device, None)  # what a plain launch uses
    listed = {}
    for name in modules:
        importlib.import_module(name)
        listed[(name, str(device), block_dim)] = (wp.get_module(name), device, block_dim)
    try:
        # the throwaway world's warnings (e.g. a solver capacity raised for its unrun,
        # zero-filled state) concern a world nobody uses
        with warnings.catch_warnings(), _launches_recorded() as launched:
            warnings.simplefilter("ignore")
            dry_build()
        listed.update(launched)
    except Exception as e:  # noqa: BLE001 (the list above still loads; the rest at first use)
        log.warning(
            "naming the world's per-model Warp modules failed (%s: %s); they load at first use",
            type(e).__name__,
            str(e)[:300],
        )
    return listed


def _load_in_parallel(modules) -> None:
    """Load ``(module, device, block_dim)`` triples, one thread per core (at most 16)."""
    with ThreadPoolExecutor(max_workers=_load_workers()) as pool:
        for done in [pool.submit(module.load, device, block_dim) for module, device, block_dim in modules]:
            done.result()


@contextlib.contextmanager
def _launches_recorded():
    """Within the block, a Warp kernel launch records ``(module, device, block_dim)`` in the
    yielded dict's values (keyed by the same with the device's name) instead of loading and
    running its kernel (a launch of no threads, which loads nothing, records nothing), a
    conditional graph node (``wp.capture_while`` / ``wp.capture_if``) runs its body once, since
    no kernel computes its condition, and ``wp.empty`` allocates zeros. Every other Warp
    operation (copies, fills, allocations) still runs."""
    import warp as wp
    from warp._src import context

    launched: dict = {}

    def record(kernel, dim, inputs=(), outputs=(), adj_inputs=(), adj_outputs=(), device=None, stream=None, adjoint=False,
               record_tape=True, record_cmd=False, max_blocks=0, block_dim=None):  # fmt: skip
        # what wp.launch resolves before it loads the kernel's module (warp/_src/context.py);
        # a launch of no threads (e.g. over a model's zero equality constraints) loads nothing
        if context._normalize_launch_dim(dim)[1] == 0:
            return
        device = stream.device if stream is not None else wp.get_device(device)
        if kernel.is_generic:
            kernel = kernel._add_normalized_overload(kernel.infer_argument_types([*inputs, *outputs]))
        block_dim = context._resolve_launch_block_dim(device, block_dim)
        launched[(kernel.module.name, str(device), block_dim)] = (kernel.module, device, block_dim)

    def run_while_once(condition, while_body, stream=None, **kwargs):
        if callable(while_body):
            while_body(**kwargs)

    def run_if_both(condition, on_true=None, on_false=None, stream=None, **kwargs):
        for body in (on_true, on_false):
            if callable(body):
                body(**kwargs)

    # wp.launch for the callers, context.launch for wp.launch_tiled, which calls it by its global name
    # no kernel writes what wp.empty allocates: zeros, so that host code reading it back (a
    # solver sizing its buffers from a state no kernel set) sees no garbage
    patches = [(wp, "launch", record), (context, "launch", record), (wp, "capture_while", run_while_once), (wp, "capture_if", run_if_both),
               (wp, "empty", wp.zeros)]  # fmt: skip
    saved = [(owner, name, getattr(owner, name)) for owner, name, _ in patches]
    for owner, name, fn in patches:
        setattr(owner, name, fn)
    try:
        yield launched
    finally:
        for owner, name, fn in saved:
            setattr(owner, name, fn)


def preload_step_modules(step: Callable[[], None]) -> tuple[int, float]:
    """Compile, in parallel, the kernel modules that ``step`` would load one after another on
    first use; returns (modules loaded, seconds).

    MuJoCo-Warp creates most of its kernels (per-model closures, e.g. the solver's tile Cholesky
    factorisations) in factory functions that its first step calls: about half a cold start's
    compilation on the GPU (docs/benchmarks.md, "Cold start"). Since
    :func:`preload_world_modules` names them with a throwaway world, this catches only those
    whose sizes count the worlds, and otherwise finds every module loaded. Here ``step`` runs
    once with every launch recorded instead of performed (:func:`_launches_recorded`), which
    creates those kernels, and the recorded modules are then loaded by one thread per core (at
    most 16). The dry run writes no kernel result; its
    copies and fills may move buffers, so call it where the next step's input is set anew (the
    world's build, before its warm-up step). It is off where :func:`preload_world_modules` is.
    A failure only warns: the modules then load at first use, as without it."""
    if not _preload_on():
        return 0, 0.0
    t0 = time.perf_counter()
    try:
        with _launches_recorded() as launched:
            step()
        _load_in_parallel(launched.values())
    except Exception as e:  # noqa: BLE001 (a speed-up only, like preload_world_modules)
        log.warning(
            "preloading the step's Warp modules failed (%s: %s); they load at first use", type(e).__name__, str(e)[:300]
        )
        return 0, time.perf_counter() - t0
    return len(launched), time.perf_counter() - t0
