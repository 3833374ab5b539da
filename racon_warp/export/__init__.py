"""Export of rollouts: time-sampled USD stages, GIF/MP4 videos and training-curve plots.

Heavy dependencies (``pxr``, ``newton``, ``matplotlib``, ``PIL``) are imported inside the
modules that need them, so importing this package is cheap.
"""

from .rollout import Rollout

__all__ = ["Rollout"]
