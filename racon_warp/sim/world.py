"""A batched world of N humanoids on a ground plane, stepped at the control rate.

One :class:`CharacterWorld` holds a Newton model with one character per Newton world, a solver,
and zero-copy torch views of the state. :meth:`CharacterWorld.step` applies the PD targets in
:attr:`CharacterWorld.targets` for one control period (``substeps`` physics steps) and updates
the termination flags; on CUDA the whole period is one captured graph with no host sync.

Views (torch, world frame, skeleton order; zero copy but for the linear velocities, see below;
they stay valid for the world's life):

- ``root_pos`` (N, 3) [m] pelvis origin; ``root_rot`` (N, 4) xyzw
- ``root_lin_vel`` (N, 3) [m/s] velocity of the pelvis *origin*; ``root_ang_vel`` (N, 3) [rad/s]
- ``dof_pos`` (N, 28) [rad]; ``dof_vel`` (N, 28) [rad/s]
- ``body_pos`` (N, 15, 3) [m]; ``body_rot`` (N, 15, 4) xyzw
- ``body_lin_vel`` (N, 15, 3) [m/s] velocity of each body's origin; ``body_ang_vel`` (N, 15, 3) [rad/s]
- ``targets`` (N, 28) [rad] PD position targets, written by the caller
- ``terminated`` (N,) int32, 1 where a forbidden body touches the ground or the root is too low

Velocity convention: linear velocities are those of the body *origins* (the frames whose
positions the views report), in the views and in :meth:`CharacterWorld.reset` alike, as in the
motion data. Newton's own state holds centre-of-mass velocities; the world converts once at its
boundary: the reset kernel on the way in, the observation kernel at the end of every step (inside
the captured graph) on the way out. ``root_lin_vel`` and ``body_lin_vel`` are therefore copies
written by the world, not views of Newton's state: writing them changes nothing.
"""

from __future__ import annotations

import functools
import logging
import math
import time
from dataclasses import dataclass

import numpy as np
import torch
import warp as wp

from ..character import FOOT_BODIES, HAND_BODIES
from ..character.skeleton import ASSET_PATH, load_skeleton
from ..constants import CONTROL_HZ
from ..errors import RaconError, RaconTypeError
from ..limits import brief_value
from ..options import Solver, check_choice
from ..snapshot import arrays_state, check_arrays_state, load_arrays_state
from ..warp_preload import preload_step_modules, preload_world_modules
from . import kernels

log = logging.getLogger(__name__)

MAX_SUBSTEPS = 64
"""Most physics steps per control step (1.9 kHz physics at 30 Hz; the default is 4): more only
multiplies a step's cost, and a configuration that asked for millions would never step."""
MAX_WORLD_CONTACTS = 1024
"""Most contact points per world (:attr:`WorldConfig.max_contacts`, default 64): a character
lying flat makes ~40-60; the buffers scale with the number of worlds."""
MAX_WORLD_CONSTRAINTS = 8192
"""Most constraint rows per world (:attr:`WorldConfig.max_constraints`, default 320)."""


