"""Time-sampled USD stages of a recorded :class:`~racon_warp.rollout.trajectory.Trajectory`.

Stage layout (z up, metres, ``timeCodesPerSecond`` = the trajectory's fps, frame k at time code k)::

    /World                                   default prim; customLayerData: fps, databases
      Ground                                 a 40 m x 40 m quad at z = 0
      Character_<env>                        custom attributes, one time sample per frame:
                                               racon:clipId (int), racon:database (string),
                                               racon:databaseIndex (int), racon:retrieved (bool),
                                               racon:commandDirection (float2, world, unit),
                                               racon:commandSpeed (float, m/s), racon:done (bool)
        <body>                               Xform: translate (double3, m), orient (quatf) samples
          <geom>                             Sphere / Capsule (axis Z) / Cube, static in the body;
                                             primvars:displayColor: the database's colour, sampled
                                             where it changes (exact at every frame)
      Ghost_<env>                            the retrieved reference s_retr(t+1), same bodies,
        <body>/<geom>                        lighter colour, primvars:displayOpacity 0.35

Body transforms are the simulated body frames (Newton's ``body_q``), so a body prim's world
position equals the simulation's body position.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import RaconError
from ..fileio.files import check_output_file
from ..fileio.marks import MARK
from ..rollout.trajectory import EXPORT_FIELDS, Trajectory
from .files import atomic_output
from .geometry import BodyShape, character_shapes
from .style import GHOST_OPACITY, database_color, ghost_color

SUFFIXES = (".usd", ".usda", ".usdc")


def _add_geom(stage, path: str, shape: BodyShape):
    from pxr import Gf, UsdGeom

    if shape.kind == "sphere":
        geom = UsdGeom.Sphere.Define(stage, path)
        geom.CreateRadiusAttr(shape.radius)
        extent = shape.radius
        bounds = [(-extent,) * 3, (extent,) * 3]
    elif shape.kind == "capsule":
        geom = UsdGeom.Capsule.Define(stage, path)
        geom.CreateAxisAttr(UsdGeom.Tokens.z)
        geom.CreateRadiusAttr(shape.radius)
        geom.CreateHeightAttr(2.0 * shape.half_height)
        r, h = shape.radius, shape.half_height + shape.radius
        bounds = [(-r, -r, -h), (r, r, h)]
    else:
        geom = UsdGeom.Cube.Define(stage, path)
        geom.CreateSizeAttr(2.0)
        bounds = [(-1.0,) * 3, (1.0,) * 3]
    geom.CreateExtentAttr([Gf.Vec3f(*bounds[0]), Gf.Vec3f(*bounds[1])])
    x, y, z, w = shape.rot
    geom.AddTranslateOp().Set(Gf.Vec3d(*shape.pos))
    geom.AddOrientOp().Set(Gf.Quatf(w, x, y, z))
    if shape.kind == "box":
        geom.AddScaleOp().Set(Gf.Vec3f(*shape.half_extents))
    return geom


def _add_character(stage, root: str, body_names, shapes, opacity: float | None):
    """Define a character's body Xforms and geoms; returns (translate attrs, orient attrs, colour attrs)."""
    from pxr import UsdGeom

    UsdGeom.Xform.Define(stage, root)
    translate, orient, colors = [], [], []
    for b, name in enumerate(body_names):
        body = UsdGeom.Xform.Define(stage, f"{root}/{name}")
        translate.append(body.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble).GetAttr())
        orient.append(body.AddOrientOp().GetAttr())
        for shape in (s for s in shapes if s.body == b):
            geom = _add_geom(stage, f"{root}/{name}/{shape.name}_geom", shape)
            colors.append(geom.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).GetAttr())
            if opacity is not None:
                geom.CreateDisplayOpacityPrimvar(UsdGeom.Tokens.constant).Set([opacity])
    return translate, orient, colors


def _change_points(values: np.ndarray) -> np.ndarray:
    """Frames where a per-frame value must be sampled so that linear interpolation between
    samples reproduces it at every integer frame: the first and last frame and, at each change,
    the frames on both sides of it."""
    change = np.flatnonzero(values[1:] != values[:-1])
    return np.unique(np.concatenate([[0, len(values) - 1], change, change + 1]))


