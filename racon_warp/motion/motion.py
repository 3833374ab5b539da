"""The :class:`Motion` type: one motion-capture take on the project's skeleton.

Stored: root position (T, 3) [m] and rotation (T, 4) xyzw in the world frame (z up), and the
28 hinge angles (T, 28) [rad] in skeleton order, at ``fps`` frames per second. Derived on
demand, by the forward-kinematics kernel and finite differences: body positions/rotations
(T, 15, ·), root and body linear/angular velocities (world frame).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace

import numpy as np

from .. import quat
from ..character import FOOT_BODIES, Skeleton, load_skeleton
from ..character.kinematics import ForwardKinematics, dofs_to_local_rotations, local_rotations_to_dofs
from ..constants import CONTROL_HZ
from ..errors import RaconError

MIN_FPS, MAX_FPS = 1.0, 10_000.0
"""Frame rates a motion may have [1/s]; others are a corrupt header, not motion capture."""
MAX_MOTION_FRAMES = 500_000
"""Most frames one motion may have (4.6 h at 30 fps, 69 min at 120 fps; capture takes last
minutes). Loaders check the count a file declares before converting its frames (each frame takes
a few kB on the way to a database), so a file cannot ask for more memory than that."""


def check_frame_count(num_frames: int, source: str) -> None:
    """Raise :class:`MotionError` naming ``source`` if ``num_frames`` exceeds :data:`MAX_MOTION_FRAMES`."""
    if num_frames > MAX_MOTION_FRAMES:
        raise MotionError(
            f"{source}: {num_frames} frames is more than the {MAX_MOTION_FRAMES} accepted for one motion (MAX_MOTION_FRAMES)"
        )


class MotionError(RaconError):
    """A motion file or motion is malformed or implausible; the message names file, frame, field."""


@functools.cache
def _fk(device: str | None) -> ForwardKinematics:
    return ForwardKinematics(load_skeleton(), device)


@dataclass(frozen=True, eq=False)
class Motion:
    fps: float
    """Frames per second."""
    root_pos: np.ndarray
    """Pelvis origin [m], world frame, float64 (T, 3)."""
    root_rot: np.ndarray
    """Pelvis rotation, xyzw, world frame, float64 (T, 4)."""
    dofs: np.ndarray
    """Hinge angles [rad], skeleton order, float64 (T, 28)."""
    label: str = ""
    """Clip label, e.g. ``walk`` (used by databases and BABEL-style filtering)."""
    source: str = ""
    """File the motion came from (for error messages and database provenance)."""
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        t = len(self.dofs)
        check_frame_count(t, self.source or "motion")
        nd = self.skeleton.num_dofs
        for name, value, shape in (
            ("root_pos", self.root_pos, (t, 3)),
            ("root_rot", self.root_rot, (t, 4)),
            ("dofs", self.dofs, (t, nd)),
        ):
            if value.shape != shape:
                raise MotionError(f"{self.source or 'motion'}: {name} must have shape {shape}, got {value.shape}")
        if not MIN_FPS <= self.fps <= MAX_FPS:
            raise MotionError(f"{self.source or 'motion'}: fps must be in [{MIN_FPS:g}, {MAX_FPS:g}], got {self.fps}")

    @property
    def skeleton(self) -> Skeleton:
        return load_skeleton()

    @property
    def num_frames(self) -> int:
        return len(self.dofs)

    @property
    def duration(self) -> float:
        """Length [s] from the first to the last frame."""
        return (self.num_frames - 1) / self.fps

    @property
    def dt(self) -> float:
        return 1.0 / self.fps

    # -- derived quantities -----------------------------------------------------------------
    def _derived(self, key, fn):
        if key not in self._cache:
            self._cache[key] = fn()
        return self._cache[key]

    def forward_kinematics(self, device: str | None = "cpu") -> tuple[np.ndarray, np.ndarray]:
        """Body positions (T, 15, 3) [m] and rotations (T, 15, 4) xyzw, world, by the Warp kernel."""
        return self._derived(("fk", device), lambda: _fk(device)(self.root_pos, self.root_rot, self.dofs))

    @property
    def body_pos(self) -> np.ndarray:
        return self.forward_kinematics()[0]

    @property
    def body_rot(self) -> np.ndarray:
        return self.forward_kinematics()[1]

    @property
    def root_lin_vel(self) -> np.ndarray:
        """Pelvis origin velocity [m/s], world, (T, 3) (central differences)."""
        return self._derived("root_lin_vel", lambda: _gradient(self.root_pos, self.dt))

    @property
    def root_ang_vel(self) -> np.ndarray:
        """Pelvis angular velocity [rad/s], world, (T, 3)."""
        return self._derived("root_ang_vel", lambda: quat.angular_velocity(self.root_rot, self.dt))

    @property
    def body_lin_vel(self) -> np.ndarray:
        """Body origin velocities [m/s], world, (T, 15, 3)."""
        return self._derived("body_lin_vel", lambda: _gradient(self.body_pos, self.dt))

    @property
    def body_ang_vel(self) -> np.ndarray:
        """Body angular velocities [rad/s], world, (T, 15, 3)."""
        return self._derived("body_ang_vel", lambda: quat.angular_velocity(self.body_rot, self.dt))

    @property
    def dof_vel(self) -> np.ndarray:
        """Hinge velocities [rad/s], (T, 28)."""
        return self._derived("dof_vel", lambda: _gradient(np.unwrap(self.dofs, axis=0), self.dt))

    def foot_heights(self) -> np.ndarray:
        """Lowest point of each foot's collision box [m], (T, 2) for (right, left)."""
        return _lowest_foot_points(self.skeleton, self.body_pos, self.body_rot)

    # -- transforms -----------------------------------------------------------------------
    def with_(self, **changes) -> Motion:
        return replace(self, _cache={}, **changes)

    def slice(self, start: int, stop: int) -> Motion:
        return self.with_(
            root_pos=self.root_pos[start:stop], root_rot=self.root_rot[start:stop], dofs=self.dofs[start:stop]
        )

    def resampled(self, fps: float = CONTROL_HZ) -> Motion:
        """The motion at ``fps``: positions linearly, rotations (root and every joint) by slerp."""
        if abs(fps - self.fps) < 1e-3 * fps:
            # Files store dt rounded (0.033332 s): relabel instead of dropping a frame.
            return self.with_(fps=float(fps))
        n = int(np.floor(self.duration * fps + 1e-6)) + 1
        check_frame_count(n, f"{self.source or 'motion'} at {fps:g} fps")  # before the frames are made
        t = np.arange(n) / fps * self.fps
        i0 = np.clip(np.floor(t).astype(int), 0, self.num_frames - 1)
        i1 = np.clip(i0 + 1, 0, self.num_frames - 1)
        a = t - i0
        local = quat.continuous(dofs_to_local_rotations(self.skeleton, self.dofs))
        root_rot = quat.continuous(self.root_rot)
        new_local = quat.slerp(local[i0], local[i1], np.broadcast_to(a[:, None], local[i0].shape[:-1]))
        dofs = local_rotations_to_dofs(self.skeleton, new_local)
        return self.with_(
            fps=float(fps),
            root_pos=self.root_pos[i0] * (1 - a[:, None]) + self.root_pos[i1] * a[:, None],
            root_rot=quat.slerp(root_rot[i0], root_rot[i1], a),
            dofs=dofs,
        )

    def mirrored(self) -> Motion:
        """Reflected across the x-z plane (y -> -y), left and right swapped."""
        skel = self.skeleton
        local = dofs_to_local_rotations(skel, self.dofs)
        flip = np.array([-1.0, 1.0, -1.0, 1.0])
        perm = mirror_body_permutation(skel)
        local = local[:, perm] * flip
        pos = self.root_pos * np.array([1.0, -1.0, 1.0])
        return self.with_(
            root_pos=pos,
            root_rot=self.root_rot * flip,
            dofs=local_rotations_to_dofs(skel, local),
            source=f"{self.source} (mirrored)" if self.source else "mirrored",
        )

    def ground_aligned(self) -> Motion:
        """Shifted vertically so the lowest foot point over the whole motion is at z = 0."""
        shift = float(self.foot_heights().min())
        return self.with_(root_pos=self.root_pos - np.array([0.0, 0.0, shift]))


