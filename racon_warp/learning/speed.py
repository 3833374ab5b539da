"""How the three learners' updates run on a device, without changing what they compute.

:class:`SpeedConfig` holds the switches: host-sync-free PPO updates (:class:`~.ppo.SyncFreePPO`),
fused Adam kernels and TF32 matmuls during the updates. On CPU only the first has an effect and
training is bit-identical to rsl-rl's PPO; on CUDA fused Adam and TF32 change results by
rounding only (TF32 rounds matmul inputs to a 10-bit mantissa and accumulates in FP32).

bf16 autocast is not offered: PPO's ratio exp(log pi - log pi_old) sums 28 per-action log
densities of about -1 each, and bf16's 8-bit mantissa puts an error of ~0.1 on that sum, i.e.
~10 % on the ratio, half of the 0.2 clip range; the adaptive step size compares a KL of ~0.01
computed from the same densities. The discriminator's gradient penalty differentiates twice
through the network, where bf16 gradients lose most of their digits.

:class:`HostSyncCounter` counts the device-to-host reads that Python code makes (``.item()``,
``float(t)``, ``if t:``, ``.tolist()``, ``.nonzero()``, boolean-mask indexing): on CPU, where no
device exists to synchronise with, it is how tests bound the syncs an update would make on CUDA.
"""

from __future__ import annotations

import contextlib
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
from rsl_rl.modules import EmpiricalNormalization

_TORCH_DIR = str(Path(torch.__file__).parent)


@dataclass(frozen=True, kw_only=True)
class SpeedConfig:
    sync_free: bool = True
    """PPO updates keep the adaptive step size and the loss sums on the device and read them back
    once per update (rsl-rl's PPO reads four values back after every mini-batch)."""
    fused_adam: bool = True
    """Fused Adam kernels (one launch per step for all parameters) on CUDA; CPU keeps torch's
    default implementation, so CPU training stays bit-identical to the baseline."""
    tf32: bool = True
    """TF32 tensor-core matmuls inside the updates on CUDA (the rollouts stay FP32)."""
    graph_discriminator: bool = True
    """On CUDA in a single process, each discriminator optimiser step (normaliser update, losses
    with the gradient penalty's double backward, Adam) replays as one CUDA graph: the step is ~150
    small kernels whose launches, not their arithmetic, bound it. Same kernels, same order."""
    graph_ppo: bool = True
    """On CUDA in a single process, with ``sync_free``, each PPO mini-batch step (forward,
    backward, gradient clipping, the adaptive step size, Adam) replays as one CUDA graph; the
    mini-batch is gathered outside it and copied into the graph's input buffers."""

    @classmethod
    def baseline(cls) -> SpeedConfig:
        """Everything off: rsl-rl's PPO and torch's default Adam and matmul precision."""
        return cls(sync_free=False, fused_adam=False, tf32=False, graph_discriminator=False, graph_ppo=False)


def make_adam(
    params,
    lr: float | torch.Tensor,
    device: str | torch.device,
    speed: SpeedConfig,
    capturable: bool = False,
) -> torch.optim.Adam:
    """Adam over ``params`` as the speed switches ask for on ``device``.

    ``lr`` may be a 0-d tensor on ``device`` (the sync-free PPO's step size, changed in place on
    the device); on CUDA such a step size needs the fused or the capturable implementation, since
    torch's other ones read it back to the host every step. ``capturable`` (CUDA only) keeps the
    step counts on the device, as a step captured in a CUDA graph needs.
    """
    cuda = torch.device(device).type == "cuda"
    fused = cuda and speed.fused_adam
    capturable = cuda and (capturable or (not fused and isinstance(lr, torch.Tensor)))
    return torch.optim.Adam(params, lr=lr, fused=fused or None, capturable=capturable)


@contextlib.contextmanager
def update_precision(device: str | torch.device, speed: SpeedConfig):
    """TF32 matmuls inside the block on CUDA when ``speed.tf32`` (restored on exit, so the
    rollouts and any caller's code keep their precision)."""
    if not (speed.tf32 and torch.device(device).type == "cuda"):
        yield
        return
    # the legacy setter, as retrieval/knn.py uses it: torch refuses to mix it with the new
    # per-backend fp32_precision flags
    previous = torch.get_float32_matmul_precision()
    torch.set_float32_matmul_precision("high")
    try:
        yield
    finally:
        torch.set_float32_matmul_precision(previous)


def set_step_size(group: dict, lr: float) -> None:
    """Write an optimiser parameter group's step size where the optimiser reads it: into a tensor
    step size in place (a sync-free or captured step reads it from device memory), else as a float."""
    if isinstance(group["lr"], torch.Tensor):
        group["lr"].fill_(lr)
    else:
        group["lr"] = lr


def load_optimizer_state(optimizer: torch.optim.Optimizer, state: dict) -> None:
    """``optimizer.load_state_dict(state)`` that keeps the optimiser's own implementation flags
    (``fused``, ``foreach``, ``capturable``) and tensor step sizes: a checkpoint written by a
    differently configured run loads into this one and the updates go on as configured."""
    keep = [
        {
            k: g[k]
            for k in ("fused", "foreach", "capturable", "lr")
            if k in g and (k != "lr" or isinstance(g[k], torch.Tensor))
        }
        for g in optimizer.param_groups
    ]
    optimizer.load_state_dict(state)
    for group, own in zip(optimizer.param_groups, keep):
        saved_lr = float(group["lr"])
        group.update(own)
        set_step_size(group, saved_lr)
        if group.get("fused") or group.get("capturable"):
            # torch placed the step counts by the *saved* flags: a checkpoint of a CPU or default
            # optimiser leaves them on the host, where the fused and captured kernels cannot
            # read (a captured step would count once, at capture, and never again)
            for p in group["params"]:
                st = optimizer.state.get(p, {})
                if isinstance(st.get("step"), torch.Tensor):
                    st["step"] = st["step"].to(device=p.device, dtype=torch.float32)


