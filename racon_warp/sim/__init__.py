"""The Newton world only: batched simulation of N humanoids on a ground plane (PD control at
30 Hz), its build, step and fault flags (:mod:`.world`, :mod:`.kernels`) and its benchmark.

The task that composes it with retrieval (environment, commands, features, rewards) is
:mod:`racon_warp.task`, one floor up. Everything loads on first use, so that the command line's
parser can read :data:`SOLVERS` without importing Warp, torch and Newton.
"""

from .._lazy import lazy_exports
from ..options import Solver, choices

SOLVERS = choices(Solver)
"""Newton solvers a world can use (:data:`racon_warp.options.Solver`). ``mujoco-warp`` is the
default on every device: on CPU it was the only stable candidate for this character
(docs/benchmarks.md, "CPU solver choice")."""

__all__ = ["SOLVERS", "CharacterWorld", "WorldConfig"]
__getattr__ = lazy_exports(__name__, {"CharacterWorld": "world", "WorldConfig": "world"})
