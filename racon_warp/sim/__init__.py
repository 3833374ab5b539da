"""The simulated task: batched Newton simulation of N humanoids on a ground plane (PD control at
30 Hz), gamepad-style commands, state features, reward terms and the RACon environment that
composes them with retrieval.

The environment lives here, above :mod:`racon_warp.retrieval` (which it composes) and below
:mod:`racon_warp.learning` (whose runner drives it and owns the discriminator). Everything loads on
first use, so that the command line's parser can read :data:`SOLVERS` without importing Warp,
torch and Newton.
"""

from .._lazy import lazy_exports
from ..options import Solver, choices

SOLVERS = choices(Solver)
"""Newton solvers a world can use (:data:`racon_warp.options.Solver`). ``mujoco-warp`` is the
default on every device: on CPU it was the only stable candidate for this character
(docs/benchmarks.md, "CPU solver choice")."""

__all__ = ["SOLVERS", "CharacterWorld", "DatabaseConfig", "EnvConfig", "FeatureLayout", "RaconEnv", "RetrievalConfig", "RewardConfig", "Rewards", "StateFeatures", "WorldConfig"]
__getattr__ = lazy_exports(
    __name__,
    {
        "CharacterWorld": "world", "WorldConfig": "world", "RaconEnv": "env", "FeatureLayout": "features",
        "StateFeatures": "features", "RewardConfig": "rewards", "Rewards": "rewards", "EnvConfig": "config", "DatabaseConfig": "config",
        "RetrievalConfig": "config",
    },
)  # fmt: skip