def float_learning_rates(optimizer_state: dict) -> dict:
    """An optimiser state dict whose tensor step sizes are written as floats (portable)."""
    groups = [{**g, "lr": float(g["lr"])} for g in optimizer_state["param_groups"]]
    return {**optimizer_state, "param_groups": groups}


class DeviceCountNormalization(EmpiricalNormalization):
    """rsl-rl's :class:`EmpiricalNormalization` whose :meth:`update` makes no host-to-device copy
    (rsl-rl builds the batch count with ``torch.tensor(n, device=...)``, a synchronising copy on
    CUDA, once per discriminator step and once per PPO update and network) and writes the std
    into its buffer instead of assigning a new tensor (a captured step that read the old one
    would never see it). Same buffers, same arithmetic: bit-identical statistics (test). The
    discriminator's normaliser and :class:`~.ppo.SyncFreePPO`'s actor and critic normalisers."""

    @classmethod
    def like(cls, other: EmpiricalNormalization) -> DeviceCountNormalization:
        """One with ``other``'s settings and statistics (its buffers copied, on its device)."""
        new = cls(other._mean.shape[1:], eps=other.eps, until=other.until).to(other._mean.device)
        new.load_state_dict(other.state_dict())
        new.train(other.training)
        return new

    @torch.jit.unused
    def update(self, x: torch.Tensor) -> None:
        if not self.training or (self.until is not None and self.count >= self.until):
            return
        if torch.distributed.is_initialized():
            std = self._std
            super().update(x)  # the all-reduced statistics need the count tensor anyway
            std.copy_(self._std)
            self._std = std
            return
        count_x = torch.full((), x.shape[0], dtype=self.count.dtype, device=self.count.device)
        var_x = torch.var(x, dim=0, unbiased=False, keepdim=True)
        mean_x = torch.mean(x, dim=0, keepdim=True)
        self.count += count_x
        rate = count_x / self.count
        delta_mean = mean_x - self._mean
        self._mean += rate * delta_mean
        self._var += rate * (var_x - self._var + delta_mean * (mean_x - self._mean))
        torch.sqrt(self._var, out=self._std)


class HostSyncCounter:
    """Context manager that counts host reads of tensor values made from Python.

    Counts ``Tensor.item``, ``__bool__``, ``__float__``, ``__int__``, ``tolist``, ``nonzero``,
    ``cpu``, ``numpy`` and indexing with a boolean tensor (each would synchronise a CUDA device)
    made by code outside the ``torch`` package, i.e. ours and rsl-rl's: torch's own reads here
    are of host-side values (the non-fused optimisers' step counters live on the host on CUDA
    too). ``count`` after the block, ``by_name`` per operation. Not thread-safe; for tests and
    benchmarks only.
    """

    NAMES = ("item", "__bool__", "__float__", "__int__", "tolist", "nonzero", "cpu", "numpy")

    def __init__(self):
        self.by_name: dict[str, int] = {}
        self._saved: dict[str, object] = {}

    @property
    def count(self) -> int:
        return sum(self.by_name.values())

    def _record(self, name: str) -> None:
        if not sys._getframe(2).f_code.co_filename.startswith(_TORCH_DIR):
            self.by_name[name] = self.by_name.get(name, 0) + 1

    def _wrap(self, name: str, fn):
        def counted(*args, **kwargs):
            self._record(name)
            return fn(*args, **kwargs)

        return counted

    def __enter__(self) -> HostSyncCounter:
        for name in self.NAMES:
            self._saved[name] = getattr(torch.Tensor, name)
            setattr(torch.Tensor, name, self._wrap(name, self._saved[name]))
        getitem = self._saved["__getitem__"] = torch.Tensor.__getitem__

        def indexed(t, index):
            parts = index if isinstance(index, tuple) else (index,)
            if any(isinstance(p, torch.Tensor) and p.dtype == torch.bool for p in parts):
                self._record("bool_index")
            return getitem(t, index)

        torch.Tensor.__getitem__ = indexed
        return self

    def __exit__(self, *exc) -> None:
        for name, fn in self._saved.items():
            setattr(torch.Tensor, name, fn)
        self._saved.clear()


CUDA_SYNC_WARNING = "called a synchronizing CUDA operation"
"""The text of the warning torch's sync checker gives per sync. (Enabling the checker warns once
per process too, that it "does not yet detect all synchronizing operations": not a sync.)"""


@contextlib.contextmanager
def count_syncs(device: torch.device):
    """Yields a dict whose "count" is the host syncs made in the block: on CUDA those torch's sync
    checker reports ("sites" lists their ``file:line``), on CPU :class:`HostSyncCounter`'s."""
    out = {"count": 0, "sites": []}
    if torch.device(device).type == "cuda":
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            torch.cuda.set_sync_debug_mode("warn")
            try:
                yield out
            finally:
                torch.cuda.set_sync_debug_mode("default")
        out["sites"] = [f"{w.filename}:{w.lineno}" for w in caught if CUDA_SYNC_WARNING in str(w.message)]
        out["count"] = len(out["sites"])
    else:
        with HostSyncCounter() as counter:
            yield out
        out["count"] = counter.count
