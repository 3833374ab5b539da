"""Copies of named Warp arrays in and out, for state dicts that resume exactly."""

from __future__ import annotations

import torch
import warp as wp


def arrays_state(arrays: dict[str, wp.array]) -> dict[str, torch.Tensor]:
    """Torch copies of ``arrays`` (name -> Warp array)."""
    return {k: wp.to_torch(a).clone() for k, a in arrays.items()}


def load_arrays_state(arrays: dict[str, wp.array], state: dict[str, torch.Tensor], what: str) -> None:
    """Copy ``state`` back into ``arrays`` in place (views and captured graphs stay valid);
    ``ValueError`` naming ``what`` and the array when one is missing or of another shape."""
    for k, a in arrays.items():
        t = wp.to_torch(a)
        if k not in state or tuple(state[k].shape) != tuple(t.shape):
            raise ValueError(f"{what} state {k!r} is missing or of another shape (a checkpoint of another N?)")
        t.copy_(state[k])
