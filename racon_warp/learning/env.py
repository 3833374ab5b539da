"""The RACon training environment: simulation, retrieval, goals, features and rewards together.

One control step (30 Hz) of :class:`RaconEnv`: PD targets from the controller's action (residual
on the reference s_retr(t+1), or absolute for AMP) -> physics -> features of s_t+1 -> rewards
(r_g, r_ref, r~_g and r_prior from the discriminator on (s_t, s_t+1, s~_t+2)) -> termination and
time-outs -> reference stepping -> reference-state resets of finished environments.

Retriever decisions happen every ``interval`` control steps (the clip length minus one, 14),
synchronously in all environments; new commands are drawn only at decisions, so a goal change
always meets a retrieval event. An environment reset between decisions starts on the clip its
reference-state initialisation came from.
"""

from __future__ import annotations

import torch
import warp as wp
from tensordict import TensorDict

from ..motion.database import MotionDatabase
from ..motion.features import FEATURE_DIM, retrieval_features
from ..retrieval import RetrievalEnv
from ..sim import CharacterWorld, WorldConfig
from ..sim.commands import Commands
from .configs import TrainConfig
from .features import FeatureLayout, FrameTable, StateFeatures
from .reference import heading_inverse, quat_rotate
from .rewards import Rewards


def _yaw(q: torch.Tensor) -> torch.Tensor:
    x, y, z, w = q.unbind(-1)
    return torch.atan2(2 * (x * y + z * w), 1 - 2 * (y * y + z * z))


