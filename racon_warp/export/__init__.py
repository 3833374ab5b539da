"""Export of rollouts: time-sampled USD stages, GIF/MP4 videos and training-curve plots.

Heavy dependencies (``pxr``, ``newton``, ``matplotlib``, ``PIL``) are imported inside the
modules that need them, and :class:`Rollout` (numpy) loads on first use, so importing this
package (``racon_warp.export.cli`` building the parser) is cheap.
"""

from .._lazy import lazy_exports

__all__ = ["Rollout"]
__getattr__ = lazy_exports(__name__, {"Rollout": "rollout"})
