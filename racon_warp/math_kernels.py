"""Warp ``wp.func`` heading helpers shared by every kernel module (xyzw quaternions, z up).

The torch twins live in :mod:`racon_warp.quat_torch`, the numpy ones in :mod:`racon_warp.quat`.
"""

import warp as wp


@wp.func
def yaw_of(q: wp.quat):
    """Heading angle [rad] about +z: the yaw of the rotated +x axis."""
    f = wp.quat_rotate(q, wp.vec3(1.0, 0.0, 0.0))
    return wp.atan2(f[1], f[0])


@wp.func
def heading_inverse(q: wp.quat):
    """Rotation about z that removes q's heading: heading_inverse(q) * q has zero yaw."""
    return wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), -yaw_of(q))
