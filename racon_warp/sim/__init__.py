"""Batched Newton simulation of N humanoids on a ground plane, PD control at 30 Hz."""

from .world import SOLVERS, CharacterWorld, WorldConfig

__all__ = ["SOLVERS", "CharacterWorld", "WorldConfig"]
