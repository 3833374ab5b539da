"""Batched Newton simulation of N humanoids on a ground plane, PD control at 30 Hz.

``CharacterWorld`` and ``WorldConfig`` load on first use, so that the command line's parser can
read :data:`SOLVERS` without importing Warp, torch and Newton.
"""

from .._lazy import lazy_exports

SOLVERS = ("mujoco-warp", "featherstone", "xpbd")
"""Newton solvers a world can use. ``mujoco-warp`` is the default on every device: on CPU it
was the stable and fastest candidate for this character (README, "CPU solver choice")."""

__all__ = ["SOLVERS", "CharacterWorld", "WorldConfig"]
__getattr__ = lazy_exports(__name__, {"CharacterWorld": "world", "WorldConfig": "world"})