def build_stage(
    trajectory: Trajectory, env_ids=None, shapes: tuple[BodyShape, ...] | None = None, spacing: float = 0.0
):
    """An in-memory ``Usd.Stage`` of the trajectory's characters ``env_ids`` (default: all).

    ``spacing`` [m] shifts character e (and its ghost) by ``e * spacing`` along y with a
    translate on its root prim, for viewing several characters that share the simulation's
    origin; 0 keeps the simulation's coordinates."""
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    shapes = character_shapes() if shapes is None else shapes
    traj = trajectory.require(*EXPORT_FIELDS, "database_names", "body_names").numpy()
    num_bodies = traj.body_pos.shape[2]
    if max(s.body for s in shapes) >= num_bodies:
        raise RaconError(f"shapes refer to body {max(s.body for s in shapes)}, the trajectory has {num_bodies} bodies")
    env_ids = range(traj.num_envs) if env_ids is None else [int(e) for e in env_ids]
    for e in env_ids:
        if not 0 <= e < traj.num_envs:
            raise RaconError(f"env id {e} outside the trajectory's {traj.num_envs} characters")
    frames = traj.num_steps
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(traj.fps)
    stage.SetFramesPerSecond(traj.fps)
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(max(frames - 1, 0))
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    stage.GetRootLayer().customLayerData = {
        "racon:fps": float(traj.fps),
        "racon:databases": Vt.StringArray(list(traj.database_names)),
    }
    ground = UsdGeom.Mesh.Define(stage, "/World/Ground")
    ground.CreatePointsAttr([Gf.Vec3f(-20, -20, 0), Gf.Vec3f(20, -20, 0), Gf.Vec3f(20, 20, 0), Gf.Vec3f(-20, 20, 0)])
    ground.CreateFaceVertexCountsAttr([4])
    ground.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    ground.CreateExtentAttr([Gf.Vec3f(-20, -20, 0), Gf.Vec3f(20, 20, 0)])
    ground.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set([Gf.Vec3f(0.55, 0.55, 0.55)])

    db_colors = [Vt.Vec3fArray([Gf.Vec3f(*database_color(n))]) for n in traj.database_names]
    ghost_colors = [Vt.Vec3fArray([Gf.Vec3f(*ghost_color(n))]) for n in traj.database_names]
    samples = []  # (attribute path, per-frame values)
    for e in env_ids:
        char_root, ghost_root = f"/World/Character_{e}", f"/World/Ghost_{e}"
        for root, pos, rot, palette, opacity in (
            (char_root, traj.body_pos[:, e], traj.body_rot[:, e], db_colors, None),
            (ghost_root, traj.ref_body_pos[:, e], traj.ref_body_rot[:, e], ghost_colors, GHOST_OPACITY),
        ):
            translate, orient, colors = _add_character(stage, root, traj.body_names, shapes, opacity)
            if spacing:
                UsdGeom.Xformable(stage.GetPrimAtPath(root)).AddTranslateOp().Set(Gf.Vec3d(0.0, e * spacing, 0.0))
            pos = pos.astype(np.float64)
            for b in range(num_bodies):
                samples.append((translate[b].GetPath(), [Gf.Vec3d(*p) for p in pos[:, b]]))
                samples.append(
                    (
                        orient[b].GetPath(),
                        [Gf.Quatf(float(q[3]), float(q[0]), float(q[1]), float(q[2])) for q in rot[:, b]],
                    )
                )
            keep = _change_points(traj.database[:, e])
            frame_colors = {int(k): palette[int(traj.database[k, e])] for k in keep}
            samples.extend((c.GetPath(), frame_colors) for c in colors)
        prim = stage.GetPrimAtPath(char_root)
        custom = (
            ("racon:clipId", Sdf.ValueTypeNames.Int, [int(c) for c in traj.clip[:, e]]),
            ("racon:databaseIndex", Sdf.ValueTypeNames.Int, [int(d) for d in traj.database[:, e]]),
            ("racon:database", Sdf.ValueTypeNames.String, [traj.database_names[int(d)] for d in traj.database[:, e]]),
            ("racon:retrieved", Sdf.ValueTypeNames.Bool, [bool(r) for r in traj.retrieved[:, e]]),
            ("racon:done", Sdf.ValueTypeNames.Bool, [bool(r) for r in traj.dones[:, e]]),
            (
                "racon:commandDirection",
                Sdf.ValueTypeNames.Float2,
                [Gf.Vec2f(*map(float, d)) for d in traj.command_direction[:, e]],
            ),
            ("racon:commandSpeed", Sdf.ValueTypeNames.Float, [float(s) for s in traj.command_speed[:, e]]),
        )
        for name, type_name, values in custom:
            attr = prim.CreateAttribute(name, type_name, custom=True)
            samples.append((attr.GetPath(), values))
    layer = stage.GetRootLayer()
    with Sdf.ChangeBlock():
        for path, values in samples:
            for t, v in values.items() if isinstance(values, dict) else enumerate(values):
                layer.SetTimeSample(path, float(t), v)
    return stage


def write_usd(
    trajectory: Trajectory,
    path: str | Path,
    env_ids=None,
    shapes: tuple[BodyShape, ...] | None = None,
    spacing: float = 0.0,
) -> Path:
    """Write the trajectory as a time-sampled stage (``.usda`` text, ``.usd``/``.usdc`` binary),
    atomically: the file appears complete or not at all. See :func:`build_stage`."""
    path = check_output_file(path, "USD", suffixes=SUFFIXES)
    stage = build_stage(trajectory, env_ids, shapes, spacing)
    stage.GetRootLayer().comment = MARK  # racon's own stage: replaced when exported again
    with atomic_output(path) as tmp:
        if not stage.GetRootLayer().Export(str(tmp)):
            raise RaconError(f"USD could not write {path}")
    return path
