"""The RACon training environment: simulation, retrieval, commands, features and rewards together.

The environment is stepped and never calls out (rsl-rl's ``VecEnv``): a learner drives one
control step (30 Hz) in this order, so that every policy acts on what it is scored on:

1. at a retriever decision (every ``interval`` = 14 steps): :meth:`RaconEnv.decision_obs` redraws
   expired commands and returns the retriever observation of the new goal; the learner's
   retriever turns it into log-weights, and one call, :meth:`RaconEnv.retrieve`, retrieves and
   stitches the next clip with them (None: the configuration's fixed weights);
2. the controller observes :meth:`controller_obs` (the reference s_retr(t+1) of the clip just
   retrieved) and acts;
3. :meth:`step`: PD targets (residual on s_retr(t+1), clamped to the joint limits) -> physics ->
   goal and reference rewards (the task terms) -> termination (per-database contact rules) and
   time-outs -> reference stepping -> reference-state resets of finished environments (which
   redraw their command and database). It returns the observation groups the learners read
   (controller, retriever, discriminator) and the task terms; the learned rewards (the
   discriminator's prior, ASE's mutual information) and the sums paid to each policy are the
   learner's (:mod:`racon_warp.learning.rewards`).

Observation layouts (flat float32 vectors, written down once here):

- controller (177): state features s_t (84, :class:`~racon_warp.task.features.FeatureLayout`),
  goal (3: command direction in the heading frame, speed [m/s]), reference features s_retr(t+1)
  (84), reference root relative to the character (5: position in the heading frame [m], cos and
  sin of the heading difference), clip phase (1: frame of s_retr(t) in its clip / interval).
  The AMP baseline (no retrieval) has state and goal only (87); ASE's latent-conditioned
  controller (``controller_goal`` off, no retrieval) the state only (84), to which the runner
  appends the skill latent.
- retriever (109): state features (84), goal (3), raw retrieval query (21,
  :data:`~racon_warp.motion.features.FEATURE_NAMES`), time since the command changed (1) [s].
"""

from __future__ import annotations

import logging

import numpy as np
import torch
import warp as wp
from tensordict import TensorDict

from .. import quat_torch
from ..constants import CONTROL_HZ, SEED_OFFSET_COMMANDS
from ..errors import RaconError
from ..motion.database import MotionDatabase
from ..motion.features import FEATURE_DIM, retrieval_features
from ..retrieval import ReferenceClips
from ..sim.world import CharacterWorld
from ..snapshot import check_tensors_state, first_out_of_range
from . import kernels as env_kernels
from .commands import Commands
from .config import EnvConfig
from .features import FeatureLayout, StateFeatures
from .rewards import Rewards, term_means

log = logging.getLogger(__name__)

LOG_WEIGHT_BOUND = 6.0
"""Retriever actions are log-weights, clamped to +-this before exp (weights in [e^-6, e^6])."""
RESET_UNIFORMS = 2 + Commands.NUM_UNIFORMS
"""Uniform draws per environment and reset: database, clip, then the new command's."""

OBS_GROUPS = ("controller", "retriever", "discriminator")
"""The observation groups of :meth:`RaconEnv.step`'s TensorDict (their layouts: the module docstring)."""


