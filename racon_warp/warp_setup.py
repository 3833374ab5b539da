"""Warp start-up for the command line and the tests: quiet, without the CUDA-driver warning on a
machine that has no NVIDIA driver, and with the kernel modules every simulation needs compiled
in parallel (:func:`preload_world_modules` before the world is built, :func:`preload_step_modules`
before its first step).

Warp's native library looks for the driver when Warp initialises (``dlopen("libcuda.so")``, then
``libcuda.so.1``; ``nvcuda.dll`` on Windows) and, failing that, prints ``Warp CUDA warning:
Could not find or load the NVIDIA CUDA driver`` to the process's stderr; no Warp setting turns
it off. :func:`init_warp` makes the same check first and, only when it fails, initialises Warp
with stderr captured and passes on every line except that warning.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import importlib
import logging
import os
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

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


def _load_workers() -> int:
    """Threads for parallel module loads: one per core this process may use, at most 16."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(cores, 16))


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
    "racon_warp.retrieval.clip_kernels", "racon_warp.retrieval.kernels", "racon_warp.task.kernels", "racon_warp.sim.kernels",
)  # fmt: skip
"""The Warp modules of module-level kernels that building and stepping a :class:`RaconEnv` on the
mujoco-warp solver loads (``tests/world/test_warp_setup.py`` keeps the list exact on CPU), the
environment's included, which a world alone does not launch. The other modules a world loads
are per-model kernels that exist only once their factories have run (:func:`preload_world_modules`)."""

_preloaded: set[str] = set()


def preload_world_modules(device, dry_build: Callable[[], None], modules: tuple[str, ...] = PRELOAD_MODULES) -> tuple[int, float]:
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

    How (``RACON_PRELOAD``): ``1`` or ``threads`` (the default) compiles in threads of this
    process, one per core (at most 16), which Warp's code generation, Python under the GIL, lets
    overlap only partly (docs/benchmarks.md, "Cold start"); ``processes`` compiles the modules missing from
    Warp's kernel cache in worker processes (:func:`_compile_in_processes`, one per core, at
    most 16; ``dry_build`` must pickle), then loads them all from the cache in threads of this
    process (meant to become the default where it is faster than threads: docs/benchmarks.md);
    ``0`` turns the preload off. A failure only warns: the modules then load at first
    use."""
    import warp as wp

    device = wp.get_device(device)
    key = str(device)
    mode = os.environ.get("RACON_PRELOAD", "1")
    if mode not in ("0", "1", "threads", "processes"):
        log.warning("RACON_PRELOAD=%s: expected 0, 1, threads or processes; using 1 (threads)", mode)
        mode = "1"
    if key in _preloaded or mode == "0":
        return 0, 0.0
    _preloaded.add(key)
    t0 = time.perf_counter()
    try:
        listed = _world_modules(device, dry_build, modules)
        missing = [name for name, entry in listed.items() if not _cached(*entry)] if mode == "processes" else []
        if len(missing) > 1:  # one module compiles as fast here
            try:
                _compile_in_processes(device, dry_build, modules, listed, missing)
            except Exception as e:  # noqa: BLE001 (the threads below compile what is missing)
                log.warning("compiling Warp modules in worker processes failed (%s: %s); compiling them here", type(e).__name__, str(e)[:300])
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
        log.warning("naming the world's per-model Warp modules failed (%s: %s); they load at first use", type(e).__name__, str(e)[:300])
    return listed


def _cached(module, device, block_dim: int) -> bool:
    """Whether Warp's kernel cache holds ``module`` built for ``device`` and ``block_dim``
    (where Warp's private naming cannot be read: False, i.e. worth compiling)."""
    import warp as wp

    try:
        folder = os.path.join(wp.config.kernel_cache_dir, module.get_module_identifier(block_dim))
        return os.path.exists(os.path.join(folder, module._get_compile_output_name(device, block_dim=block_dim)))
    except Exception:  # noqa: BLE001
        return False


WORKER_TIMEOUT_S = 900.0
"""How long :func:`_compile_in_processes` waits for its workers before it stops them (many
times a cold preload of every module: docs/benchmarks.md, "Cold start")."""
_WORKER_MEMORY = 2 << 30  # bytes a worker may take (torch, Newton and a CUDA context imported)
_UNSHARED_CONFIG = {"kernel_cache_dir", "log_level", "quiet", "verbose", "verbose_warnings", "version"}


def _shared_config() -> dict:
    """This process's ``wp.config`` settings that a worker must share, since they enter the
    modules' hashes or code (``enable_backward``, ``mode``, ``lineinfo``, ...): every plain
    value but the cache folder, the logging and the version."""
    import warp as wp

    return {
        name: value for name, value in vars(wp.config).items()
        if not name.startswith("_") and name not in _UNSHARED_CONFIG and (value is None or isinstance(value, (bool, int, float, str)))
    }  # fmt: skip


def _compile_in_processes(device, dry_build: Callable[[], None], modules: tuple[str, ...], listed: dict, keys: list, workers: int | None = None) -> None:
    """Fill Warp's kernel cache with the modules of ``keys`` (keys of ``listed``, which
    :func:`_world_modules` made), compiled by ``workers`` worker processes (default one per
    core, at most 16, at most one per module and per 2 GiB of free memory), which share no GIL.
    Each worker takes this process's Warp settings, imports, lists the modules as this process
    did (the same ``dry_build`` names the same per-model kernels: their hashes depend on their
    code and sizes only) and takes the next key no worker has claimed yet (a claim is a file
    created exclusively), until none is left, so that the long ones spread by themselves; a key
    whose module hashes otherwise there is left to this process. Writing the cache is safe
    across processes: Warp builds in a folder of its own per process and renames it into place.

    The workers are fresh interpreters (``python -P -c``, so that the working directory cannot
    shadow the installed package), not ``multiprocessing`` children: those re-import the
    caller's ``__main__``, which in a script without a ``__main__`` guard would build a world of
    its own in every worker. Their output goes to this process's stderr, never its stdout
    (``--json``). Raises ValueError for a ``dry_build`` defined in ``__main__`` (a worker cannot
    import it); stops workers still running after :data:`WORKER_TIMEOUT_S`."""
    import pickle
    import shutil
    import subprocess

    import warp as wp

    func = dry_build.func if isinstance(dry_build, functools.partial) else dry_build
    if getattr(func, "__module__", None) == "__main__":
        raise ValueError("the dry build is defined in __main__, which a worker process cannot import")
    header = pickle.dumps((wp.config.kernel_cache_dir, _shared_config()))
    todo = [(key, listed[key][0].get_module_identifier(listed[key][2])) for key in keys]
    job = pickle.dumps((str(device), dry_build, modules, todo))  # raises for what cannot pickle (a lambda)
    free = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES") if hasattr(os, "sysconf") else _WORKER_MEMORY
    workers = max(1, min(workers or _load_workers(), len(keys), free // _WORKER_MEMORY))
    claims = tempfile.mkdtemp(prefix="racon_claims_")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p), "RACON_CLAIMS": claims}
    command = [sys.executable, "-P", "-c", "import racon_warp.warp_setup as s; s._compile_share()"]
    procs, failed = [], []
    try:
        for _ in range(workers):
            proc = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=sys.__stderr__.fileno() if sys.__stderr__ else subprocess.DEVNULL, env=env)
            procs.append(proc)
            try:
                proc.stdin.write(header + job)
                proc.stdin.close()
            except BrokenPipeError:  # it died at its start: wait() tells how
                pass
        deadline = time.monotonic() + WORKER_TIMEOUT_S
        for proc in procs:
            try:
                code = proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                code = "timed out"
            if code != 0:
                failed.append(code)
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        shutil.rmtree(claims, ignore_errors=True)
    if failed:
        log.warning("%d of %d kernel-compiling processes failed (%s); this process compiles what they left", len(failed), workers, failed)
        return
    left = [key for key in keys if not _cached(*listed[key])]
    if left:
        log.warning("%d of the %d modules given to the kernel-compiling processes are not in the cache; this process compiles them", len(left), len(keys))