@dataclass(frozen=True, kw_only=True)
class WorldConfig:
    """Physics of a :class:`CharacterWorld`, stepped at :data:`~racon_warp.constants.CONTROL_HZ`.

    What a training configuration (and its checkpoint) fixes; the number of characters and the
    device are the run's, arguments of :class:`CharacterWorld`.
    """

    substeps: int = 4
    """Physics steps per control step (4 at 30 Hz gives 120 Hz physics)."""
    solver: Solver = "mujoco-warp"
    """One of :data:`~racon_warp.options.Solver`."""
    asset: str | None = None
    """Character MJCF; None: the project's humanoid (``assets/humanoid.xml`` of the installed
    package, so that a checkpoint does not carry the path of the machine that trained it)."""
    hands_may_touch: bool = False
    """Initial value of every world's :attr:`CharacterWorld.hands_allowed` flag: whether the hands
    may touch the ground without terminating (cartwheels need this). Set per world at run time."""
    min_root_height: float = 0.3
    """Termination when the pelvis origin drops below this height [m]."""
    ground_tolerance: float = 0.01
    """A body touches the ground when its collision shape comes within this distance [m]."""
    pd_gain_scale: float = 1.0
    """Multiplier of the asset's PD gains (0 makes the character limp)."""
    capture_graph: bool = True
    """Capture the control step as a CUDA graph on CUDA devices."""
    max_contacts: int = 64
    """MuJoCo-Warp contact points per world (``nconmax``): a character lying flat makes ~40-60."""
    max_constraints: int = 320
    """MuJoCo-Warp constraint rows per world (``njmax``): 4 per pyramidal contact plus joint
    limits. MuJoCo-Warp's estimate (64) overflowed and dropped contacts once a character fell;
    320 leaves room for limp characters lying on the ground, the most rows measured. Capacity
    only: a step is the same with fewer rows where none overflows, and larger buffers cost GPU
    time (the rows used and the cost: docs/benchmarks.md, "World against bare Newton"). An
    overflow drops rows: MuJoCo-Warp prints a warning, and
    :meth:`CharacterWorld.overflowed_worlds` counts the worlds (training logs it per iteration)."""

    def __post_init__(self):
        # A checkpoint's configuration and --set reach here (from_dict checks the types of
        # those); the world's buffers and kernel launches are sized by these values, so each is
        # checked in type and range before anything is allocated.
        for name in ("hands_may_touch", "capture_graph"):
            if type(getattr(self, name)) is not bool:
                raise RaconTypeError(
                    f"WorldConfig.{name} must be True or False, got {getattr(self, name)!r:.40} ({type(getattr(self, name)).__name__})"
                )
        if self.asset is not None and not isinstance(self.asset, str):
            raise RaconTypeError(f"WorldConfig.asset must be a path (str) or None, got {type(self.asset).__name__}")
        for name, high, limit in (
            ("substeps", MAX_SUBSTEPS, "MAX_SUBSTEPS"),
            ("max_contacts", MAX_WORLD_CONTACTS, "MAX_WORLD_CONTACTS"),
            ("max_constraints", MAX_WORLD_CONSTRAINTS, "MAX_WORLD_CONSTRAINTS"),
        ):
            value = getattr(self, name)
            if type(value) is not int:
                raise RaconTypeError(
                    f"WorldConfig.{name} must be a whole number, got {value!r:.40} ({type(value).__name__})"
                )
            if value <= 0:
                raise RaconError(f"WorldConfig.{name} must be > 0, got {brief_value(value)}")
            if value > high:
                raise RaconError(f"WorldConfig.{name} must be <= {high} ({limit}), got {brief_value(value)}")
        check_choice(self.solver, Solver, "WorldConfig.solver")
        for name, low in (("pd_gain_scale", 0.0), ("ground_tolerance", 0.0), ("min_root_height", -math.inf)):
            value = getattr(self, name)
            if not (
                isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value) and value >= low
            ):
                bound = "finite" if low == -math.inf else f"finite and >= {low:g}"
                raise RaconError(f"WorldConfig.{name} must be {bound}, got {value!r:.40}")

    @property
    def physics_dt(self) -> float:
        """Physics step [s]: one control period (1 / CONTROL_HZ) over ``substeps``."""
        return (1.0 / CONTROL_HZ) / self.substeps


def resolve_device(name: str) -> wp.context.Device:
    """The Warp device for ``name``, or ``ValueError`` naming the devices that exist."""
    try:
        return wp.get_device(name)
    except Exception:
        known = ", ".join(d.alias for d in wp.get_devices())
        raise RaconError(f"unknown device {name!r}; available: {known}") from None


