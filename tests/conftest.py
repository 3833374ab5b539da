"""Shared fixtures. Motion data is the repository's own: the default motion set in
``racon_warp/assets/motions`` and the example plug-in in ``examples/``, so the suite needs nothing beside
the checkout. Only the CUDA variants skip on a machine without a GPU."""

from __future__ import annotations

import logging
import os
import signal
from pathlib import Path

import pytest

from racon_warp.warp_setup import init_warp

init_warp()  # before anything initialises Warp: no CUDA-driver warning on a CPU-only machine
import warp as wp  # noqa: E402

from racon_warp.motion.registry import DEFAULT_MOTIONS  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
REPO_MOTIONS = (DEFAULT_MOTIONS, ROOT / "examples")
EXTRA_MOTIONS = Path(os.environ.get("RACON_TEST_MOTIONS", ROOT.parent / "shared" / "data" / "motions"))
"""Third-party files of formats the repository holds none of (AMP .npy, CMU BVH), used when
present (``$RACON_TEST_MOTIONS``, by default ``shared/data/motions`` beside the checkout)."""

CUDA = pytest.mark.skipif(not wp.is_cuda_available(), reason="no CUDA device")
DEVICES = [pytest.param("cpu"), pytest.param("cuda:0", marks=CUDA)]


@pytest.fixture
def fresh_log_handlers():
    """main() adds a stderr handler per call; drop them so captured streams don't leak (modules
    that call main() many times use it: ``pytestmark = [pytest.mark.usefixtures("fresh_log_handlers")]``)."""
    logger = logging.getLogger("racon_warp")
    before = list(logger.handlers)
    yield
    logger.handlers[:] = before


def _default_sigterm(signum, frame):
    raise AssertionError("SIGTERM reached the default handler (it would have killed the process)")


@pytest.fixture
def signals_as_at_a_terminal():
    """SIGINT raising KeyboardInterrupt, as in a process started at a terminal, whatever the suite
    was started with (a job started with '&' from a script has SIGINT ignored, and so would the
    code under test); SIGTERM failing the test where it would have killed the process. Both are
    put back afterwards."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, _default_sigterm)
    yield {signal.SIGINT: signal.default_int_handler, signal.SIGTERM: _default_sigterm}
    for s, handler in saved.items():
        signal.signal(s, handler)


def motion_file(rel: str) -> Path:
    """A file of the repository's motion data by its original DeepMimic path
    (``"deepmimic/humanoid3d_walk.txt"``); the repository stores it gzip-compressed."""
    name = Path(rel).name + ".gz"
    hits = [p for root in REPO_MOTIONS for p in root.rglob(name)]
    if len(hits) != 1:
        raise LookupError(f"{name}: expected one file in the repository's motion data, found {len(hits)}")
    return hits[0]


def extra_motion_file(rel: str) -> Path | None:
    """A third-party file under :data:`EXTRA_MOTIONS`, or None when it is absent."""
    path = EXTRA_MOTIONS / rel
    return path if path.is_file() else None


def tree_leaves(tree):
    """Every leaf of nested dicts (their values), lists and tuples, depth first: what a checkpoint
    or a pickled AMP file holds below its containers."""
    if isinstance(tree, dict):
        for v in tree.values():
            yield from tree_leaves(v)
    elif isinstance(tree, list | tuple):
        for v in tree:
            yield from tree_leaves(v)
    else:
        yield tree


def trainer_of(config, env, out_dir=None, **kwargs):
    """A :class:`~racon_warp.learning.trainer.Trainer` of ``config`` on ``env``, its learners built
    as ``racon train`` builds them (:func:`~racon_warp.learning.learners.build_learners`) on the
    environment's device, from torch's global generator as it stands."""
    from racon_warp.learning.learners import build_learners
    from racon_warp.learning.trainer import Trainer

    kwargs.setdefault("device", str(env.torch_device))
    speed = kwargs.get("speed")
    learners = build_learners(config, env, kwargs["device"], sync_free=speed is None or speed.sync_free)
    return Trainer(learners, env, out_dir, **kwargs)


def resume_from(trainer, path) -> None:
    """Continue ``trainer`` from the checkpoint ``path`` (a file or a run folder), as ``racon
    train --resume`` does: opened once, of the trainer's configuration."""
    from racon_warp.learning.policy import open_checkpoint

    opened = open_checkpoint(path, expect_config=trainer.config.name)
    trainer.checkpoints.load_state(opened.checkpoint, where=str(opened.path))


def init_from(trainer, path) -> list[str]:
    """Start ``trainer`` from another run's networks in ``path``, as ``racon train --init-from`` does."""
    from racon_warp.learning.policy import open_checkpoint

    opened = open_checkpoint(path)
    return trainer.checkpoints.init_from(opened.checkpoint, str(opened.path))
