"""Motion data: the Motion type, file loaders, retargeting and motion databases."""

from .formats import load_motion
from .motion import Motion, MotionError, check_motion

__all__ = ["Motion", "MotionError", "check_motion", "load_motion"]
