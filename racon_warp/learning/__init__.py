"""Learning signals and training: state features, reward kernels, the discriminator."""

from .features import FeatureLayout, StateFeatures
from .rewards import RewardConfig, Rewards

__all__ = ["FeatureLayout", "RewardConfig", "Rewards", "StateFeatures"]
