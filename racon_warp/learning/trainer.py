"""The hierarchical RACon trainer on rsl-rl: two PPO learners and a discriminator, one rollout loop.

It trains the networks of :class:`~.learners.Learners` (built by :func:`~.learners.build_learners`),
wrapping them in PPO algorithms with rollout storage and optimisers; playing them is
:class:`~.player.Player`'s.

- controller PPO (rsl-rl ``PPO``, ``MLPModel``, ``RolloutStorage``): a transition every control
  step, discount gamma (0.97), time-outs bootstrapped by rsl-rl;
- retriever PPO: a transition every retriever decision (every ``interval`` = 14 steps), whose
  reward is the discounted sum sum_k gamma^k r_retr(t + k) over the interval up to the first
  episode end, and whose discount is gamma ** interval (a semi-MDP with a fixed interval);
- discriminator: updated after each rollout from the replay buffer of policy samples and demo
  samples of the training databases.

ASE (``config.skills``, :mod:`.skills`) runs in the same loop: the controller reads a skill
latent after its observation, the discriminator's encoder head adds the mutual-information
reward, and the latents are drawn on ASE's schedule (pre-training, ``ase-llc``) or picked by the
learned policy in the retriever's place at its decisions (steering, ``ase``, with the controller
and the discriminator frozen: ``learn_controller`` off).

Distributed: with torch.distributed initialised (``torchrun``), each rank runs its own
environments and seeds; rsl-rl all-reduces both PPOs' gradients, the discriminator's gradients
are all-reduced the same way, and rank 0 logs and writes checkpoints.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from rsl_rl.algorithms import PPO
from rsl_rl.models import MLPModel
from rsl_rl.storage import RolloutStorage
from rsl_rl.utils import reduce_gradients_in_buckets
from tensordict import TensorDict

from ..constants import CONTROL_HZ, SEED_OFFSET_DEMO, SEED_OFFSET_REPLAY
from ..errors import RaconError, TrainingDivergedError
from ..limits import MEMORY_SHARE, check_memory, format_bytes
from ..task.env import RaconEnv
from ..task.rewards import term_means
from .checkpointer import Checkpointer
from .decisions import DecisionAccumulator
from .discriminator import DemoSampler, DiscriminatorTrainer
from .learners import Learners, policy_obs
from .logger import RunLogger, device_description
from .ppo import AuxiliaryLoss, SyncFreePPO
from .rewards import LEARNED_TERMS, StepRewards, mutual_information_reward, policy_rewards, prior_reward
from .skills import DiversityLoss
from .speed import SpeedConfig, make_adam, update_precision

log = logging.getLogger(__name__)

MAX_ROLLBACKS = 3
"""Consecutive non-finite iterations rolled back before training gives up."""


def _distributed() -> tuple[int, int, dict | None]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        rank, world = torch.distributed.get_rank(), torch.distributed.get_world_size()
        return (
            rank,
            world,
            {"global_rank": rank, "local_rank": int(os.environ.get("LOCAL_RANK", 0)), "world_size": world},
        )
    return 0, 1, None


def check_rollout_memory(obs, num_actions: int, num_steps: int, num_envs: int, device: str) -> None:
    """:class:`~racon_warp.errors.RaconError` before rsl-rl's ``RolloutStorage`` is made when it would not fit the
    device: one row per step and environment of every observation group, the actions with
    their mean, std and log-probability, values, returns, advantages, rewards and dones
    (float32). Steps within ``MAX_STEPS_PER_ITERATION`` can still ask too much at large N."""
    per_row = sum(v.shape[-1] for v in obs.values()) + 3 * num_actions + 6
    need = 4 * per_row * num_steps * num_envs
    where = f"TrainConfig.steps_per_iteration {num_steps} x {num_envs} environments"
    if str(device).startswith("cuda") and torch.cuda.is_available():
        free = torch.cuda.mem_get_info(torch.device(device))[0]
        if need > MEMORY_SHARE * free:
            raise RaconError(
                f"{where}: the rollout storage would take {format_bytes(need)}, more than the {format_bytes(MEMORY_SHARE * free)} {device} can give it"
            )
    else:
        check_memory(need, where, "the rollout storage")


def _make_ppo(
    actor: MLPModel, critic: MLPModel, obs: TensorDict, num_actions: int, num_steps: int, num_envs: int, cfg, gamma: float, device: str,
    multi_gpu, speed: SpeedConfig, auxiliary_loss: AuxiliaryLoss | None = None,
) -> PPO:  # fmt: skip
    """rsl-rl's PPO (or the sync-free one) around a learner's actor and critic, with its rollout
    storage of ``num_steps`` x ``num_envs`` transitions and its optimiser."""
    if auxiliary_loss is not None and not speed.sync_free:
        raise RaconError(f"the {auxiliary_loss.name} loss needs the sync-free PPO (SpeedConfig.sync_free)")
    check_rollout_memory(obs, num_actions, num_steps, num_envs, device)
    storage = RolloutStorage("rl", num_envs, num_steps, obs, [num_actions], device)
    kwargs = dict(device=device, multi_gpu_cfg=multi_gpu, **cfg.algorithm_kwargs(gamma))
    if speed.sync_free:
        return SyncFreePPO(actor, critic, storage, speed=speed, auxiliary_loss=auxiliary_loss, **kwargs)
    algo = PPO(actor, critic, storage, **kwargs)
    algo.optimizer = make_adam(algo.optimizer.param_groups[0]["params"], algo.learning_rate, device, speed)
    return algo


class Trainer:
    """Trains a :class:`RaconEnv`'s policies: controller PPO every control step, retriever PPO
    every decision, the discriminator after each rollout.

    One iteration (:meth:`run_iteration`) = :meth:`rollout` of ``steps_per_iteration`` steps of
    N environments, then :meth:`update` of the three learners, then :meth:`log`.

    The policies (rsl-rl ``PPO`` with MLP actor and critic, on ``device``): ``controller`` reads
    the controller observation (N, 177), or (N, 87) without retrieval, and outputs 28 PD-target
    actions (x ``action_scale`` [rad]); ``retriever`` (None where the weights are fixed) reads
    the retriever observation (N, 109) every ``env.interval`` steps and outputs 21 log-weights
    of the retrieval query. The layouts are in the module docstring of :mod:`racon_warp.task.env`.
    ``discriminator`` (None without a prior) scores the environment's samples
    (the observation group ``discriminator``) against demonstrations from the motion table (``env.table``).
    Rollout buffers hold ``steps_per_iteration`` steps x N (controller) and
    ``steps_per_iteration // interval`` decisions x N (retriever). Checkpoints: :attr:`checkpoints`
    (:class:`~.checkpointer.Checkpointer`); a trained policy plays through :func:`~.policy.load_policy`.

    With ``config.skills`` (ASE): ``latents`` (:class:`~.skills.SkillLatents`) holds each
    environment's latent z (N, latent_dim), which :meth:`controller_obs` appends to the
    environment's controller observation (state only, 84: (N, 84 + latent_dim)); the
    discriminator has an encoder head and its replay rows carry z. Pre-training draws z on ASE's
    schedule; steering (a learned retriever slot) sets z from its actions, (N, latent_dim), at
    each decision, while retrieval keeps the fixed weights and the policy is rewarded with the
    controller's reward (:attr:`StepRewards.controller <racon_warp.learning.rewards.StepRewards.controller>`: the task and the frozen prior).
    """

    def __init__(
        self,
        learners: Learners,
        env: RaconEnv,
        out_dir: str | Path | None = None,
        device: str = "cpu",
        time_env: bool = False,
        speed: SpeedConfig | None = None,
    ):
        config = self.config = learners.config
        self.learners = learners
        self.speed = speed if speed is not None else SpeedConfig()
        """How the updates run (:mod:`.speed`); the baseline is rsl-rl's PPO and torch's defaults."""
        self.time_env = time_env
        """Synchronise the device around environment calls so that ``perf/env_only_steps_per_s``
        measures device time (costs host syncs; for benchmarks only)."""
        self.env = env
        self.device = device
        self.rank, self.world_size, multi_gpu = _distributed()
        self.out_dir = Path(out_dir) if out_dir else None
        self.iteration = 0
        n, t = env.num_envs, config.steps_per_iteration
        skills = config.skills
        self.latents = learners.latents
        """The skill latents (ASE), None without ``config.skills``."""
        diversity = None
        if skills is not None and config.learn_controller and skills.diversity_weight > 0:
            diversity = DiversityLoss(skills.latent_dim, skills.diversity_weight, skills.diversity_target)
        self.controller = _make_ppo(
            learners.controller_actor, learners.controller_critic, self.controller_obs(), env.num_actions, t, n, config.controller,
            config.controller.gamma, device, multi_gpu, self.speed, diversity,
        )  # fmt: skip
        self.retriever = None
        self.decisions = DecisionAccumulator(n, config.retriever.gamma, device)
        if learners.retriever_actor is not None:
            high_level_actions = env.num_retriever_actions if skills is None else skills.latent_dim
            self.retriever = _make_ppo(
                learners.retriever_actor, learners.retriever_critic, policy_obs(env.retriever_obs()), high_level_actions, t // env.interval, n,
                config.retriever, config.retriever.gamma**env.interval, device, multi_gpu, self.speed,
            )  # fmt: skip
        self.discriminator = learners.discriminator
        self.disc_trainer = None
        if self.discriminator is not None and config.learn_controller:  # a frozen controller keeps its prior frozen too
            dcfg = config.discriminator
            demo = DemoSampler(
                env.table,
                dcfg.history,
                env.clip_frames,
                env.database_probs,
                seed=config.seed + SEED_OFFSET_DEMO + self.rank,
            )
            reduce = self._reduce_discriminator_grads if self.world_size > 1 else None
            self.disc_trainer = DiscriminatorTrainer(
                self.discriminator, demo, n * t, device=device, seed=config.seed + SEED_OFFSET_REPLAY + self.rank, reduce_grads=reduce, speed=self.speed,
                encoder_weight=None if skills is None else skills.encoder_weight,
            )  # fmt: skip
        if self.world_size > 1:
            self._broadcast()
        self.logger = RunLogger(
            self.out_dir,
            self.rank,
            device=device_description(env.torch_device, self.world_size) if self.out_dir else "",
        )
        """TensorBoard and ``metrics.jsonl`` (:mod:`.logger`)."""
        self.checkpoints = Checkpointer(self)
        """Checkpoint state, files and the rollback point (:mod:`.checkpointer`)."""
        self.stats: dict[str, float] = {}
        self._no_learned_terms = {name: torch.zeros(n, device=device) for name in LEARNED_TERMS}
        """The learned terms of a run without a discriminator: zero."""

    # -- distributed ------------------------------------------------------------------------
    def _broadcast(self) -> None:
        self.controller.broadcast_parameters()
        if self.retriever is not None:
            self.retriever.broadcast_parameters()
        if self.discriminator is not None:
            for tensor in self.discriminator.state_dict().values():
                torch.distributed.broadcast(tensor, src=0)

    def _reduce_discriminator_grads(self) -> None:
        reduce_gradients_in_buckets(self.discriminator.parameters(), self.world_size, 25)

    # -- training ---------------------------------------------------------------------------
    def controller_obs(self) -> TensorDict:
        """The controller's observation: the environment's (module docstring of
        :mod:`racon_warp.task.env`) and, with skills, the latents z (N, latent_dim) after it."""
        return self.learners.controller_obs(self.env)

    def _high_level_reward(self, rewards: StepRewards) -> torch.Tensor:
        """(N,) the retriever slot's per-step reward: r_retr, or for a steering policy (skills)
        the controller's reward (the task and the prior the frozen controller would have had)."""
        return rewards.retriever if self.latents is None else rewards.controller

    @staticmethod
    def _finite(obs: TensorDict) -> tuple[TensorDict, torch.Tensor]:
        """The observation with non-finite entries zeroed, and (N,) bool where any was."""
        x = obs["policy"]
        bad = ~torch.isfinite(x).all(1)
        obs["policy"] = torch.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)
        return obs, bad

    def _disc_sample(self, disc_sample: torch.Tensor) -> torch.Tensor:
        """The step's discriminator sample (N, env.disc_history * 84) at this discriminator's
        history: the first ``history`` states of it."""
        return disc_sample[:, : self.config.discriminator.history * self.env.state_dim]

    def learned_terms(self, obs: TensorDict) -> dict[str, torch.Tensor]:
        """The step's learned reward terms from its observation groups (:meth:`RaconEnv.step`):
        r_prior (N,) of the discriminator sample, and with skills r_mi (N,) of the latents the
        step was taken under (:attr:`latents`, redrawn only after the step); zeros where there is
        no such network."""
        if self.discriminator is None:
            return self._no_learned_terms
        sample = self._disc_sample(obs["discriminator"])
        loss, reward_config = self.config.discriminator.loss, self.config.env.rewards
        with torch.no_grad():
            if self.latents is None:
                return {
                    "r_prior": prior_reward(self.discriminator(sample), loss, reward_config),
                    "r_mi": self._no_learned_terms["r_mi"],
                }
            logits, mean_direction = self.discriminator.logits_and_latents(sample)
            return {
                "r_prior": prior_reward(logits, loss, reward_config),
                "r_mi": mutual_information_reward(mean_direction, self.latents.z, self.config.skills.kappa),
            }

    def _replay_rows(self, obs: TensorDict) -> torch.Tensor:
        """The step's rows for the discriminator's replay: samples, with skills followed by their latents."""
        sample = self._disc_sample(obs["discriminator"])
        return sample if self.latents is None else torch.cat([sample, self.latents.z], dim=1)

    def rollout(self) -> dict:
        """``steps_per_iteration`` control steps of every environment, filling both PPO storages
        and collecting discriminator samples; returns rollout statistics (device tensors)."""
        cfg, env = self.config, self.env
        ctrl, retr, acc = self.controller, self.retriever, self.decisions
        ctrl.train_mode()
        samples, sums = [], {}
        clip_counts = torch.zeros(env.num_clips, dtype=torch.long, device=self.device)
        ones = torch.ones(env.num_envs, dtype=torch.long, device=self.device)
        zero = lambda: torch.zeros((), device=self.device)  # noqa: E731
        r = {
            "terminations": zero(),
            "falls": zero(),
            "reference_far": zero(),
            "finished": zero(),
            "finished_length": zero(),
            "faults": zero(),
            "env_s": 0.0,
        }
        invalid = torch.zeros(env.num_envs, dtype=torch.bool, device=self.device)
        sync = (
            torch.cuda.synchronize if (self.time_env and torch.device(self.device).type == "cuda") else (lambda: None)
        )

        def act_finite(robs: TensorDict) -> torch.Tensor:
            robs, bad = self._finite(robs)
            invalid.logical_or_(bad)  # the step's invalid (rebound after each step): it faults those
            return retr.act(robs)

        high_level = None if retr is None else act_finite
        # rsl-rl's runner rolls out in inference mode too; updates run outside it
        with torch.inference_mode():
            for t in range(cfg.steps_per_iteration):
                k = t % env.interval
                sync()
                te = time.perf_counter()
                if k == 0:
                    clips = self.learners.retrieval_decision(env, high_level)
                    if retr is not None:
                        acc.begin()
                    # index_add_, not bincount: bincount reads the maximum back to the host
                    clip_counts.index_add_(0, clips.long(), ones)
                if self.learners.latents_scheduled:
                    self.latents.tick()
                obs, bad = self._finite(self.controller_obs())
                invalid |= bad
                sync()
                r["env_s"] += time.perf_counter() - te
                actions = ctrl.act(obs) if cfg.learn_controller else ctrl.get_policy()(obs)
                sync()
                te = time.perf_counter()
                obs, task, dones, extras = env.step(actions, invalid)
                invalid = torch.zeros_like(invalid)
                sync()
                r["env_s"] += time.perf_counter() - te
                # faulted environments (non-finite action, state, reward or observation) were
                # reset by the step; their transition ends with zero reward and no bootstrap
                faulted = extras["faulted"]
                learned = self.learned_terms(obs)
                rewards = policy_rewards(task, learned, cfg.env.rewards, faulted)
                r["faults"] += faulted.sum()
                if cfg.learn_controller:
                    ctrl.process_env_step(
                        policy_obs(obs["controller"]), rewards.controller, dones, {"time_outs": extras["time_outs"]}
                    )
                if retr is not None:
                    tobs, _ = self._finite(policy_obs(obs["retriever"]))
                    values = torch.where(faulted, 0.0, retr.critic(tobs).squeeze(-1))
                    acc.add(k, self._high_level_reward(rewards), dones, extras["time_outs"], values)
                    if k == env.interval - 1:
                        # the decision's transition ends here (time-outs are bootstrapped in acc)
                        retr.process_env_step(tobs, acc.reward, acc.ended, {})
                r["finished"] += dones.sum()
                r["finished_length"] += (extras["episode_length"] * dones).sum()
                r["terminations"] += extras["terminated"].sum()
                r["falls"] += extras["fell"].sum()
                r["reference_far"] += extras["reference_far"].sum()
                if self.disc_trainer is not None:
                    samples.append(self._replay_rows(obs))
                if self.learners.latents_scheduled:
                    self.latents.redraw(dones)
                for name, v in {**extras["log"], **term_means(learned, faulted)}.items():
                    sums[name] = sums.get(name, 0.0) + v
            if cfg.learn_controller:
                ctrl.compute_returns(self.learners.with_latents(policy_obs(obs["controller"])))
            if retr is not None:
                # the next decision's observation (its commands drawn now, once: the next rollout's first decision sees them)
                retr.compute_returns(policy_obs(env.decision_obs()))
        policy_samples = None
        if samples:
            policy_samples = torch.cat(samples)
            policy_samples = policy_samples[torch.isfinite(policy_samples).all(1)]  # faulted steps' samples stay out
        r.update(samples=policy_samples, sums=sums, clip_counts=clip_counts, steps=cfg.steps_per_iteration)
        return r

    def update(self, rollout: dict) -> dict[str, float]:
        """The three learners' updates on a rollout; returns their statistics."""
        with update_precision(self.device, self.speed):
            stats = self.update_controller()
            stats.update(self.update_retriever())
            stats.update(self.update_discriminator(rollout["samples"]))
        return stats

    def update_controller(self) -> dict[str, float]:
        """The controller's PPO update on its filled storage (mean losses, one host read when
        sync-free); none for a frozen controller (``learn_controller`` off)."""
        return (
            {f"controller/{k}": v for k, v in self.controller.update().items()} if self.config.learn_controller else {}
        )

    def update_retriever(self) -> dict[str, float]:
        """The retriever's PPO update on its filled storage (none without a learned retriever)."""
        return {} if self.retriever is None else {f"retriever/{k}": v for k, v in self.retriever.update().items()}

    def update_discriminator(self, samples: torch.Tensor | None) -> dict[str, float]:
        """Discriminator steps on the rollout's replay rows (B, history * state_dim, + latent_dim
        with skills) and the replay; none for a frozen discriminator."""
        return {} if self.disc_trainer is None else self.disc_trainer.update(samples)

    def run_iteration(self) -> dict[str, float]:
        """One rollout, then the three updates; returns (and logs) the iteration's statistics."""
        t0 = time.perf_counter()
        rollout = self.rollout()
        overflowed = self.env.check_faults()
        rollout_s = time.perf_counter() - t0
        stats = self.update(rollout)
        total_s = time.perf_counter() - t0
        env, steps = self.env, rollout["steps"]
        clip_counts = rollout["clip_counts"].cpu().numpy()
        for name, v in rollout["sums"].items():
            stats[f"reward/{name}"] = float(v / steps)
        weights = env.last_weights
        finished = float(rollout["finished"])
        stats.update(
            {
                "retrieval/weight_mean": float(weights.mean()),
                "retrieval/weight_std": float(weights.std()),
                "retrieval/distinct_clips": int((clip_counts > 0).sum()),
                "episode/terminations_per_env": float(rollout["terminations"]) / env.num_envs,
                "episode/fall_share": float(rollout["falls"]) / max(finished, 1.0),
                "episode/reference_far_share": float(rollout["reference_far"]) / max(finished, 1.0),
                "episode/finished": finished,
                "faults/envs_reset": float(rollout["faults"]),
                "faults/physics_overflow_worlds": float(overflowed),
                "episode/mean_length_s": float(rollout["finished_length"]) / max(finished, 1.0) / CONTROL_HZ,
                "perf/env_steps_per_s": steps * env.num_envs * self.world_size / total_s,
                "perf/env_only_steps_per_s": steps * env.num_envs / max(rollout["env_s"], 1e-9),
                "perf/rollout_s": rollout_s,
                "perf/iteration_s": total_s,
                "learning_rate/controller": float(self.controller.learning_rate),
            }
        )
        self.iteration += 1
        self.stats = stats
        self.logger.log(self.iteration, stats, clip_counts)
        for k, v in stats.items():
            if not np.isfinite(v):
                raise FloatingPointError(f"iteration {self.iteration}: {k} is not finite ({v})")
        return stats

    def learn(
        self,
        iterations: int,
        progress=None,
        checkpoint_every: int = 50,
        time_limit_s: float | None = None,
        should_stop: Callable[[], bool] = lambda: False,
    ) -> str | None:
        """Run ``iterations`` iterations, checkpointing every ``checkpoint_every`` and at the end
        (``model_last.pt``, a complete state to resume from). Fewer when ``time_limit_s`` [s] of
        wall time runs out or ``should_stop()`` says so (``racon train``: Ctrl-C, SIGTERM), both
        read between iterations; returns why it stopped early (``"time limit"``, ``"stop
        requested"``) or None. Under torchrun the ranks vote together, so all stop after the
        same iteration (one rank stopping alone would leave the others waiting in a collective)."""
        t0 = time.perf_counter()
        good, rollbacks = self.checkpoints.rollback_point(), 0
        stopped = None
        for _ in range(iterations):
            stopped = self._stop_reason(
                time_limit_s is not None and time.perf_counter() - t0 > time_limit_s, should_stop()
            )
            if stopped == "time limit":
                log.info("time limit of %.0f s reached after iteration %d", time_limit_s, self.iteration)
            if stopped is not None:
                break
            try:
                stats = self.run_iteration()
            except FloatingPointError as e:
                if rollbacks >= MAX_ROLLBACKS:
                    raise TrainingDivergedError(
                        f"{e}; still not finite after {rollbacks} rollbacks with lowered learning rates"
                    ) from None
                rollbacks += 1
                self.checkpoints.roll_back(good, str(e))
                continue
            rollbacks = 0
            if progress is not None:
                progress(self.iteration, stats)
            if self.iteration % checkpoint_every == 0:
                good = self.checkpoints.rollback_point()
                if self.out_dir is not None and self.rank == 0:
                    self.checkpoints.save(self.out_dir / f"model_{self.iteration}.pt")
        if self.out_dir is not None and self.rank == 0:
            self.checkpoints.save(self.out_dir / "model_last.pt")
        self.logger.flush()
        return stopped

    def _stop_reason(self, time_up: bool, requested: bool) -> str | None:
        """Why to stop before the next iteration, agreed by every rank (the largest vote wins)."""
        if self.world_size > 1:
            votes = torch.tensor([float(time_up), float(requested)], device=self.device)
            torch.distributed.all_reduce(votes, op=torch.distributed.ReduceOp.MAX)
            time_up, requested = bool(votes[0]), bool(votes[1])
        return "stop requested" if requested else "time limit" if time_up else None


def parameter_checksum(module: torch.nn.Module) -> float:
    """Sum of all parameters in float64: equal on every rank after a synchronised update."""
    return float(sum(p.detach().double().sum() for p in module.parameters()))
