"""Retrieval: batched exact nearest-clip search over motion-database keys."""

from .knn import METRICS, NearestClip, RetrievalFault, nearest_clip, nearest_clip_numpy

__all__ = ["METRICS", "NearestClip", "RetrievalFault", "nearest_clip", "nearest_clip_numpy"]

from .clips import ReferenceClips  # noqa: E402

__all__ += ["ReferenceClips"]