class RaconEnv:
    def __init__(self, config: TrainConfig, databases: dict[str, MotionDatabase], num_envs: int, device: str = "cpu", seed: int = 0):
        self.config = config
        self.num_envs = num_envs
        self.device = wp.get_device(device)
        self.torch_device = wp.device_to_torch(self.device)
        self.databases = databases
        self.train_db_names = tuple(databases)
        layout = FeatureLayout.for_skeleton()
        for name, db in databases.items():
            layout.check_compatible(FeatureLayout(layout.names, db.skeleton), f"database {name!r}")
        hands = config.hands_may_touch if config.hands_may_touch is not None else any("cartwheel" in n for n in databases)
        self.world = CharacterWorld(WorldConfig(num_envs=num_envs, device=str(self.device), substeps=config.substeps, hands_may_touch=hands))
        self.retrieval = RetrievalEnv(databases, num_envs, str(self.device))
        self.interval = self.retrieval.clip_frames - 1
        if config.steps_per_iteration % self.interval:
            raise ValueError(f"TrainConfig.steps_per_iteration ({config.steps_per_iteration}) must be a multiple of the retrieval interval {self.interval}")
        self.max_episode_length = int(round(config.episode_s * 30.0))
        self.features_now = StateFeatures(num_envs, self.device)
        self.features_next = StateFeatures(num_envs, self.device)
        self.features_ref1 = StateFeatures(num_envs, self.device)
        self.features_ref2 = StateFeatures(num_envs, self.device)
        self.state_dim = layout.dim
        self.rewards = Rewards(num_envs, config.rewards, self.device)
        self.commands = Commands(num_envs, config.commands, self.torch_device, seed=seed + 1)
        self.generator = torch.Generator(device=self.torch_device).manual_seed(seed)
        self.key_ids = torch.as_tensor(self.world.skeleton.key_body_ids, dtype=torch.long, device=self.torch_device)
        self.pelvis_com = torch.tensor(self.world.pelvis_com, device=self.torch_device)
        self.episode_length = torch.zeros(num_envs, dtype=torch.long, device=self.torch_device)
        self.num_actions = self.world.skeleton.num_dofs
        self.num_retriever_actions = FEATURE_DIM
        self.disc_history = config.discriminator.history if config.discriminator else 0
        self._table = FrameTable.build(databases.values(), self.device)
        fixed = config.fixed_weights or (1.0,) * FEATURE_DIM
        if len(fixed) != FEATURE_DIM:
            raise ValueError(f"TrainConfig.fixed_weights must have {FEATURE_DIM} entries, got {len(fixed)}")
        self.fixed_weights = torch.tensor(fixed, device=self.torch_device).expand(num_envs, FEATURE_DIM).contiguous()
        self.last_weights = self.fixed_weights.clone()
        self.reset(torch.ones(num_envs, dtype=torch.bool, device=self.torch_device))
        self.commands.resample(torch.ones(num_envs, dtype=torch.bool, device=self.torch_device))

    # -- resets ---------------------------------------------------------------------------
    def reset(self, mask: torch.Tensor) -> None:
        """Reference-state initialisation of the masked environments from a random clip of a
        random training database, placed at their current horizontal position."""
        n, dev, g = self.num_envs, self.torch_device, self.generator
        t = self._table
        db = torch.randint(0, len(self.train_db_names), (n,), device=dev, generator=g)
        clip = (torch.rand(n, device=dev, generator=g) * t.db_clip_count[db]).long()
        f = t.at(t.clip_start[t.db_clip_offset[db] + clip])
        # keep each character where it is on the ground plane; take the clip's height and heading
        root_pos = f["root_pos"].clone()
        root_pos[:, :2] = self.world.root_pos[:, :2]
        self.world.reset_where(mask, root_pos, f["root_rot"], f["dofs"], f["root_lin_vel"], f["root_ang_vel"], f["dof_vel"])
        self.retrieval.start_clips(mask.to(torch.int32), db, clip, root_pos, f["root_rot"])
        self.episode_length = torch.where(mask, torch.zeros_like(self.episode_length), self.episode_length)

    def _root_origin_velocity(self) -> torch.Tensor:
        w = self.world.root_ang_vel
        return self.world.root_lin_vel - torch.cross(w, quat_rotate(self.world.root_rot, self.pelvis_com.expand_as(w)), dim=-1)

    # -- observations -----------------------------------------------------------------------
    def raw_query(self) -> torch.Tensor:
        """Retrieval features of the characters, with the command velocity as the clip mean."""
        w = self.world
        mean_vel = self.commands.direction * self.commands.speed[:, None]
        return retrieval_features(w.root_pos, w.root_rot, self._root_origin_velocity(), w.root_ang_vel, w.body_pos[:, self.key_ids], mean_vel)

    def _reference_relative(self) -> torch.Tensor:
        """Reference s_retr(t+1) root relative to the character: position (3) in the character's
        heading frame [m] and heading difference (cos, sin)."""
        h = heading_inverse(self.world.root_rot)
        rel = quat_rotate(h, self.retrieval.ref_root_pos[1] - self.world.root_pos)
        d = _yaw(self.retrieval.ref_root_rot[1]) - _yaw(self.world.root_rot)
        return torch.cat([rel, torch.cos(d)[:, None], torch.sin(d)[:, None]], dim=1)

    def controller_obs(self) -> TensorDict:
        s = self.features_now.from_world(self.world)
        goal = self.commands.heading_frame(self.world.root_rot)
        parts = [s, goal]
        if self.config.use_retrieval:
            parts += [self.features_ref1.from_reference(self.retrieval, 1), self._reference_relative()]
        return TensorDict({"policy": torch.cat(parts, dim=1).clone()}, batch_size=[self.num_envs])

    def retriever_obs(self) -> TensorDict:
        s = self.features_now.from_world(self.world)
        goal = self.commands.heading_frame(self.world.root_rot)
        return TensorDict({"policy": torch.cat([s, goal, self.raw_query()], dim=1).clone()}, batch_size=[self.num_envs])

    # -- decisions and steps --------------------------------------------------------------------
    def decide(self, retriever_actions: torch.Tensor | None) -> None:
        """A retriever decision: new commands where due, then retrieval for every environment.
        ``retriever_actions`` (N, 21) are log-weights (None: the configuration's fixed weights)."""
        self.commands.on_decision()
        weights = self.fixed_weights if retriever_actions is None else torch.exp(retriever_actions.clamp(-6.0, 6.0))
        self.last_weights = weights
        ones = torch.ones(self.num_envs, dtype=torch.int32, device=self.torch_device)
        self.retrieval.retrieve(self.raw_query(), weights, ones, self.world.root_pos, self.world.root_rot)

    def step(self, actions: torch.Tensor, discriminator=None) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        """One control step. Returns (controller obs, controller reward, dones, extras); extras
        holds ``time_outs``, ``retriever_reward``, ``disc_sample``, ``terminated``,
        ``episode_length`` (steps, before resets) and per-term ``log`` means."""
        cfg = self.config
        w, r = self.world, self.retrieval
        s_t = self.features_now.from_world(w).clone()
        s_ref2 = self.features_ref2.from_reference(r, 2).clone() if self.disc_history == 3 else None
        if cfg.residual_actions and cfg.use_retrieval:
            w.targets.copy_(r.ref_dofs[1] + cfg.action_scale * actions)
        else:
            w.targets.copy_(cfg.action_scale * actions)
        w.step()
        s_next = self.features_next.from_world(w)
        vel = self._root_origin_velocity()
        rw = self.rewards
        rw.goal(vel.contiguous(), self.commands.direction.contiguous(), self.commands.speed.contiguous(), "r_g")
        rw.goal(r.ref_root_lin_vel[1], self.commands.direction.contiguous(), self.commands.speed.contiguous(), "r_g_retr")
        if cfg.use_retrieval:
            rw.reference(w.root_pos, w.root_rot, w.root_ang_vel, w.body_pos, w.dof_pos, r.ref_root_pos[1], r.ref_root_rot[1], r.ref_root_ang_vel[1], r.ref_body_pos[1], r.ref_dofs[1])
        sample = None
        if discriminator is not None:
            sample = torch.cat([s_t, s_next] + ([s_ref2] if self.disc_history == 3 else []), dim=1)
            with torch.no_grad():
                rw.prior(discriminator(sample))
        reward = rw.controller().clone()
        retriever_reward = rw.retriever().clone()
        self.episode_length += 1
        terminated = w.terminated.bool()
        time_outs = (self.episode_length >= self.max_episode_length) & ~terminated
        dones = terminated | time_outs
        log = {k: v.mean() for k, v in rw.terms.items()}
        lengths = self.episode_length.clone()
        r.step()
        self.reset(dones)
        extras = {
            "time_outs": time_outs.float(), "retriever_reward": retriever_reward, "disc_sample": sample, "log": log,
            "terminated": terminated, "episode_length": lengths,
        }  # fmt: skip
        return self.controller_obs(), reward, dones, extras