@dataclass
class BuildTimes:
    build_s: float = 0.0
    """Model, solver and buffers [s], ``preload_s`` included."""
    preload_s: float = 0.0
    """The kernel modules of the build and the step compiled in parallel before the build
    (:func:`~racon_warp.warp_preload.preload_world_modules`, its throwaway world included) [s]."""
    preload_modules: int = 0
    """How many modules that preload loaded (compiled, or read from Warp's kernel cache)."""
    first_step_s: float = 0.0
    """Warm-up step and graph capture, i.e. kernel compilation [s], ``step_preload_s`` included."""
    step_preload_s: float = 0.0
    """The step's kernel modules loaded in parallel before the warm-up step
    (:func:`~racon_warp.warp_preload.preload_step_modules`): those the first preload could not name
    compile there [s]."""
    step_modules: int = 0
    """How many modules that step preload loaded (already loaded ones included)."""


class CharacterWorld:
    """``num_envs`` humanoids (one per Newton world), PD-controlled, on a ground plane, on
    ``device`` (a Warp device such as ``"cpu"`` or ``"cuda:0"``); see the module docstring for
    the views."""

    def __init__(self, config: WorldConfig, num_envs: int = 16, device: str = "cpu"):
        if not isinstance(num_envs, int) or isinstance(num_envs, bool) or num_envs <= 0:
            raise RaconError(f"num_envs must be a positive integer, got {num_envs!r}")
        dev = resolve_device(device)
        times = BuildTimes()
        t0 = time.perf_counter()
        if config.solver == "mujoco-warp":
            # a partial of module-level names, not a lambda: worker processes unpickle it
            dry_build = functools.partial(CharacterWorld._dry_build, config, str(dev))
            times.preload_modules, times.preload_s = preload_world_modules(dev, dry_build)
        self._build(config, num_envs, dev, times)
        self.times.build_s = time.perf_counter() - t0
        self._first_step()

    @staticmethod
    def _dry_build(config: WorldConfig, device) -> None:
        """Build and step a throwaway world of two characters: run inside
        ``warp_preload._launches_recorded``, it names the kernel modules a world's build and steps
        load (two, not one: some of MuJoCo-Warp's per-model kernels depend on whether the model's
        arrays are per world)."""
        world = CharacterWorld.__new__(CharacterWorld)
        world._build(config, 2, wp.get_device(device), BuildTimes())
        world._simulate()

    def _build(self, config: WorldConfig, num_envs: int, device, times: BuildTimes) -> None:
        """Model, solver, state and buffers of ``num_envs`` characters, observed once."""
        import newton  # heavy: keep `import racon_warp` light

        self.config = config
        self.num_envs = n = num_envs
        """Number of characters N."""
        self.device = device
        asset = str(ASSET_PATH) if config.asset is None else config.asset
        self.skeleton = load_skeleton(asset)
        self.times = times

        character = newton.ModelBuilder()
        character.add_mjcf(asset, floating=True, enable_self_collisions=False)
        self._check_articulation(character)
        if config.pd_gain_scale != 1.0:
            character.joint_target_ke = [k * config.pd_gain_scale for k in character.joint_target_ke]
            character.joint_target_kd = [k * config.pd_gain_scale for k in character.joint_target_kd]
        self.coords_per_env = character.joint_coord_count
        self.dofs_per_env = character.joint_dof_count
        self.bodies_per_env = character.body_count
        support = self._support_points(character)

        scene = newton.ModelBuilder()
        scene.replicate(character, n)
        scene.add_ground_plane()
        self.model = scene.finalize(device=self.device)
        self.solver = self._make_solver(newton)
        self.state_0 = self.model.state()
        self.state_1 = self.model.state()
        self.control = self.model.control()
        self.contacts = None
        if config.solver != "mujoco-warp":
            self.collision_pipeline = newton.CollisionPipeline(self.model)
            self.contacts = self.collision_pipeline.contacts()
        newton.eval_fk(self.model, self.model.joint_q, self.model.joint_qd, self.state_0)

        d = self.device
        self._points = kernels.SupportPoints()
        self._points.body = wp.array(support[0], dtype=wp.int32, device=d)
        self._points.local = wp.array(support[1], dtype=wp.vec3, device=d)
        self._points.radius = wp.array(support[2], dtype=float, device=d)
        self._points.contact_class = wp.array(support[3], dtype=wp.int32, device=d)
        self._body_com = self.model.body_com.reshape((n, self.bodies_per_env))
        self._pelvis_com = wp.vec3(character.body_com[0])
        self._body_lin_vel = wp.zeros((n, self.bodies_per_env), dtype=wp.vec3, device=d)
        self._terminated = wp.zeros(n, dtype=wp.int32, device=d)
        self._hands_allowed = wp.array(np.full(n, int(config.hands_may_touch), np.int32), dtype=wp.int32, device=d)
        self._touch_mask = wp.zeros(n, dtype=wp.int32, device=d)
        self._overflow = wp.zeros(n, dtype=wp.int32, device=d)
        data = getattr(self.solver, "mjw_data", None)
        # the other solvers have fixed capacities of their own: nothing to collect
        self._solver_overflow = data.overflow if data is not None else None
        self._reset_mask = wp.zeros(n, dtype=wp.int32, device=d)
        self._env_mask = wp.zeros(n, dtype=wp.bool, device=d)
        self._new_q = wp.zeros((n, self.coords_per_env), dtype=float, device=d)
        self._new_qd = wp.zeros((n, self.dofs_per_env), dtype=float, device=d)
        self._substeps = self._substep_states()
        self._make_views()
        self.targets.copy_(self.dof_pos)
        self._observe()

    def _first_step(self) -> None:
        """Warm-up step (and graph capture): compiles or loads what the preloads left."""
        config, n = self.config, self.num_envs
        self.graph = None
        t0 = time.perf_counter()
        if config.solver == "mujoco-warp":
            # the per-model kernels that the throwaway world of the preload could not name
            self.times.step_modules, self.times.step_preload_s = preload_step_modules(self._simulate)
        # Warm-up compiles every kernel outside any capture; it and the capture advance the
        # initial state by up to two control steps, so callers reset before use.
        self._simulate()
        if self.device.is_cuda and config.capture_graph:
            with wp.ScopedCapture(device=self.device) as capture:
                self._simulate()
            self.graph = capture.graph
        wp.synchronize_device(self.device)
        self.times.first_step_s = time.perf_counter() - t0
        log.info(
            "world of %d character%s on %s (%s): built in %.1f s (%d modules preloaded in %.1f s), first step %.1f s (%d step modules "
            "preloaded in %.1f s), CUDA graph %s",
            n, "" if n == 1 else "s", self.device, config.solver, self.times.build_s, self.times.preload_modules, self.times.preload_s, self.times.first_step_s,
            self.times.step_modules, self.times.step_preload_s, self.graph is not None,
        )  # fmt: skip

    # -- construction helpers -------------------------------------------------------------
    def _check_articulation(self, character) -> None:
        names = tuple(label.rsplit("/", 1)[-1] for label in character.body_label)
        if names != self.skeleton.body_names:
            raise RaconError(f"Newton body order {names} differs from the skeleton order {self.skeleton.body_names}")
        if character.joint_dof_count != 6 + self.skeleton.num_dofs:
            raise RaconError(f"expected {6 + self.skeleton.num_dofs} DoF, Newton built {character.joint_dof_count}")

    def _support_points(self, character):
        """Points (body, local position, radius, contact class) whose swept spheres cover every
        collision shape; the class is a ``kernels.CONTACT_*`` constant."""
        import newton

        def contact_class(body: str) -> int:
            if body in FOOT_BODIES:
                return kernels.CONTACT_ALLOWED
            return kernels.CONTACT_HAND if body in HAND_BODIES else kernels.CONTACT_FORBIDDEN

        bodies, points, radii, classes = [], [], [], []
        for s, b in enumerate(character.shape_body):
            if b < 0:
                continue
            tf = character.shape_transform[s]
            scale = np.array(character.shape_scale[s], dtype=np.float64)
            kind = character.shape_type[s]
            if kind == newton.GeoType.SPHERE:
                local, r = [np.zeros(3)], scale[0]
            elif kind == newton.GeoType.CAPSULE:
                local, r = [np.array([0, 0, -scale[1]]), np.array([0, 0, scale[1]])], scale[0]
            elif kind == newton.GeoType.BOX:
                local = [np.array([sx, sy, sz]) * scale for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
                r = 0.0
            else:
                raise RaconError(f"unsupported collision shape type {kind} on body {b}")
            for p in local:
                bodies.append(b)
                points.append(np.array(wp.transform_point(tf, wp.vec3(*p))))
                radii.append(r)
                classes.append(contact_class(self.skeleton.body_names[b]))
        return (
            np.array(bodies, np.int32),
            np.array(points, np.float32),
            np.array(radii, np.float32),
            np.array(classes, np.int32),
        )

    def _make_solver(self, newton):
        kind = self.config.solver
        if kind == "mujoco-warp":
            c = self.config
            return newton.solvers.SolverMuJoCo(
                self.model, use_mujoco_cpu=False, njmax=c.max_constraints, nconmax=c.max_contacts
            )
        if kind == "featherstone":
            return newton.solvers.SolverFeatherstone(self.model)
        return newton.solvers.SolverXPBD(self.model)

    def _make_views(self) -> None:
        n, nb, nc, nd = self.num_envs, self.bodies_per_env, self.coords_per_env, self.dofs_per_env
        self._joint_q = self.state_0.joint_q.reshape((n, nc))
        self._joint_qd = self.state_0.joint_qd.reshape((n, nd))
        self._body_q = self.state_0.body_q.reshape((n, nb))
        self._body_qd = self.state_0.body_qd.reshape((n, nb))
        q = wp.to_torch(self._joint_q)
        qd = wp.to_torch(self._joint_qd)
        body_q = wp.to_torch(self.state_0.body_q).view(n, nb, 7)
        body_qd = wp.to_torch(self.state_0.body_qd).view(n, nb, 6)
        self.root_pos, self.root_rot, self.dof_pos = q[:, 0:3], q[:, 3:7], q[:, 7:]
        self.root_ang_vel, self.dof_vel = qd[:, 3:6], qd[:, 6:]
        self.body_pos, self.body_rot = body_q[..., 0:3], body_q[..., 3:7]
        self.body_lin_vel, self.body_ang_vel = wp.to_torch(self._body_lin_vel), body_qd[..., 3:6]
        self.root_lin_vel = self.body_lin_vel[:, 0]  # the pelvis is body 0 and the root joint's child
        self.targets = wp.to_torch(self.control.joint_target_q).view(n, nc)[:, 7:]
        self.terminated = wp.to_torch(self._terminated)
        self.hands_allowed = wp.to_torch(self._hands_allowed)
        """(N,) int32, 1 where the hands may touch the ground without terminating (per world,
        e.g. from the contact rule of the motion database a character follows); read every step."""
        self.touch_mask = wp.to_torch(self._touch_mask)
        """(N,) int32, bit b set where body b touches the ground."""

    # -- stepping ---------------------------------------------------------------------------
    def _substep_states(self) -> list:
        """(in, out) states of each substep. The last one writes ``state_0``, the buffers the views
        point to, without a copy: two states alternate for an even count, an odd count >= 3 runs
        through a third; a single substep copies its result back."""
        k = self.config.substeps
        states = [self.state_0, self.state_1]
        if k % 2 == 0:
            order = [0, 1] * (k // 2) + [0]
        elif k == 1:
            order = [0, 1]
        else:
            states.append(self.model.state())
            order = [0] + [1, 2] * (k // 2) + [0]
        return [(states[a], states[b]) for a, b in zip(order[:-1], order[1:])]

    def _simulate(self) -> None:
        dt = self.config.physics_dt
        for state_in, state_out in self._substeps:
            state_in.clear_forces()
            if self.contacts is not None:
                self.collision_pipeline.collide(state_in, self.contacts)
            self.solver.step(state_in, state_out, self.control, self.contacts, dt)
            if self._solver_overflow is not None:
                # MuJoCo-Warp clears its overflow flags at the start of every substep
                wp.launch(
                    kernels.collect_overflow_kernel,
                    dim=self.num_envs,
                    inputs=[self._solver_overflow],
                    outputs=[self._overflow],
                    device=self.device,
                )
        if self._substeps[-1][1] is not self.state_0:
            self.state_0.assign(self.state_1)
        self._observe()

    def _observe(self) -> None:
        """Termination flags, ground contacts and origin velocities of the current state."""
        c = self.config
        wp.launch(
            kernels.observe_kernel,
            dim=self.num_envs,
            inputs=[
                self._body_q,
                self._body_qd,
                self._body_com,
                self._points,
                self._hands_allowed,
                c.ground_tolerance,
                c.min_root_height,
            ],
            outputs=[self._terminated, self._touch_mask, self._body_lin_vel],
            device=self.device,
        )

    def overflowed_worlds(self) -> torch.Tensor:
        """() int64 on the device: worlds whose solver capacity overflowed (MuJoCo-Warp's ``njmax``
        constraint rows, ``nconmax`` contacts and the like) in any substep since the last call,
        i.e. whose physics dropped constraints or contacts; the call starts the next count. No
        host read: the caller reads it with its other statistics."""
        flags = wp.to_torch(self._overflow)
        count = (flags != 0).sum()
        flags.zero_()
        return count

    def step(self) -> None:
        """Advance one control period with the PD targets in :attr:`targets`. Inside a caller's
        graph capture (the environment's whole-step graph) the substeps are captured there,
        since a graph cannot be launched into a capturing stream."""
        if self.graph is not None and not wp.get_stream(self.device).is_capturing:
            wp.capture_launch(self.graph)
        else:
            self._simulate()

    # -- state for exact resumption -----------------------------------------------------------
    def _state_arrays(self) -> dict:
        arrays = {
            "joint_q": self.state_0.joint_q, "joint_qd": self.state_0.joint_qd, "body_q": self.state_0.body_q,
            "body_qd": self.state_0.body_qd, "targets": self.control.joint_target_q, "hands_allowed": self._hands_allowed,
            "terminated": self._terminated, "touch_mask": self._touch_mask,
        }  # fmt: skip
        if self.config.solver == "mujoco-warp":
            arrays["qacc_warmstart"] = self.solver.mjw_data.qacc_warmstart
        return arrays

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Copies of everything that determines the next steps (state, PD targets, contact rules,
        the solver's warm start), for a checkpoint that resumes exactly."""
        return arrays_state(self._state_arrays())

    def check_state_dict(self, state, what: str = "world") -> None:
        """``ValueError`` naming the key ``what.<name>`` unless ``state`` holds every array of
        :meth:`state_dict` in this world's shape and dtype (values are the caller's to check)."""
        check_arrays_state(self._state_arrays(), state, what)

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Put back :meth:`state_dict` in place (views and captured graphs stay valid)."""
        load_arrays_state(self._state_arrays(), state, "world")
        wp.launch(
            kernels.origin_velocity_kernel,
            dim=(self.num_envs, self.bodies_per_env),
            inputs=[self._body_q, self._body_qd, self._body_com],
            outputs=[self._body_lin_vel],
            device=self.device,
        )

    # -- resets -----------------------------------------------------------------------------
    def reset(
        self,
        envs: torch.Tensor,
        root_pos: torch.Tensor,
        root_rot: torch.Tensor,
        dof_pos: torch.Tensor,
        root_lin_vel: torch.Tensor | None = None,
        root_ang_vel: torch.Tensor | None = None,
        dof_vel: torch.Tensor | None = None,
    ) -> None:
        """Put some worlds into the given state; the others are untouched.

        ``envs`` is either (K,) integer world ids, with (K, ...) state tensors, or an (N,) bool
        mask, with full (N, ...) state tensors whose unmasked rows are ignored (no index list, so
        no host synchronisation at all). root_pos (K, 3) [m]; root_rot (K, 4) xyzw; dof_pos
        (K, 28) [rad]; root_lin_vel (K, 3) [m/s] of the pelvis *origin*, the convention of the
        views; root_ang_vel (K, 3) [rad/s]; dof_vel (K, 28) [rad/s]; all world frame, zeros where
        omitted. The PD targets of the reset worlds are set to dof_pos.
        """
        dev, n = self.targets.device, self.num_envs
        if envs.dtype == torch.bool:
            if tuple(envs.shape) != (n,):
                raise RaconError(f"reset: a mask must have shape ({n},), got {tuple(envs.shape)}")
            k, rows, mask = n, slice(None), envs.to(device=dev)
        else:
            rows = envs.to(device=dev, dtype=torch.long)
            k = rows.shape[0]
            mask = torch.zeros(n, dtype=torch.bool, device=dev)
            mask[rows] = True
        self._check_state_shapes(k, root_pos, root_rot, dof_pos, root_lin_vel, root_ang_vel, dof_vel)
        self._stage(rows, mask, root_pos, root_rot, dof_pos, root_lin_vel, root_ang_vel, dof_vel)

    def _check_state_shapes(self, k, root_pos, root_rot, dof_pos, root_lin_vel, root_ang_vel, dof_vel) -> None:
        nd = self.skeleton.num_dofs
        for name, value, width in (
            ("root_pos", root_pos, 3),
            ("root_rot", root_rot, 4),
            ("dof_pos", dof_pos, nd),
            ("root_lin_vel", root_lin_vel, 3),
            ("root_ang_vel", root_ang_vel, 3),
            ("dof_vel", dof_vel, nd),
        ):
            if value is not None and tuple(value.shape) != (k, width):
                raise RaconError(f"reset: {name} must have shape ({k}, {width}), got {tuple(value.shape)}")

    def _stage(self, rows, mask, root_pos, root_rot, dof_pos, root_lin_vel, root_ang_vel, dof_vel) -> None:
        """Write the new state into the staging rows ``rows``, then apply it where ``mask``."""
        new_q = wp.to_torch(self._new_q)
        new_qd = wp.to_torch(self._new_qd)
        k = root_pos.shape[0]
        nd = self.skeleton.num_dofs
        rot = torch.nn.functional.normalize(root_rot.to(new_q), dim=-1)
        new_q[rows] = torch.cat([root_pos.to(new_q), rot, dof_pos.to(new_q)], dim=-1)
        zeros3 = torch.zeros(k, 3, device=new_q.device)
        new_qd[rows] = torch.cat(
            [
                zeros3 if root_lin_vel is None else root_lin_vel.to(new_q),
                zeros3 if root_ang_vel is None else root_ang_vel.to(new_q),
                torch.zeros(k, nd, device=new_q.device) if dof_vel is None else dof_vel.to(new_q),
            ],
            dim=-1,
        )
        wp.to_torch(self._reset_mask).copy_(mask.to(torch.int32))
        self.targets.copy_(torch.where(mask[:, None], new_q[:, 7:], self.targets))
        if self.config.solver == "mujoco-warp":
            # the solver warm-starts from its last accelerations: a reset world starts cold, so
            # that a world that went non-finite recovers at its reset
            warm = wp.to_torch(self.solver.mjw_data.qacc_warmstart)
            warm.masked_fill_(mask[:, None], 0.0)
        self._apply_reset()

    def _apply_reset(self) -> None:
        import newton

        wp.launch(
            kernels.masked_reset_kernel,
            dim=(self.num_envs, max(self.coords_per_env, self.dofs_per_env)),
            inputs=[self._reset_mask, self._new_q, self._new_qd, self._pelvis_com],
            outputs=[self._joint_q, self._joint_qd, self._env_mask],
            device=self.device,
        )
        newton.eval_fk(self.model, self.state_0.joint_q, self.state_0.joint_qd, self.state_0, mask=self._env_mask)
        self._observe()

    def rest_pose(self, num: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(root_pos, root_rot, dof_pos) of ``num`` characters standing at the origin, feet on z = 0."""
        dev = self.targets.device
        root_pos = torch.zeros(num, 3, device=dev)
        root_pos[:, 2] = self.skeleton.rest_root_height
        root_rot = torch.zeros(num, 4, device=dev)
        root_rot[:, 3] = 1.0
        return root_pos, root_rot, torch.zeros(num, self.skeleton.num_dofs, device=dev)
