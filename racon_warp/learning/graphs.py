"""One optimiser step of a learner recorded as a CUDA graph and replayed.

A learner's optimiser step (forward, backward, gradient clipping, Adam) is a few hundred small
kernels; at the batch sizes of our updates the host issuing them, not the GPU running them,
bounds the step. Replayed as one CUDA graph, the same kernels run in the same order from one
launch. The discriminator's steps (:mod:`.discriminator`) and the PPO mini-batch steps
(:mod:`.ppo`) use :class:`CapturedStep`.

A captured graph keeps reading and writing the memory it saw at capture, so:

- the step reads its batch from static input buffers that the caller fills before each call;
- everything else it reads (parameters, optimiser state, step sizes, normaliser buffers) must be
  updated in place between calls; ``inputs_now`` lists those tensors, and the values a capture
  bakes in (Adam's hyperparameters, train mode, matmul precision), so that :meth:`CapturedStep.check`
  can drop a graph whose inputs changed (a resume or a rollback loads new optimiser state);
- random draws inside the step use torch's default CUDA generator, which torch's graph support
  advances on each replay as an eager step would.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Generic, TypeVar

import torch

log = logging.getLogger(__name__)

Outputs = TypeVar("Outputs")


class CapturedStep(Generic[Outputs]):
    """``step()`` (a closure over static input buffers; returns device tensors) run eagerly for
    the first :attr:`WARMUP_STEPS` calls, captured on the next and replayed after that.

    Every call is a real step: the warm-up steps (which torch asks for before a capture: lazy
    initialisation, cuBLAS workspaces, the optimiser's state) run eagerly, and the call that
    captures replays the graph once (a capture records kernels without running them). If the
    capture fails, the step runs eagerly from then on, with a warning. Warm-up and capture run on
    a side stream of ``device`` (torch's shared capture stream belongs to whichever device is
    current: on another card the graph would be empty and every replay a no-op). A replay
    returns the tensors the capture returned, overwritten in place.

    ``inputs_now()`` lists what a capture bakes in: tensors, compared by identity (and held, so
    that no other tensor can take a freed one's address), and plain values, compared with ``==``.
    """

    WARMUP_STEPS = 3

    def __init__(
        self, device: torch.device, step: Callable[[], Outputs], inputs_now: Callable[[], list], name: str = "a step"
    ):
        self.device = torch.device(device)
        self._step = step
        self._inputs_now = inputs_now
        self.name = name
        """What the step is, for the warning if its capture fails."""
        self.graph: torch.cuda.CUDAGraph | None = None
        self.failed = False
        """A capture failed: every call runs the step eagerly."""
        self.warm_steps = 0
        self._side: torch.cuda.Stream | None = None
        self._outputs: Outputs | None = None
        self._inputs: list = []
        self.drops: list[str] = []
        """Why each captured graph was dropped (the first input that changed), oldest first."""

    def _change(self, now: list) -> str | None:
        """The first input of ``now`` that differs from the captured one, described; None if none."""
        if len(now) != len(self._inputs):
            return f"{len(self._inputs)} inputs at capture, {len(now)} now"
        for k, (a, b) in enumerate(zip(now, self._inputs)):
            if type(a) is not type(b):
                return f"input {k}: {type(b).__name__} at capture, {type(a).__name__} now"
            if isinstance(a, torch.Tensor):
                if a is not b:
                    return f"input {k}: another tensor ({tuple(b.shape)} at capture, {tuple(a.shape)} now)"
            elif a != b:
                return f"input {k}: {b!r} at capture, {a!r} now"
        return None

    def check(self) -> None:
        """Drop a captured graph whose inputs changed: the next calls warm up and capture again
        (once per update, not per step: listing the inputs costs host time). Each drop is logged
        and kept in :attr:`drops` with the input that changed."""
        if self.graph is None:
            return
        change = self._change(self._inputs_now())
        if change is not None:
            log.info("captured graph of %s dropped, it is captured again: %s", self.name, change)
            self.drops.append(change)
            self.reset()

    def reset(self) -> None:
        self.graph, self._outputs, self._inputs, self.warm_steps = None, None, [], 0

    def __call__(self) -> Outputs:
        if self.graph is not None:
            self.graph.replay()
            return self._outputs
        if self.failed:
            return self._step()
        current = torch.cuda.current_stream(self.device)
        if self._side is None:
            # one side stream for every warm-up and capture: autograd keeps each parameter's
            # gradient accumulator on the stream of its first backward, and a later backward on
            # another stream warns of (and syncs for) the mismatch
            self._side = torch.cuda.Stream(device=self.device)
        side = self._side
        side.wait_stream(current)
        if self.warm_steps < self.WARMUP_STEPS:
            self.warm_steps += 1
            with torch.cuda.device(self.device), torch.cuda.stream(side):
                outputs = self._step()
            current.wait_stream(side)
            return outputs
        graph = torch.cuda.CUDAGraph()
        try:
            # thread-local: CUDA work of another thread (none of ours) cannot invalidate it
            with (
                torch.cuda.device(self.device),
                torch.cuda.graph(graph, stream=side, capture_error_mode="thread_local"),
            ):
                outputs = self._step()
        except RuntimeError as e:
            # something in the step cannot be captured (a host read, say): nothing recorded ran,
            # so the step runs eagerly, now and from here on
            log.warning(
                "CUDA graph capture of %s failed, running it eagerly: %s", self.name, str(e).splitlines()[0][:300]
            )
            self.failed = True
            current.wait_stream(side)
            return self._step()
        current.wait_stream(side)
        self.graph, self._outputs, self._inputs = graph, outputs, self._inputs_now()
        # a capture records the step without running it: this call's step is the first replay
        graph.replay()
        return outputs


def optimizer_inputs(optimizer: torch.optim.Optimizer) -> list:
    """What a captured Adam step reads or bakes in: parameters, step sizes, optimiser state, and
    the hyperparameters fixed at capture (for :class:`CapturedStep`'s ``inputs_now``)."""
    inputs = [p for g in optimizer.param_groups for p in g["params"]] + [g["lr"] for g in optimizer.param_groups]
    inputs += [v for state in optimizer.state.values() for v in state.values() if isinstance(v, torch.Tensor)]
    inputs += [
        tuple(
            tuple(g.get(k) for k in ("betas", "eps", "weight_decay", "amsgrad", "maximize"))
            for g in optimizer.param_groups
        )
    ]
    inputs += [torch.get_float32_matmul_precision()]
    return inputs