def mirror_body_permutation(skeleton: Skeleton) -> np.ndarray:
    """Index of each body's mirror image (right_* <-> left_*), int (num_bodies,)."""
    names = skeleton.body_names

    def partner(n):
        if n.startswith("right_"):
            return "left_" + n[6:]
        if n.startswith("left_"):
            return "right_" + n[5:]
        return n

    return np.array([names.index(partner(n)) for n in names])


def _gradient(x: np.ndarray, dt: float) -> np.ndarray:
    if len(x) < 2:
        return np.zeros_like(x)
    return np.gradient(x, dt, axis=0)


@functools.cache
def _foot_box():
    """Centre and half extents [m] of the foot's box geometry (the MJCF is parsed once)."""
    import xml.etree.ElementTree as ET

    from ..character.skeleton import ASSET_PATH

    geom = ET.parse(ASSET_PATH).getroot().find(".//body[@name='right_foot']/geom")
    center = np.array([float(v) for v in geom.get("pos").split()])
    half = np.array([float(v) for v in geom.get("size").split()])
    return center, half


def _lowest_foot_points(skeleton: Skeleton, body_pos: np.ndarray, body_rot: np.ndarray) -> np.ndarray:
    center, half = _foot_box()
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half + center
    out = []
    for name in FOOT_BODIES:
        b = skeleton.body_index(name)
        rot = np.broadcast_to(body_rot[:, b, None, :], (len(body_rot), 8, 4))
        world = body_pos[:, b, None, :] + quat.rotate(rot, np.broadcast_to(corners, (len(body_rot), 8, 3)))
        out.append(world[..., 2].min(axis=1))
    return np.stack(out, axis=1)