def _compile_share() -> None:
    """A worker of :func:`_compile_in_processes` (its settings, then its job, pickled on
    stdin): compile modules until every one is claimed."""
    import pickle

    import warp as wp

    cache_dir, config = pickle.load(sys.stdin.buffer)
    # set before the job unpickles, which may initialise Warp; Warp appends its version to a
    # cache folder set before it initialises
    if os.path.basename(cache_dir) == wp.config.version:
        wp.config.kernel_cache_dir = os.path.dirname(cache_dir)
    init_warp(verbose=bool(os.environ.get("RACON_DEBUG")))  # as racon's own: each load logged
    for name, value in config.items():
        setattr(wp.config, name, value)
    if os.path.realpath(wp.config.kernel_cache_dir) != os.path.realpath(cache_dir):
        raise SystemExit(f"racon: a kernel-compiling worker found the cache {wp.config.kernel_cache_dir}, not {cache_dir}")
    device, dry_build, modules, todo = pickle.load(sys.stdin.buffer)
    claims = os.environ["RACON_CLAIMS"]
    listed = _world_modules(wp.get_device(device), dry_build, modules)
    for i, (key, identifier) in enumerate(todo):
        entry = listed.get(key)
        if entry is None or entry[0].get_module_identifier(entry[2]) != identifier:
            continue  # not this variant here: the caller compiles it itself
        try:
            os.close(os.open(os.path.join(claims, str(i)), os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            continue  # another worker has it
        module, dev, block_dim = entry
        module.load(dev, block_dim)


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
    world's build, before its warm-up step). ``RACON_PRELOAD=0`` turns it off. A failure only
    warns: the modules then load at first use, as without it."""
    if os.environ.get("RACON_PRELOAD", "1") == "0":
        return 0, 0.0
    t0 = time.perf_counter()
    try:
        with _launches_recorded() as launched:
            step()
        _load_in_parallel(launched.values())
    except Exception as e:  # noqa: BLE001 (a speed-up only, like preload_world_modules)
        log.warning("preloading the step's Warp modules failed (%s: %s); they load at first use", type(e).__name__, str(e)[:300])
        return 0, time.perf_counter() - t0
    return len(launched), time.perf_counter() - t0