class RaconEnv:
    """N characters with retrieval, commands and rewards on one device (see the module docstring).

    ``databases`` maps names to training databases (assigned to environments at reset with the
    config's ``databases.weights``); ``key_stats`` (mean, std) (21,) fixes the retrieval
    normalisation (a checkpoint's), None computes it from ``databases``; ``capture_step`` replays
    the whole control step as one CUDA graph (CUDA only, see :class:`_StepGraph`).

    The contract with a learner (as rsl-rl's ``VecEnv``; the environment never calls out):
    :meth:`controller_obs` (N, 177) and :meth:`decision_obs` (N, 109); :meth:`retrieve` with the
    retriever's (N, 21) log-weights at each decision; :meth:`step` (N, 28) actions -> (obs, task
    rewards, dones (N,) bool, extras), where obs holds the groups :data:`OBS_GROUPS` and the
    task rewards are the task terms {name: (N,)} of :class:`~racon_warp.task.rewards.Rewards`
    (logged means in ``extras["log"]``). Parts: :attr:`world` (:class:`CharacterWorld`,
    state views in the world frame), :attr:`retrieval` (:class:`ReferenceClips`, reference views),
    :attr:`commands` (:class:`Commands`). Clocks: :attr:`interval` control steps between
    retriever decisions (14), :attr:`max_episode_length` steps (300 at 10 s), :attr:`episode_length`
    (N,) steps so far.
    """

    def __init__(
        self, config: EnvConfig, databases: dict[str, MotionDatabase], num_envs: int, device: str = "cpu", seed: int = 0,
        key_stats: tuple[np.ndarray, np.ndarray] | None = None, capture_step: bool = False,
    ):  # fmt: skip
        self.config = config
        self.num_envs = num_envs
        self.device = wp.get_device(device)
        self.torch_device = dev = wp.device_to_torch(self.device)
        self.databases = databases
        self.train_db_names = tuple(databases)
        layout = FeatureLayout.for_skeleton()
        for name, db in databases.items():
            layout.check_compatible(FeatureLayout(layout.names, db.skeleton), f"database {name!r}")
        self.world = CharacterWorld(config.world, num_envs, str(self.device))
        self.retrieval = ReferenceClips(
            databases, num_envs, str(self.device), metric=config.retrieval.metric, key_stats=key_stats
        )
        self.interval = self.retrieval.clip_frames - 1
        self.max_episode_length = int(round(config.episode_s * CONTROL_HZ))
        # s_t (the observed state) and s_t+1 (after the physics, before resets) in buffers of
        # their own, so that both are valid for the discriminator sample; the reference has a third
        self.features_now = StateFeatures(num_envs, self.device)
        self.features_next = StateFeatures(num_envs, self.device)
        self.features_ref = StateFeatures(num_envs, self.device)
        self._goal = wp.zeros((num_envs, 3), dtype=float, device=self.device)
        self._reference = wp.zeros((num_envs, 6), dtype=float, device=self.device)
        self._goal_view, self._reference_view = wp.to_torch(self._goal), wp.to_torch(self._reference)
        self._state_features: torch.Tensor | None = None
        self._query: torch.Tensor | None = None
        self.state_dim = layout.dim
        self.rewards = Rewards(num_envs, config.rewards, self.device)
        weights = (
            torch.ones(len(databases))
            if config.databases.weights is None
            else torch.tensor(config.databases.weights, dtype=torch.float32)
        )
        self.database_probs = (weights / weights.sum()).to(dev)
        """(num_train_databases,) probability of each training database at reset (and in the demonstrations)."""
        self._database_cdf = torch.cumsum(self.database_probs, 0)
        # the float32 CDF may end just below 1: a draw past it takes the last database that has
        # a weight, never a trailing zero-weight one
        self._last_database = int(torch.nonzero(weights > 0).max())
        self._reset_uniform = torch.zeros(num_envs, RESET_UNIFORMS, device=dev)
        """The draws of one step's resets (database, clip, command), made before the step so that
        a captured step graph reads them like any input."""
        self.capture_step = bool(capture_step) and self.device.is_cuda
        """Capture the whole control step (physics, rewards, resets, observation) as one CUDA graph
        (CUDA only). Off by default here, on in ``racon train`` (``--capture-step``); its CUDA
        equality test is tests/task/test_step_graph.py. The physics substeps are a graph either way."""
        self._graph: _StepGraph | None = None
        self.commands_advanced = False
        """The coming decision's commands are drawn (:meth:`decision_obs` ran, :meth:`retrieve` has
        not yet): a checkpoint keeps it (``commands_advanced``), so that a resumed run draws them once."""
        self.commands = Commands(num_envs, config.commands, dev, seed=seed + SEED_OFFSET_COMMANDS)
        self.generator = torch.Generator(device=dev).manual_seed(seed)
        self.key_ids = torch.as_tensor(self.world.skeleton.key_body_ids, dtype=torch.long, device=dev)
        skel = self.world.skeleton
        self.dof_lower = torch.as_tensor(skel.dof_lower, device=dev)
        self.dof_upper = torch.as_tensor(skel.dof_upper, device=dev)
        self.episode_length = torch.zeros(num_envs, dtype=torch.long, device=dev)
        self.num_actions = skel.num_dofs
        self.num_retriever_actions = FEATURE_DIM
        self.disc_history = 3 if config.use_retrieval else 2
        """States per discriminator sample (the observation group ``discriminator``): (s_t, s_t+1,
        s~_t+2), or (s_t, s_t+1) without a reference; a discriminator of history 2 reads the first two."""
        self.fixed_weights = (
            torch.tensor(config.retrieval.weight_vector(), device=dev).expand(num_envs, FEATURE_DIM).contiguous()
        )
        self.last_weights = self.fixed_weights.clone()
        self.assigned_databases: torch.Tensor | None = None
        """(N,) fixed database index per environment (evaluation, play), or None: random at reset."""
        everyone = torch.ones(num_envs, dtype=torch.bool, device=dev)
        self.reset(everyone)
        if config.randomize_episode_start:
            self.episode_length.copy_(
                torch.randint(0, self.max_episode_length, (num_envs,), device=dev, generator=self.generator)
            )

    @property
    def table(self):
        """The motion table (:class:`~racon_warp.retrieval.table.FrameTable`) every part shares."""
        return self.retrieval.table

    @property
    def database_names(self) -> tuple[str, ...]:
        """Every database the retrieval table holds: the training ones, then plug-ins."""
        return self.retrieval.database_names

    @property
    def num_clips(self) -> int:
        """Clips in the retrieval table, of every database (global clip ids are 0..num_clips-1)."""
        return len(self.retrieval.clip_labels)

    @property
    def clip_frames(self) -> int:
        """Frames per retrieved clip (``interval + 1``)."""
        return self.retrieval.clip_frames

    @property
    def key_stats(self) -> tuple[np.ndarray, np.ndarray]:
        """The retrieval normalisation: mean and std (21,) of the query features (a checkpoint keeps them)."""
        return self.retrieval.key_mean, self.retrieval.key_std

    def add_database(self, name: str, db: MotionDatabase) -> None:
        """Add ``db`` to the retrieval table as a plug-in (play): retrievals may pick it from now on."""
        self.retrieval.add_database(name, db)

    def heading(self) -> torch.Tensor:
        """(N,) the characters' heading [rad]: yaw of the root about the world's up axis."""
        return quat_torch.yaw(self.world.root_rot)

    def check_faults(self) -> int:
        """Once per iteration (host reads): raise :class:`~racon_warp.retrieval.knn.RetrievalFault`
        if a search hit an empty database range; return the number of worlds whose physics
        dropped constraints or contacts since the last call (solver capacity overflow)."""
        self.retrieval.check_faults()
        overflowed = int(self.world.overflowed_worlds())
        if overflowed:
            c = self.world.config
            log.warning(
                "the physics of %d worlds dropped constraints or contacts (solver capacity overflow); "
                "raise env.world.max_constraints (now %d) or env.world.max_contacts (now %d)", overflowed, c.max_constraints, c.max_contacts,
            )  # fmt: skip
        return overflowed

    # -- resets ---------------------------------------------------------------------------
    def reset(self, mask: torch.Tensor, uniform: torch.Tensor | None = None) -> None:
        """Reference-state initialisation of the masked environments from a random clip of their
        database (random by ``database_probs``, or the assigned one), placed at their current
        horizontal position, with a new command. ``uniform`` (N, RESET_UNIFORMS) in [0, 1) are the
        draws (None: drawn from :attr:`generator`). Every state tensor is updated in place."""
        n, t = self.num_envs, self.retrieval.table
        u = (
            torch.rand((n, RESET_UNIFORMS), generator=self.generator, device=self.torch_device)
            if uniform is None
            else uniform
        )
        if self.assigned_databases is None:
            db = torch.searchsorted(self._database_cdf, u[:, 0].contiguous(), right=True).clamp_max(self._last_database)
        else:
            db = self.assigned_databases
        clip = t.random_clips(db, u[:, 1])
        f = t.at(t.clip_start[t.db_clip_offset[db] + clip])
        # keep each character where it is on the ground plane; take the clip's height and heading
        root_pos = f["root_pos"].clone()
        # (a faulted character's position is not finite: it restarts at the origin)
        root_pos[:, :2] = torch.nan_to_num(self.world.root_pos[:, :2], nan=0.0, posinf=0.0, neginf=0.0)
        self.world.reset(mask, root_pos, f["root_rot"], f["dofs"], f["root_lin_vel"], f["root_ang_vel"], f["dof_vel"])
        self.retrieval.start_clips(mask.to(torch.int32), db, clip, root_pos, f["root_rot"])
        self._apply_contact_rules(self.retrieval.database)
        self.episode_length.masked_fill_(mask, 0)
        self._refresh_command_table()
        self.commands.resample(mask, self.retrieval.database, quat_torch.yaw(f["root_rot"]), u[:, 2:])
        self._state_changed()

    def _state_changed(self) -> None:
        """The world or the commands changed: what observations share is computed anew."""
        self._state_features = None
        self._query = None

    def state_features(self) -> torch.Tensor:
        """(N, 84) state features s of the characters now (:class:`~racon_warp.task.features.FeatureLayout`),
        computed once per state and shared by the observations, the discriminator sample and the
        fault check. The tensor is a buffer that the next state's features do not overwrite."""
        if self._state_features is None:
            self._state_features = self.features_now.from_world(self.world)
        return self._state_features

    def _refresh_command_table(self) -> None:
        """Commands draw from the motion table, which a plug-in added at run time replaces."""
        if self.commands.table is not self.retrieval.table:
            self.commands.table = self.retrieval.table

    def _apply_contact_rules(self, database: torch.Tensor) -> None:
        self.world.hands_allowed.copy_(self.retrieval.database_hands[database.long()])

    def assign_databases(self, index: torch.Tensor) -> None:
        """Fix each environment's database ((N,) index into :attr:`database_names`) from its next
        retrieval or reset on (evaluation, play); resets no longer draw databases."""
        if index.shape != (self.num_envs,) or int(index.min()) < 0 or int(index.max()) >= len(self.database_names):
            raise RaconError(f"database index must be ({self.num_envs},) values in [0, {len(self.database_names)})")
        self.assigned_databases = index.to(device=self.torch_device, dtype=torch.long)
        self.retrieval.set_pending_databases(self.assigned_databases)

    def set_commands(self, direction: torch.Tensor, speed: torch.Tensor) -> None:
        """Hold explicit commands: ``direction`` (N, 2) world, ``speed`` (N,) [m/s]; no random
        commands are drawn afterwards (evaluation, play)."""
        self.commands.hold(direction, speed)
        self._state_changed()

    # -- state for exact resumption -----------------------------------------------------------
    def state_dict(self) -> dict:
        """The environment's full state (world, retrieval, commands, episode clocks, last
        weights): with the generators (:meth:`generators`), a resumed run continues exactly."""
        return {
            "world": self.world.state_dict(), "retrieval": self.retrieval.state_dict(), "commands": self.commands.state_dict(),
            "episode_length": self.episode_length.clone(), "last_weights": self.last_weights.clone(),
        }  # fmt: skip

    def check_state_dict(self, state) -> None:
        """``ValueError`` naming the key (``env.<part>.<name>``, as a checkpoint holds it) unless
        ``state`` fits this environment; nothing is loaded. An exact continuation needs the same
        environments: a state of another N is refused (resume with the checkpoint's
        ``--num-envs``, or from its compact form, which holds no environment state); so is any
        tensor of another shape or dtype, and any index or counter out of range of the databases
        and sizes in force now (:meth:`ReferenceClips.check_state_dict`)."""
        if not isinstance(state, dict):
            raise RaconError(f"key 'env' must be a dict, got {type(state).__name__}")
        lengths = state.get("episode_length")
        if isinstance(lengths, torch.Tensor) and lengths.dim() == 1 and len(lengths) != self.num_envs:
            raise RaconError(
                f"key 'env' holds the state of {len(lengths)} environments, this run has {self.num_envs}: resume with --num-envs "
                f"{len(lengths)}, or from the compact checkpoint (`racon export checkpoint`), which holds no environment state"
            )
        self.world.check_state_dict(state.get("world"), "env.world")
        self.retrieval.check_state_dict(state.get("retrieval"), "env.retrieval")
        self.commands.check_state_dict(state.get("commands"), "env.commands")
        check_tensors_state({"episode_length": self.episode_length, "last_weights": self.last_weights}, state, "env")
        i = first_out_of_range(lengths, 0, None)
        if i is not None:
            raise RaconError(
                f"key 'env.episode_length': environment {i} holds {int(lengths[i])}, a count of steps must be >= 0"
            )

    def load_state_dict(self, state: dict) -> None:
        """Put back :meth:`state_dict` (of a checkpoint) after :meth:`check_state_dict`."""
        self.check_state_dict(state)
        self.world.load_state_dict(state["world"])
        self.retrieval.load_state_dict(state["retrieval"])
        self.commands.load_state_dict(state["commands"])
        self.episode_length.copy_(state["episode_length"])
        self.last_weights = state["last_weights"].to(self.torch_device)
        self._state_changed()

    def generators(self) -> dict[str, torch.Generator]:
        """The environment's named random generators."""
        return {"env": self.generator, "commands": self.commands.generator}

    # -- observations -----------------------------------------------------------------------
    def raw_query(self) -> torch.Tensor:
        """Retrieval features (N, 21) of the characters, with the command velocity as the clip mean
        (computed once per state and command)."""
        if self._query is None:
            w = self.world
            mean_vel = self.commands.direction * self.commands.speed[:, None]
            self._query = retrieval_features(
                w.root_pos, w.root_rot, w.root_lin_vel, w.root_ang_vel, w.body_pos[:, self.key_ids], mean_vel
            )
        return self._query

    def goal_and_reference(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The goal (N, 3): command direction in the character's heading frame and speed [m/s];
        and the reference s_retr(t+1) relative to the character (N, 6): root position in the
        heading frame [m], cos and sin of the heading difference, clip phase (frame of s_retr(t) /
        interval). Buffers, overwritten by the next call."""
        w, r, c = self.world, self.retrieval, self.commands
        f = wp.from_torch
        wp.launch(
            env_kernels.goal_reference_obs_kernel,
            dim=self.num_envs,
            inputs=[
                f(w.root_pos, dtype=wp.vec3),
                f(w.root_rot, dtype=wp.quat),
                f(c.direction, dtype=wp.vec2),
                f(c.speed),
                f(r.ref_root_pos[1], dtype=wp.vec3),
                f(r.ref_root_rot[1], dtype=wp.quat),
                f(r.phase),
                float(self.interval),
            ],  # fmt: skip
            outputs=[self._goal, self._reference],
            device=self.device,
        )
        return self._goal_view, self._reference_view

    def controller_obs(self) -> torch.Tensor:
        """(N, 177) the controller observation now ((N, 87) without retrieval, (N, 84) without
        the goal: the module docstring's layout)."""
        s = self.state_features()
        goal, reference = self.goal_and_reference()
        parts = [s, goal] if self.config.controller_goal else [s]
        if self.config.use_retrieval:
            parts += [self.features_ref.from_reference(self.retrieval, 1), reference]
        return torch.cat(parts, dim=1)

    def retriever_obs(self) -> torch.Tensor:
        """(N, 109) the retriever observation now, with the commands as they are (see :meth:`decision_obs`)."""
        s = self.state_features()
        goal, _ = self.goal_and_reference()
        since = self.commands.seconds_since_change()[:, None]
        return torch.cat([s, goal, self.raw_query(), since], dim=1)

    # -- decisions and steps --------------------------------------------------------------------
    def _advance_commands(self) -> None:
        """Once per decision, before the high-level policy observes: redraw expired commands."""
        if self.commands_advanced:
            return
        self._refresh_command_table()
        self.commands.on_decision(self.retrieval.database, self.heading())
        self._query = None
        self.commands_advanced = True

    def decision_obs(self) -> torch.Tensor:
        """The retriever observation (N, 109) of the coming decision, with its commands drawn:
        asked again before :meth:`retrieve`, it shows the same goal (a learner's bootstrap at the
        end of a rollout, then that decision in the next)."""
        self._advance_commands()
        return self.retriever_obs()

    def retrieve(self, retriever_actions: torch.Tensor | None = None) -> torch.Tensor:
        """A retriever decision for every environment: the commands advance (unless
        :meth:`decision_obs` already drew them), then the next clip is retrieved with the weights
        exp(``retriever_actions``) (N, 21) log-weights, clamped to +-:data:`LOG_WEIGHT_BOUND`;
        None: the configuration's fixed weights) and stitched. Returns (N,) int32 the global id of
        each environment's new clip (a view of the retrieval state: read it before the next decision)."""
        self._advance_commands()
        self.commands_advanced = False
        if retriever_actions is None:
            weights = self.fixed_weights
        else:
            weights = torch.exp(retriever_actions.clamp(-LOG_WEIGHT_BOUND, LOG_WEIGHT_BOUND))
        self.last_weights = weights
        ones = torch.ones(self.num_envs, dtype=torch.int32, device=self.torch_device)
        # a faulted character's query is not finite until its reset: search with zeros instead
        query = torch.nan_to_num(self.raw_query(), nan=0.0, posinf=0.0, neginf=0.0)
        weights = torch.nan_to_num(weights, nan=1.0)
        self.retrieval.retrieve(query, weights, ones, self.world.root_pos, self.world.root_rot)
        self._apply_contact_rules(self.retrieval.database)
        return self.retrieval.clip

    def pd_targets(self, actions: torch.Tensor) -> torch.Tensor:
        """PD targets (N, 28) [rad] from controller actions (N, 28): residual on s_retr(t+1) (or
        absolute for the AMP baseline), times ``action_scale``, clamped to the joint limits."""
        cfg = self.config
        base = self.retrieval.ref_dofs[1] if (cfg.residual_actions and cfg.use_retrieval) else torch.zeros_like(actions)
        return torch.clamp(base + cfg.action_scale * actions, self.dof_lower, self.dof_upper)

    def step(
        self, actions: torch.Tensor, invalid: torch.Tensor | None = None
    ) -> tuple[TensorDict, dict[str, torch.Tensor], torch.Tensor, dict]:
        """One control step of (N, 28) controller actions. Returns (obs, task rewards, dones, extras):

        - obs, a TensorDict of the groups :data:`OBS_GROUPS`: ``controller`` (N, 177) after the
          resets, what the controller acts on next; ``retriever`` (N, 109) of the state the step
          reached, before resets (what a retriever bootstraps a time-out from); ``discriminator``
          (N, :attr:`disc_history` * 84) the step's sample (s_t, s_t+1[, s~_t+2]), before resets;
        - task rewards, {term: (N,)} of :attr:`Rewards.TERMS <racon_warp.task.rewards.Rewards.TERMS>`
          (unitless, as computed: the learner zeroes faulted steps when it pays them);
        - dones (N,) bool;
        - extras: ``time_outs`` (N,) float, ``terminated`` (N,) bool (a fall, ``fell``; a fault; or
          the reference lost, ``reference_far``, see :attr:`EnvConfig.reference_termination_m`;
          each (N,) bool), ``episode_length`` (N,) steps before resets, ``faulted`` (N,) bool (a
          non-finite action, state or reward, or ``invalid``: the episode ended and was reset),
          the pre-reset snapshots of :meth:`_snapshot`, and ``log``, the task terms' means over
          the environments that did not fault.

        ``invalid`` (N,) bool marks environments whose observation was not finite: they fault too.
        The step's random draws (its resets') are made first, here; with :attr:`capture_step` the
        rest replays as one CUDA graph (:class:`_StepGraph`), returning copies as the eager step
        does. Tensors of the eager step may be buffers that the next step overwrites: read them
        before it."""
        self._reset_uniform.uniform_(generator=self.generator)
        obs, task, dones, extras = self._physics_step(actions, invalid)
        extras["log"] = term_means(task, extras["faulted"])
        return obs, task, dones, extras

    def _physics_step(
        self, actions: torch.Tensor, invalid: torch.Tensor | None
    ) -> tuple[TensorDict, dict, torch.Tensor, dict]:
        """:meth:`_step`, eager or replayed from the step graph."""
        if not self.capture_step:
            return self._step(actions, invalid)
        graph = self._graph
        if graph is None or not graph.valid_for(self):
            # one eager step on a new configuration first: kernels load, buffers settle
            self._graph = _StepGraph(self)
            return self._step(actions, invalid)
        if graph.graph is None:
            try:
                graph.capture(self)
            except RuntimeError as e:  # an operation that cannot be captured: stay eager, say so once
                log.warning("the control step could not be captured as a CUDA graph (%s); stepping eagerly", e)
                self.capture_step, self._graph = False, None
                self._state_changed()  # the failed recording may have left caches it never computed
                return self._step(actions, invalid)
        return graph.replay(self, actions, invalid)

    def _step(self, actions: torch.Tensor, invalid: torch.Tensor | None) -> tuple[TensorDict, dict, torch.Tensor, dict]:
        """The control step with its task rewards, terminations and resets (eager, or recorded once
        into the step graph)."""
        w, r = self.world, self.retrieval
        s_t = self.state_features()
        s_ref2 = self.features_ref.from_reference(r, 2) if self.disc_history == 3 else None
        w.targets.copy_(self.pd_targets(actions))
        w.step()
        self._state_changed()
        self.commands.tick()
        rw, cmd = self.rewards, self.commands
        rw.goal(self.world.root_lin_vel.contiguous(), cmd.direction.contiguous(), cmd.speed.contiguous(), "r_g")
        rw.goal(r.ref_root_lin_vel[1], cmd.direction.contiguous(), cmd.speed.contiguous(), "r_g_retr")
        if self.config.use_retrieval:
            rw.reference(
                w.root_pos,
                w.root_rot,
                w.root_ang_vel,
                w.body_pos,
                w.dof_pos,
                r.ref_root_pos[1],
                r.ref_root_rot[1],
                r.ref_root_ang_vel[1],
                r.ref_body_pos[1],
                r.ref_dofs[1],
            )
        s_next = self._state_features = self.features_next.from_world(w)
        sample = torch.cat([s_t, s_next] + ([s_ref2] if s_ref2 is not None else []), dim=1)
        # fault flags, on the device: a non-finite action, state or reward ends the episode (no
        # bootstrap), the environment is reset, and the runner zeroes its rewards and counts it
        faulted = ~(
            torch.isfinite(actions).all(1) & torch.isfinite(s_next).all(1) & torch.isfinite(rw.controller_task())
        )
        if invalid is not None:
            faulted |= invalid
        self.episode_length += 1
        far = self.reference_far()
        fell = w.terminated.bool() & ~faulted
        terminated = fell | faulted | far
        time_outs = (self.episode_length >= self.max_episode_length) & ~terminated
        dones = terminated | time_outs
        extras = {
            "time_outs": time_outs.float(), "terminated": terminated, "faulted": faulted, "fell": fell, "reference_far": far,
            "episode_length": self.episode_length.clone(), **self._snapshot(),
        }  # fmt: skip
        terminal_retriever_obs = self.retriever_obs()
        r.step(refresh=False)  # the reset below refreshes the reference views once for everyone
        self.reset(dones, self._reset_uniform)
        extras["dones"] = dones
        obs = TensorDict(
            {"controller": self.controller_obs(), "retriever": terminal_retriever_obs, "discriminator": sample},
            batch_size=[self.num_envs],
        )
        return obs, dict(self.rewards.terms), dones, extras

    def reference_distance(self) -> torch.Tensor:
        """(N,) mean distance [m] of the characters' key bodies (hands, feet, head) to those of the
        reference s_retr(t+1), both in the world frame (the reference is stitched to the character
        at each retrieval, so this grows as the character drifts from it)."""
        ids = self.key_ids
        return torch.linalg.vector_norm(
            self.world.body_pos[:, ids] - self.retrieval.ref_body_pos[1][:, ids], dim=-1
        ).mean(1)

    def reference_far(self) -> torch.Tensor:
        """(N,) bool: the character is farther from its reference than ``reference_termination_m``
        (all False when it is 0 or there is no reference, as for the AMP baseline)."""
        limit = self.config.reference_termination_m
        if limit <= 0 or not self.config.use_retrieval:
            return torch.zeros(self.num_envs, dtype=torch.bool, device=self.torch_device)
        # a NaN distance (a faulted character) is not "far": the fault flag ends that episode
        return self.reference_distance() > limit

    def _snapshot(self) -> dict[str, torch.Tensor]:
        """Copies of the state before resets: ``root_pos`` (N, 3) [m], ``root_rot`` (N, 4) xyzw,
        ``root_lin_vel`` (N, 3) [m/s] (pelvis origin), ``body_pos`` (N, 15, 3) [m], ``body_rot`` (N, 15, 4),
        ``dofs`` (N, 28) [rad] (world frame) of the characters; ``ref_root_lin_vel``,
        ``ref_body_pos``, ``ref_body_rot`` of the reference s_retr(t+1) they tracked; ``database``
        (N,) of the retrieval and ``clip`` (N,), the clip's index within that database."""
        w, r = self.world, self.retrieval
        return {
            "root_pos": w.root_pos.clone(), "root_rot": w.root_rot.clone(), "root_lin_vel": w.root_lin_vel.clone(),
            "body_pos": w.body_pos.clone(), "body_rot": w.body_rot.clone(), "dofs": w.dof_pos.clone(),
            "ref_root_lin_vel": r.ref_root_lin_vel[1].clone(), "ref_body_pos": r.ref_body_pos[1].clone(),
            "ref_body_rot": r.ref_body_rot[1].clone(), "clip": r.clip.long() - self.table.db_clip_offset[r.database.long()], "database": r.database.clone().long(),
        }  # fmt: skip


class _StepGraph:
    """The environment's control step (:meth:`RaconEnv._step`) captured as one CUDA graph: torch
    and Warp work recorded on one stream, replayed with the step's inputs copied into static
    buffers. The step draws nothing at random inside (the resets' draws are an input) and
    updates every state tensor in place, so a replay does what the eager step does.

    A capture bakes in the tensors and host decisions of its moment; :meth:`valid_for` checks
    that they still hold (the same state tensors, motion table, command mode and database
    assignment), else the environment warms up and captures again.
    """

    def __init__(self, env: RaconEnv):
        self.key = self.key_of(env)
        # the motion tables whose pointers the graph bakes in, held (so that they stay alive) and
        # compared by identity
        self.tables = self.tables_of(env)
        self.graph: torch.cuda.CUDAGraph | None = None

    @staticmethod
    def key_of(env: RaconEnv) -> tuple:
        c = env.commands
        state = (env.episode_length, env._reset_uniform, c.direction, c.speed, c.countdown, c.steps_since_change)
        assigned = None if env.assigned_databases is None else env.assigned_databases.data_ptr()
        return (c.held, assigned, *(t.data_ptr() for t in state))

    @staticmethod
    def tables_of(env: RaconEnv) -> tuple:
        return env.commands.table, env.retrieval.table

    def valid_for(self, env: RaconEnv) -> bool:
        return self.key == self.key_of(env) and all(a is b for a, b in zip(self.tables, self.tables_of(env)))

    def capture(self, env: RaconEnv) -> None:
        dev = torch.device(env.torch_device)
        with torch.inference_mode(False):  # the inputs take copies in and out of inference mode alike
            self.actions = torch.zeros(env.num_envs, env.num_actions, device=dev)
            self.invalid = torch.zeros(env.num_envs, dtype=torch.bool, device=dev)
        env.state_features()  # s_t is read from features_now inside the graph
        graph = torch.cuda.CUDAGraph()
        stream = torch.cuda.Stream(device=dev)
        stream.wait_stream(torch.cuda.current_stream(dev))
        with torch.cuda.graph(graph, stream=stream, capture_error_mode="thread_local"):
            warp_stream = wp.stream_from_torch(stream)
            with wp.ScopedStream(warp_stream, sync_enter=False, sync_exit=False):
                wp.capture_begin(stream=warp_stream, external=True)
                try:
                    self.outputs = env._step(self.actions, self.invalid)
                finally:
                    wp.capture_end(stream=warp_stream)
        torch.cuda.current_stream(dev).wait_stream(stream)
        self.graph = graph

    def replay(
        self, env: RaconEnv, actions: torch.Tensor, invalid: torch.Tensor | None
    ) -> tuple[TensorDict, dict, torch.Tensor, dict]:
        env.state_features()  # the graph reads s_t from features_now
        self.actions.copy_(actions)
        if invalid is None:
            self.invalid.zero_()
        else:
            self.invalid.copy_(invalid)
        self.graph.replay()
        # the host side of the step's end, as after the eager step: the observation computed s
        env._state_features, env._query = env.features_now.features, None
        obs, task, dones, extras = self.outputs
        return obs.clone(), _cloned(task), dones.clone(), _cloned(extras)


def _cloned(x):
    """Copies of the tensors in a (nested) dict of step outputs, so that the next replay cannot
    overwrite what a caller keeps."""
    if isinstance(x, dict):
        return {k: _cloned(v) for k, v in x.items()}
    return x if x is None else x.clone()
