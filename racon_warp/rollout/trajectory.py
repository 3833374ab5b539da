"""Recorded rollouts: the one record (:class:`Trajectory`) and the one recorder
(:class:`TrajectoryRecorder`) that evaluation, ``racon play`` and the USD and video exporters use,
and the one-episode protocol of the evaluation.

A :class:`Trajectory` holds T control steps (30 Hz) of N characters, time first: torch tensors on
the device they were recorded on, or numpy arrays (:meth:`Trajectory.numpy`, what the exporters
read). Each entry is the *pre-reset* state after that step's physics (the state that ended an
episode is the episode's last entry). World frame, z up, metres; quaternions xyzw. What is
recorded depends on the reader: :data:`EVAL_FIELDS` for the metrics, :data:`EXPORT_FIELDS` for
play and the exporters; a field that was not recorded is None.

The evaluation protocol is **one episode per character**: character i is scored on the steps from
the start of the recording up to and including its first ``done`` (fall or time-out), or up to
the end of the recording (the horizon H = T). Steps after that first episode are ignored by every
metric (:func:`first_episode_mask`), so a hand-made trajectory that falls at step 50 of 100 scores
an episode of 50 steps, whatever the recording holds afterwards.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, replace

import numpy as np
import torch

from ..constants import CONTROL_HZ
from ..errors import RaconError, RaconTypeError

EVAL_FIELDS = (
    "root_pos",
    "root_rot",
    "root_lin_vel",
    "key_body_pos",
    "dones",
    "terminated",
    "ref_root_lin_vel",
    "database",
)
"""What the metrics read (:func:`~.metrics.trajectory_metrics`, :func:`~.embedding.trajectory_windows`)."""
EXPORT_FIELDS = (
    "body_pos",
    "body_rot",
    "ref_body_pos",
    "ref_body_rot",
    "clip",
    "database",
    "retrieved",
    "dones",
    "terminated",
)
"""What ``racon play``'s recording and the exporters (USD, video) read."""


