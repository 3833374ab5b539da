"""Copies of named Warp arrays in and out, for state dicts that resume exactly, and the checks
that a state read from a file fits before anything is copied: its tensors land in arrays that
kernels index with, so another shape, a float where an index belongs or an index out of range
would read out of bounds."""

from __future__ import annotations

import torch
import warp as wp


def arrays_state(arrays: dict[str, wp.array]) -> dict[str, torch.Tensor]:
    """Torch copies of ``arrays`` (name -> Warp array)."""
    return {k: wp.to_torch(a).clone() for k, a in arrays.items()}


def check_tensors_state(tensors: dict[str, torch.Tensor], state, what: str) -> None:
    """``ValueError`` naming the key ``what.<name>`` unless ``state`` holds, for every name of
    ``tensors``, a tensor of the same shape and dtype (keys beyond them are ignored)."""
    if not isinstance(state, dict):
        raise ValueError(f"key {what!r} must be a dict of tensors, got {type(state).__name__}")
    for k, t in tensors.items():
        v = state.get(k)
        if not isinstance(v, torch.Tensor):
            raise ValueError(f"key '{what}.{k}' is missing or not a tensor")
        if tuple(v.shape) != tuple(t.shape) or v.dtype != t.dtype:
            raise ValueError(
                f"key '{what}.{k}' is {v.dtype} of shape {tuple(v.shape)}; this run's is {t.dtype} of shape {tuple(t.shape)}"
            )


def check_arrays_state(arrays: dict[str, wp.array], state, what: str) -> None:
    """:func:`check_tensors_state` against Warp arrays (name -> array)."""
    check_tensors_state({k: wp.to_torch(a) for k, a in arrays.items()}, state, what)


def first_out_of_range(values: torch.Tensor, lo, hi) -> int | None:
    """Position of the first entry of ``values`` (N,) outside [lo, hi), or None; ``lo`` and ``hi``
    are ints or (N,) tensors, ``hi`` None means no upper bound. Compared on the host (a load-time
    check: the state may be on any device)."""
    host = lambda x: x.long().cpu() if isinstance(x, torch.Tensor) else x  # noqa: E731
    v = host(values)
    bad = v < host(lo)
    if hi is not None:
        bad |= v >= host(hi)
    return int(bad.to(torch.uint8).argmax()) if bool(bad.any()) else None


def load_arrays_state(arrays: dict[str, wp.array], state: dict[str, torch.Tensor], what: str) -> None:
    """Copy ``state`` back into ``arrays`` in place (views and captured graphs stay valid), after
    :func:`check_arrays_state`."""
    check_arrays_state(arrays, state, what)
    for k, a in arrays.items():
        wp.to_torch(a).copy_(state[k])
