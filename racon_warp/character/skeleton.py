"""Skeleton table of the 15-body, 28-DoF humanoid, read from ``assets/humanoid.xml``.

The MJCF is the single source of the character's geometry, joint axes, limits and gains; this
module turns it into flat numpy tables that kinematics kernels, motion loaders and the
simulation share. Body order is the MJCF's depth-first order, which is also the order of the
AMP/IsaacGymEnvs motion files and of Newton's articulation bodies:

    0 pelvis, 1 torso, 2 head, 3 right_upper_arm, 4 right_lower_arm, 5 right_hand,
    6 left_upper_arm, 7 left_lower_arm, 8 left_hand, 9 right_thigh, 10 right_shin,
    11 right_foot, 12 left_thigh, 13 left_shin, 14 left_foot

DoF order: each body's hinges in MJCF order, bodies in the order above (28 in all). A body's
local rotation is the product of its hinge rotations, ``R = R(a0, q0) R(a1, q1) R(a2, q2)``.
"""

from __future__ import annotations

import functools
import hashlib
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import RaconError

ASSET_PATH = Path(__file__).resolve().parents[1] / "assets" / "humanoid.xml"
"""The project's humanoid MJCF."""

KEY_BODIES = ("right_hand", "left_hand", "right_foot", "left_foot", "head")
"""End effectors used by retrieval features, rewards and the discriminator."""

FOOT_BODIES = ("right_foot", "left_foot")
HAND_BODIES = ("right_hand", "left_hand")

NUM_BODIES = 15
NUM_DOFS = 28


@dataclass(frozen=True)
class Skeleton:
    """Flat kinematic tables of the humanoid (numpy, skeleton order)."""

    body_names: tuple[str, ...]
    """Body names, shape (num_bodies,)."""
    parents: np.ndarray
    """Parent body index per body, -1 for the root, int32 (num_bodies,); parents precede children."""
    offsets: np.ndarray
    """Joint position in the parent body's frame [m], float32 (num_bodies, 3); the root's is zero."""
    dof_names: tuple[str, ...]
    """Hinge names, shape (num_dofs,)."""
    dof_body: np.ndarray
    """Body moved by each DoF, int32 (num_dofs,)."""
    body_dof_start: np.ndarray
    """First DoF of each body, int32 (num_bodies + 1,); body b owns DoFs [start[b], start[b+1])."""
    dof_axis: np.ndarray
    """Hinge axis in the body's frame, unit, float32 (num_dofs, 3)."""
    dof_lower: np.ndarray
    """Lower joint limit [rad], float32 (num_dofs,)."""
    dof_upper: np.ndarray
    """Upper joint limit [rad], float32 (num_dofs,)."""
    dof_kp: np.ndarray
    """PD stiffness [N m/rad], float32 (num_dofs,)."""
    dof_kd: np.ndarray
    """PD damping [N m s/rad], float32 (num_dofs,)."""
    dof_effort: np.ndarray
    """Torque limit [N m], float32 (num_dofs,)."""
    body_mass: np.ndarray
    """Body mass [kg], float32 (num_bodies,)."""
    rest_root_height: float
    """Pelvis height [m] at which the rest pose's feet rest on z = 0."""

    @property
    def num_bodies(self) -> int:
        return len(self.body_names)

    @property
    def num_dofs(self) -> int:
        return len(self.dof_names)

    def body_index(self, name: str) -> int:
        """Index of a body by name; ``KeyError`` names the known bodies."""
        try:
            return self.body_names.index(name)
        except ValueError:
            raise KeyError(f"unknown body {name!r}; the skeleton has {', '.join(self.body_names)}") from None

    def body_indices(self, names) -> np.ndarray:
        return np.array([self.body_index(n) for n in names], dtype=np.int32)

    @property
    def key_body_ids(self) -> np.ndarray:
        """Indices of :data:`KEY_BODIES`, int32 (5,)."""
        return self.body_indices(KEY_BODIES)

    @property
    def body_is_spherical(self) -> np.ndarray:
        """True for bodies whose joint is three hinges (a spherical joint), bool (num_bodies,)."""
        return np.diff(self.body_dof_start) == 3


def _vec(text: str | None, n: int) -> np.ndarray:
    values = np.array([float(v) for v in (text or "").split()], dtype=np.float64)
    if values.shape != (n,):
        raise RaconError(f"expected {n} numbers, got {text!r}")
    return values


