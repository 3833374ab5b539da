"""Motion data: the Motion type, file loaders, retargeting and motion databases."""

from .._lazy import lazy_exports

__all__ = ["Motion", "MotionError", "check_motion", "load_motion"]
__getattr__ = lazy_exports(
    __name__, {"Motion": "motion", "MotionError": "motion", "check_motion": "motion", "load_motion": "formats"}
)
