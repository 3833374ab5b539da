"""The task: the batched RACon environment above the world (:mod:`racon_warp.sim`) and the
retrieval (:mod:`racon_warp.retrieval`), with its config, commands, state features, task rewards,
terminations and their kernels; stepped by the learners of :mod:`racon_warp.learning`, above it.
The names load on first use."""

from .._lazy import lazy_exports

__all__ = [
    "DatabaseConfig",
    "EnvConfig",
    "FeatureLayout",
    "RaconEnv",
    "RetrievalConfig",
    "RewardConfig",
    "Rewards",
    "StateFeatures",
]
__getattr__ = lazy_exports(
    __name__,
    {
        "RaconEnv": "env", "FeatureLayout": "features", "StateFeatures": "features", "RewardConfig": "rewards", "Rewards": "rewards",
        "EnvConfig": "config", "DatabaseConfig": "config", "RetrievalConfig": "config",
    },
)  # fmt: skip