def check_unit_quaternions(q: np.ndarray, source: str, field: str, tol: float = 0.05) -> None:
    """Raise :class:`MotionError` naming the frame where ``q`` (T, ..., 4) is not finite or
    not a unit quaternion (norm off by more than ``tol``)."""
    norm = np.linalg.norm(q, axis=-1).reshape(len(q), -1)
    bad = ~(np.abs(norm - 1.0) <= tol)  # NaN counts as bad
    if bad.any():
        frame, col = (int(v) for v in np.argwhere(bad)[0])
        raise MotionError(
            f"{source}: frame {frame}: field {field} is not a unit quaternion (norm {norm[frame, col]:.3f})"
        )


def check_motion(motion: Motion, *, limit_margin: float = 1.0, max_root_speed: float = 12.0) -> None:
    """Raise :class:`MotionError` naming the file and frame of implausible input.

    Flags NaN/inf values, a hinge beyond its limit by more than ``limit_margin`` [rad], and a
    root that moves faster than ``max_root_speed`` [m/s] between two frames (a teleport).
    """
    src = motion.source or "motion"
    for name in ("root_pos", "root_rot", "dofs"):
        bad = ~np.isfinite(getattr(motion, name))
        if bad.any():
            frame = int(np.argwhere(bad)[0][0])
            raise MotionError(f"{src}: frame {frame}: {name} is not finite")
    skel = motion.skeleton
    over = np.maximum(skel.dof_lower - limit_margin - motion.dofs, motion.dofs - skel.dof_upper - limit_margin)
    if (over > 0).any():
        frame, dof = (int(v) for v in np.argwhere(over > 0)[0])
        raise MotionError(
            f"{src}: frame {frame}: joint {skel.dof_names[dof]} = {motion.dofs[frame, dof]:.2f} rad is beyond its "
            f"limits [{skel.dof_lower[dof]:.2f}, {skel.dof_upper[dof]:.2f}] by more than {limit_margin} rad"
        )
    if motion.num_frames > 1:
        speed = np.linalg.norm(np.diff(motion.root_pos, axis=0), axis=1) * motion.fps
        if (speed > max_root_speed).any():
            frame = int(np.argmax(speed > max_root_speed)) + 1
            raise MotionError(
                f"{src}: frame {frame}: root moves {speed[frame - 1]:.1f} m/s from the previous frame "
                f"(more than {max_root_speed} m/s: a teleport)"
            )
