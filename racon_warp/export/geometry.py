"""The character's collision shapes, read from Newton's import of the MJCF, for drawing.

Using the shapes Newton builds from ``assets/humanoid.xml`` (not a second parser) keeps the
exported and rendered geometry identical to what is simulated.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..character.skeleton import ASSET_PATH

KINDS = ("sphere", "capsule", "box")


@dataclass(frozen=True)
class BodyShape:
    """One collision shape of the character, in its body's frame."""

    body: int
    """Body index (skeleton order)."""
    name: str
    """Shape name (the MJCF geom name)."""
    kind: str
    """One of :data:`KINDS`."""
    pos: tuple[float, float, float]
    """Shape centre in the body frame [m]."""
    rot: tuple[float, float, float, float]
    """Shape orientation in the body frame, xyzw; a capsule's axis is the shape's local z."""
    radius: float = 0.0
    """Sphere or capsule radius [m]."""
    half_height: float = 0.0
    """Capsule: half the length of its cylinder part [m], along local z."""
    half_extents: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Box half sizes along the shape's local x, y, z [m]."""


@functools.cache
def character_shapes(asset: str | Path = ASSET_PATH) -> tuple[BodyShape, ...]:
    """The collision shapes of the character MJCF, as Newton imports them."""
    import newton

    builder = newton.ModelBuilder()
    builder.add_mjcf(str(asset), floating=True, enable_self_collisions=False)
    kinds = {newton.GeoType.SPHERE: "sphere", newton.GeoType.CAPSULE: "capsule", newton.GeoType.BOX: "box"}
    shapes = []
    for s, body in enumerate(builder.shape_body):
        if body < 0:
            continue
        kind = kinds.get(builder.shape_type[s])
        if kind is None:
            raise ValueError(
                f"{asset}: shape {builder.shape_label[s]!r} has type {builder.shape_type[s]}, not one of {', '.join(KINDS)}"
            )
        tf = builder.shape_transform[s]
        scale = tuple(float(x) for x in builder.shape_scale[s])
        shapes.append(
            BodyShape(
                body=int(body),
                name=str(builder.shape_label[s]).rsplit("/", 1)[-1],
                kind=kind,
                pos=tuple(float(x) for x in tf.p),
                rot=tuple(float(x) for x in tf.q),
                radius=scale[0] if kind != "box" else 0.0,
                half_height=scale[1] if kind == "capsule" else 0.0,
                half_extents=scale if kind == "box" else (0.0, 0.0, 0.0),
            )
        )
    return tuple(shapes)


def shape_points_world(shape: BodyShape, body_pos: np.ndarray, body_rot: np.ndarray) -> np.ndarray:
    """World positions [m] of a shape's centre and (capsule) axis end points, (3, 3): centre,
    centre - half_height * axis, centre + half_height * axis; ``body_pos`` (3,) [m] and
    ``body_rot`` (4,) xyzw of the shape's body."""
    from .. import quat

    body_rot = np.asarray(body_rot, np.float64)
    q = quat.mul(body_rot, np.asarray(shape.rot, np.float64))
    centre = np.asarray(body_pos, np.float64) + quat.rotate(body_rot, np.asarray(shape.pos, np.float64))
    axis = quat.rotate(q, np.array([0.0, 0.0, 1.0]))
    return np.stack([centre, centre - shape.half_height * axis, centre + shape.half_height * axis])