@functools.cache
def load_skeleton(path: str | Path = ASSET_PATH) -> Skeleton:
    """Parse the humanoid MJCF into a :class:`Skeleton`.

    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` naming the file and the
    element for a malformed one.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"character asset not found: {path}")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise RaconError(f"{path}: not valid XML ({e})") from None
    world = root.find("worldbody")
    if world is None or world.find("body") is None:
        raise RaconError(f"{path}: no <worldbody><body> found")

    gains = {}
    for act in root.iterfind("actuator/position"):
        kp = float(act.get("kp", 1.0))
        gains[act.get("joint")] = (kp, float(act.get("kv", 0.0)))

    names, parents, offsets, masses = [], [], [], []
    dof_names, dof_body, axes, lower, upper, kp, kd, effort = [], [], [], [], [], [], [], []
    body_dof_start = []

    def visit(elem, parent: int) -> None:
        index = len(names)
        name = elem.get("name")
        if not name:
            raise RaconError(f"{path}: a <body> has no name")
        names.append(name)
        parents.append(parent)
        offsets.append(_vec(elem.get("pos", "0 0 0"), 3) if parent >= 0 else np.zeros(3))
        masses.append(sum(float(g.get("mass", 0.0)) for g in elem.findall("geom")))
        body_dof_start.append(len(dof_names))
        for joint in elem.findall("joint"):
            jname = joint.get("name")
            if joint.get("type", "hinge") != "hinge":
                raise RaconError(f"{path}: joint {jname!r} must be a hinge")
            axis = _vec(joint.get("axis"), 3)
            rng = _vec(joint.get("range"), 2)
            frc = _vec(joint.get("actuatorfrcrange", "-1e6 1e6"), 2)
            if jname not in gains:
                raise RaconError(f"{path}: joint {jname!r} has no <position> actuator (PD gains)")
            dof_names.append(jname)
            dof_body.append(index)
            axes.append(axis / np.linalg.norm(axis))
            lower.append(rng[0])
            upper.append(rng[1])
            kp.append(gains[jname][0])
            kd.append(gains[jname][1])
            effort.append(frc[1])
        for child in elem.findall("body"):
            visit(child, index)

    visit(world.find("body"), -1)
    body_dof_start.append(len(dof_names))
    if len(names) != NUM_BODIES or len(dof_names) != NUM_DOFS:
        raise RaconError(
            f"{path}: expected {NUM_BODIES} bodies and {NUM_DOFS} DoF, got {len(names)} and {len(dof_names)}"
        )
    missing = [b for b in KEY_BODIES if b not in names]
    if missing:
        raise RaconError(f"{path}: key bodies {missing} are missing")

    f32 = lambda x: np.asarray(x, dtype=np.float32)  # noqa: E731
    i32 = lambda x: np.asarray(x, dtype=np.int32)  # noqa: E731
    skel_offsets = f32(offsets)
    # Rest pose: the foot box's lowest face defines the ground contact.
    foot = world.find(".//body[@name='right_foot']/geom")
    foot_bottom = _vec(foot.get("pos"), 3)[2] - _vec(foot.get("size"), 3)[2]
    chain = [names.index("right_foot")]
    while parents[chain[-1]] > 0:
        chain.append(parents[chain[-1]])
    drop = sum(skel_offsets[b][2] for b in chain)
    return Skeleton(
        body_names=tuple(names),
        parents=i32(parents),
        offsets=skel_offsets,
        dof_names=tuple(dof_names),
        dof_body=i32(dof_body),
        body_dof_start=i32(body_dof_start),
        dof_axis=f32(axes),
        dof_lower=f32(lower),
        dof_upper=f32(upper),
        dof_kp=f32(kp),
        dof_kd=f32(kd),
        dof_effort=f32(effort),
        body_mass=f32(masses),
        rest_root_height=float(-(drop + foot_bottom)),
    )


def skeleton_fingerprint(skeleton: Skeleton) -> str:
    """16 hex digits naming the skeleton (names, tree, offsets, axes): databases and checkpoints
    carry it and are refused on another skeleton."""
    h = hashlib.sha256()
    h.update("|".join(skeleton.body_names + skeleton.dof_names).encode())
    h.update(skeleton.parents.tobytes())
    h.update(np.round(skeleton.offsets, 4).astype(np.float32).tobytes())
    h.update(np.round(skeleton.dof_axis, 4).astype(np.float32).tobytes())
    return h.hexdigest()[:16]
