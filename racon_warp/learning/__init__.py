"""Learning signals and training: state features, reward kernels, the discriminator."""

from .._lazy import lazy_exports

__all__ = ["FeatureLayout", "RewardConfig", "Rewards", "StateFeatures"]
__getattr__ = lazy_exports(__name__, {"FeatureLayout": "features", "StateFeatures": "features", "RewardConfig": "rewards", "Rewards": "rewards"})
