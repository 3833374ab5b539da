"""The simulated character: skeleton table, asset path, PD gains and key bodies."""

from .skeleton import ASSET_PATH, FOOT_BODIES, HAND_BODIES, KEY_BODIES, Skeleton, load_skeleton, skeleton_fingerprint

__all__ = [
    "ASSET_PATH",
    "FOOT_BODIES",
    "HAND_BODIES",
    "KEY_BODIES",
    "Skeleton",
    "load_skeleton",
    "skeleton_fingerprint",
]