@dataclass(kw_only=True)
class Trajectory:
    """T recorded control steps of N characters (time first; torch on one device, or numpy)."""

    command_direction: torch.Tensor | np.ndarray
    """Commanded direction, unit, world frame, float (T, N, 2)."""
    command_speed: torch.Tensor | np.ndarray
    """Commanded speed [m/s], float (T, N)."""
    dones: torch.Tensor | np.ndarray
    """Episode ended at this step (fall or time-out), bool (T, N)."""
    terminated: torch.Tensor | np.ndarray | None = None
    """Episode ended in a fall at this step, bool (T, N); implies ``dones``."""
    root_pos: torch.Tensor | np.ndarray | None = None
    """Pelvis position [m], world frame, float (T, N, 3)."""
    root_rot: torch.Tensor | np.ndarray | None = None
    """Pelvis orientation, xyzw, world frame, float (T, N, 4)."""
    root_lin_vel: torch.Tensor | np.ndarray | None = None
    """Pelvis origin linear velocity [m/s], world frame, float (T, N, 3)."""
    key_body_pos: torch.Tensor | np.ndarray | None = None
    """Key-body positions (hands, feet, head: ``character.KEY_BODIES``) [m], world, float (T, N, 5, 3)."""
    body_pos: torch.Tensor | np.ndarray | None = None
    """Simulated body origins [m], world, float (T, N, num_bodies, 3)."""
    body_rot: torch.Tensor | np.ndarray | None = None
    """Simulated body orientations, xyzw, world, float (T, N, num_bodies, 4)."""
    ref_root_lin_vel: torch.Tensor | np.ndarray | None = None
    """Root velocity of the retrieved reference s_retr(t+1) [m/s], world, float (T, N, 3)
    (recorded only for policies with retrieval, not AMP)."""
    ref_body_pos: torch.Tensor | np.ndarray | None = None
    """Body origins of the retrieved reference s_retr(t+1) [m], world, float (T, N, num_bodies, 3)."""
    ref_body_rot: torch.Tensor | np.ndarray | None = None
    """Body orientations of the retrieved reference, xyzw, world, float (T, N, num_bodies, 4)."""
    clip: torch.Tensor | np.ndarray | None = None
    """Index of the followed reference's clip within its database (``database``), integer (T, N)."""
    database: torch.Tensor | np.ndarray | None = None
    """Index of the database the reference came from (into :attr:`database_names` where
    given), integer (T, N)."""
    retrieved: torch.Tensor | np.ndarray | None = None
    """Whether a retrieval happened in this step, bool (T, N)."""
    fps: float = CONTROL_HZ
    """Recording rate [Hz]."""
    database_names: tuple[str, ...] = ()
    """Names of the databases, by index (empty when not known)."""
    body_names: tuple[str, ...] = ()
    """Names of the bodies, skeleton order (empty when bodies were not recorded)."""

    def __post_init__(self):
        if self.command_direction.ndim != 3 or self.command_direction.shape[-1] != 2:
            raise RaconError(
                f"Trajectory.command_direction must have shape (T, N, 2), got {tuple(self.command_direction.shape)}"
            )
        t, n = self.command_direction.shape[:2]
        b = self.body_pos.shape[2] if self.body_pos is not None else None
        expected = {
            "command_speed": (t, n), "dones": (t, n), "terminated": (t, n), "root_pos": (t, n, 3), "root_rot": (t, n, 4),
            "root_lin_vel": (t, n, 3), "key_body_pos": (t, n, 5, 3), "body_pos": (t, n, b, 3), "body_rot": (t, n, b, 4),
            "ref_root_lin_vel": (t, n, 3), "ref_body_pos": (t, n, b, 3), "ref_body_rot": (t, n, b, 4), "clip": (t, n),
            "database": (t, n), "retrieved": (t, n),
        }  # fmt: skip
        for name, shape in expected.items():
            value = getattr(self, name)
            if value is not None and tuple(value.shape) != shape:
                raise RaconError(f"Trajectory.{name} must have shape {shape} (T={t}, N={n}), got {tuple(value.shape)}")
        for name in ("dones", "terminated", "retrieved"):
            value = getattr(self, name)
            if value is not None and value.dtype not in (torch.bool, np.bool_):
                raise RaconTypeError(f"Trajectory.{name} must be bool, got {value.dtype}")
        if self.body_names and len(self.body_names) != b:
            raise RaconError(f"Trajectory.body_names has {len(self.body_names)} names for {b} bodies")
        # checked on the host only: on a device it would cost a synchronisation
        if self.database_names and isinstance(self.database, np.ndarray) and t and n:
            lo, hi = self.database.min(), self.database.max()
            if lo < 0 or hi >= len(self.database_names):
                raise RaconError(
                    f"Trajectory.database indices must lie in [0, {len(self.database_names)}), got {lo}..{hi}"
                )
        if self.fps <= 0:
            raise RaconError(f"Trajectory.fps must be > 0, got {self.fps}")

    @property
    def num_steps(self) -> int:
        """T, the recorded control steps."""
        return self.command_direction.shape[0]

    @property
    def num_envs(self) -> int:
        """N, the recorded characters."""
        return self.command_direction.shape[1]

    def require(self, *names: str) -> Trajectory:
        """This trajectory, after checking that ``names`` were recorded (``ValueError`` naming
        the first missing one otherwise; the name tuples count as missing when empty)."""
        for name in names:
            value = getattr(self, name)
            if value is None or (isinstance(value, tuple) and not value):
                raise RaconError(f"Trajectory.{name} was not recorded (record it with TrajectoryRecorder(fields=...))")
        return self

    def database_name(self, step: int, env: int = 0) -> str:
        """Name of the database character ``env`` followed at ``step``."""
        return self.database_names[int(self.database[step, env])]

    def _arrays(self):
        return (
            (f.name, getattr(self, f.name))
            for f in dataclasses.fields(self)
            if isinstance(getattr(self, f.name), (torch.Tensor, np.ndarray))
        )

    def select(self, envs) -> Trajectory:
        """The trajectory of a subset of characters; ``envs`` is an integer index or bool mask (N,)."""
        return replace(self, **{name: v[:, envs] for name, v in self._arrays()})

    def numpy(self) -> Trajectory:
        """The same trajectory with numpy arrays on the host (one copy per field; a numpy
        trajectory is returned as it is)."""
        return replace(
            self, **{name: v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else v for name, v in self._arrays()}
        )

    @classmethod
    def from_database(
        cls,
        db,
        frames: int,
        start: int = 0,
        ghost_offset=(0.0, 1.0, 0.0),
        database_names: tuple[str, ...] | None = None,
    ) -> Trajectory:
        """A one-character numpy trajectory replaying frames ``start .. start + frames`` of a
        :class:`~racon_warp.motion.database.MotionDatabase`, with the same frames shifted by
        ``ghost_offset`` [m] as the reference. For exporter tests and previews of a database."""
        from ..character import load_skeleton

        if frames <= 0 or start < 0 or start + frames > db.num_frames:
            raise RaconError(f"frames {start}..{start + frames} outside the database's {db.num_frames} frames")
        sl = slice(start, start + frames)
        pos = db.body_pos[sl, None].astype(np.float32)
        rot = db.body_rot[sl, None].astype(np.float32)
        # a retrieval every clip_frames - 1 frames (the play interval), of the clip starting there
        frame = np.arange(start, start + frames)
        retrieved = (frame - start) % (db.clip_frames - 1) == 0
        decision = start + (frame - start) // (db.clip_frames - 1) * (db.clip_frames - 1)
        clip = np.maximum(np.searchsorted(db.clip_start, decision, side="right") - 1, 0)
        vel = db.root_lin_vel[sl, :2]
        speed = np.linalg.norm(vel, axis=1)
        direction = np.where(speed[:, None] > 1e-6, vel / np.maximum(speed[:, None], 1e-6), [1.0, 0.0])
        return cls(
            fps=float(db.fps),
            body_pos=pos,
            body_rot=rot,
            ref_body_pos=pos + np.asarray(ghost_offset, np.float32),
            ref_body_rot=rot.copy(),
            clip=clip.astype(np.int32)[:, None],
            database=np.zeros((frames, 1), np.int32),
            retrieved=retrieved[:, None],
            command_direction=direction.astype(np.float32)[:, None],
            command_speed=speed.astype(np.float32)[:, None],
            dones=np.zeros((frames, 1), bool),
            terminated=np.zeros((frames, 1), bool),
            database_names=database_names or (db.name,),
            body_names=load_skeleton().body_names,
        )


