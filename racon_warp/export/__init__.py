"""Export of recorded rollouts: time-sampled USD stages, GIF/MP4 videos and training-curve plots.

They read a :class:`~racon_warp.rollout.trajectory.Trajectory` (the one recording, made by
``racon play``'s session). Heavy dependencies (``pxr``, ``newton``, ``matplotlib``, ``PIL``) are
imported inside the modules that need them, so importing this package is cheap.
"""

__all__: list[str] = []