_PER_STEP = tuple(
    f.name
    for f in dataclasses.fields(Trajectory)
    if f.name not in ("command_direction", "command_speed", "fps", "database_names", "body_names")
)
"""Fields a recorder may take from the extras (the commands it records always)."""


class TrajectoryRecorder:
    """Records the runner's per-step extras into a :class:`Trajectory`, on their device.

    ``fields`` names what to keep (:data:`EVAL_FIELDS`, :data:`EXPORT_FIELDS`, or any names of
    Trajectory fields); each is copied from the extras of ``Player.play_step``
    (``RaconEnv._snapshot``), except ``key_body_pos``, taken from ``body_pos`` at the skeleton's
    key bodies. The commands are recorded always. Buffers hold ``capacity`` steps and double
    when full, so a recording of unknown length (the viewer) costs no host synchronisation.
    """

    def __init__(
        self, num_envs: int, device, fields: tuple[str, ...] = EVAL_FIELDS, capacity: int = 64, fps: float = CONTROL_HZ
    ):
        unknown = set(fields) - set(_PER_STEP)
        if unknown:
            raise RaconError(f"TrajectoryRecorder.fields has names that are not recorded per step: {sorted(unknown)}")
        if capacity <= 0:
            raise RaconError(f"TrajectoryRecorder.capacity must be > 0, got {capacity}")
        self.num_envs, self.device, self.fields, self.fps = num_envs, torch.device(device), tuple(fields), fps
        self.num_steps = 0
        """Steps recorded so far."""
        self._capacity = capacity
        self._buffers: dict[str, torch.Tensor] = {}
        self._key_ids = None
        if "key_body_pos" in fields:
            from ..character import load_skeleton

            self._key_ids = torch.as_tensor(load_skeleton().key_body_ids, dtype=torch.long, device=self.device)

    def record(
        self, extras: dict[str, torch.Tensor], command_direction: torch.Tensor, command_speed: torch.Tensor
    ) -> None:
        """Append one step: ``extras`` of that step (each (N, ...)), the command it ran with,
        direction (N, 2) unit world frame and speed (N,) [m/s]. Copies on the device."""
        values = {
            name: extras["body_pos"][:, self._key_ids] if name == "key_body_pos" else extras[name]
            for name in self.fields
        }
        values["command_direction"], values["command_speed"] = command_direction, command_speed
        if not self._buffers:
            with torch.inference_mode(False):  # plain tensors, writable in and out of inference mode
                self._buffers = {
                    k: torch.zeros((self._capacity, *v.shape), dtype=v.dtype, device=self.device)
                    for k, v in values.items()
                }
        self._reserve(self.num_steps + 1)
        for name, value in values.items():
            self._buffers[name][self.num_steps].copy_(value)
        self.num_steps += 1

    def _reserve(self, steps: int) -> None:
        if steps <= self._capacity:
            return
        self._capacity = max(steps, 2 * self._capacity)
        with torch.inference_mode(False):
            for name, old in self._buffers.items():
                new = torch.zeros((self._capacity, *old.shape[1:]), dtype=old.dtype, device=self.device)
                new[: len(old)] = old
                self._buffers[name] = new

    def trajectory(
        self, num_steps: int | None = None, database_names: tuple[str, ...] = (), body_names: tuple[str, ...] = ()
    ) -> Trajectory:
        """The recording so far, on the device (views of the buffers, not copies). With
        ``num_steps``, exactly that many rows: the steps not recorded are zero (a horizon longer
        than the recording, as the evaluation's early stop leaves it)."""
        if not self._buffers:
            raise RaconError("nothing recorded yet")
        rows = self.num_steps if num_steps is None else num_steps
        if rows < self.num_steps:
            raise RaconError(f"num_steps {rows} is shorter than the {self.num_steps} steps recorded")
        self._reserve(rows)
        arrays = {name: buf[:rows] for name, buf in self._buffers.items()}
        return Trajectory(**arrays, fps=self.fps, database_names=tuple(database_names), body_names=tuple(body_names))


def first_episode_mask(dones: torch.Tensor) -> torch.Tensor:
    """Steps that belong to each character's first episode, bool (T, N): every step up to and
    including the first ``done`` (all steps where there is none). ``dones`` bool (T, N)."""
    ended_before = torch.cumsum(dones.long(), dim=0) - dones.long()
    return ended_before == 0


def first_episode_length(dones: torch.Tensor) -> torch.Tensor:
    """Length [steps] of each character's first episode, long (N,); T where it never ended."""
    return first_episode_mask(dones).sum(dim=0)


def first_episode_fell(dones: torch.Tensor, terminated: torch.Tensor) -> torch.Tensor:
    """Whether each character's first episode ended in a fall, bool (N,)."""
    return (terminated & first_episode_mask(dones)).any(dim=0)
