"""The hierarchical RACon runner on rsl-rl: two PPO learners and a discriminator, one rollout loop.

- controller PPO (rsl-rl ``PPO``, ``MLPModel``, ``RolloutStorage``): a transition every control
  step, discount gamma (0.97), time-outs bootstrapped by rsl-rl;
- retriever PPO: a transition every retriever decision (every ``interval`` = 14 steps), whose
  reward is the discounted sum sum_k gamma^k r_retr(t + k) over the interval up to the first
  episode end, and whose discount is gamma ** interval (a semi-MDP with a fixed interval);
- discriminator: updated after each rollout from the replay buffer of policy samples and demo
  samples of the training databases.

Distributed: with torch.distributed initialised (``torchrun``), each rank runs its own
environments and seeds; rsl-rl all-reduces both PPOs' gradients, the discriminator's gradients
are all-reduced the same way, and rank 0 logs and writes checkpoints.
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from rsl_rl.algorithms import PPO
from rsl_rl.models import MLPModel
from rsl_rl.storage import RolloutStorage
from rsl_rl.utils import reduce_gradients_in_buckets

from ..motion.database import skeleton_fingerprint
from ..character import load_skeleton
from .configs import TrainConfig
from .discriminator import DemoSampler, Discriminator, DiscriminatorTrainer
from .env import RaconEnv

log = logging.getLogger(__name__)

CHECKPOINT_VERSION = 1


def _distributed() -> tuple[int, int, dict | None]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        rank, world = torch.distributed.get_rank(), torch.distributed.get_world_size()
        return rank, world, {"global_rank": rank, "local_rank": int(os.environ.get("LOCAL_RANK", 0)), "world_size": world}
    return 0, 1, None


def _make_ppo(obs, num_actions: int, num_steps: int, num_envs: int, cfg, gamma: float, device: str, multi_gpu) -> PPO:
    groups = {"actor": ["policy"], "critic": ["policy"]}
    dist = {"class_name": "GaussianDistribution", "init_std": cfg.init_std, "std_type": "log"}
    actor = MLPModel(obs, groups, "actor", num_actions, list(cfg.hidden_dims), cfg.activation, obs_normalization=True, distribution_cfg=dist)
    critic = MLPModel(obs, groups, "critic", 1, list(cfg.hidden_dims), cfg.activation, obs_normalization=True)
    storage = RolloutStorage("rl", num_envs, num_steps, obs, [num_actions], device)
    return PPO(actor, critic, storage, device=device, multi_gpu_cfg=multi_gpu, **cfg.algorithm_kwargs(gamma))


class HierarchicalRunner:
    def __init__(self, config: TrainConfig, env: RaconEnv, out_dir: str | Path | None = None, device: str = "cpu", time_env: bool = False):
        self.config = config
        self.time_env = time_env
        """Synchronise the device around environment calls so that ``perf/env_only_steps_per_s``
        measures device time (costs host syncs; for benchmarks only)."""
        self.env = env
        self.device = device
        self.rank, self.world_size, multi_gpu = _distributed()
        self.out_dir = Path(out_dir) if out_dir else None
        self.iteration = 0
        n, t = env.num_envs, config.steps_per_iteration
        gamma = config.controller.gamma
        self.controller = _make_ppo(env.controller_obs(), env.num_actions, t, n, config.controller, gamma, device, multi_gpu)
        self.retriever = None
        if config.learn_retriever:
            self.retriever = _make_ppo(env.retriever_obs(), env.num_retriever_actions, t // env.interval, n, config.retriever, config.retriever.gamma ** env.interval, device, multi_gpu)
        self.discriminator = None
        self.disc_trainer = None
        if config.discriminator is not None:
            self.discriminator = Discriminator(env.state_dim, config.discriminator).to(device)
            demo = DemoSampler(list(env.databases.values()), config.discriminator.history, device=env.device, seed=config.seed + 7 + self.rank)
            reduce = self._reduce_discriminator_grads if self.world_size > 1 else None
            self.disc_trainer = DiscriminatorTrainer(self.discriminator, demo, device=device, seed=config.seed + 11 + self.rank, reduce_grads=reduce)
        if self.world_size > 1:
            self._broadcast()
        self.writer = None
        self.stats: dict[str, float] = {}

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
    def _writer(self):
        if self.writer is None and self.out_dir is not None and self.rank == 0:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(log_dir=str(self.out_dir / "tensorboard"), flush_secs=10)
        return self.writer

    def run_iteration(self) -> dict[str, float]:
        """One rollout of ``steps_per_iteration`` steps, then the three updates; returns stats."""
        cfg, env = self.config, self.env
        t0 = time.perf_counter()
        ctrl, retr = self.controller, self.retriever
        ctrl.train_mode()
        obs = env.controller_obs()
        gamma = cfg.retriever.gamma
        acc = torch.zeros(env.num_envs, device=self.device)
        alive = torch.ones(env.num_envs, device=self.device)
        ended = torch.zeros(env.num_envs, dtype=torch.bool, device=self.device)
        timed_out = torch.zeros(env.num_envs, device=self.device)
        samples, sums, steps_done = [], {}, 0
        clip_counts = torch.zeros(len(env.retrieval.clip_labels), dtype=torch.long, device=self.device)
        ones = torch.ones(env.num_envs, dtype=torch.long, device=self.device)
        terminations = torch.zeros((), device=self.device)
        finished = torch.zeros((), device=self.device)
        finished_length = torch.zeros((), device=self.device)
        env_time = 0.0
        sync = torch.cuda.synchronize if (self.time_env and torch.device(self.device).type == "cuda") else (lambda: None)
        # rsl-rl's runner rolls out in inference mode too; updates run outside it
        with torch.inference_mode():
            for t in range(cfg.steps_per_iteration):
                k = t % env.interval
                if k == 0:
                    sync()
                    te = time.perf_counter()
                    if retr is not None:
                        robs = env.retriever_obs()
                        if t > 0:
                            retr.process_env_step(robs, acc, ended, {"time_outs": timed_out})
                        acc.zero_(), alive.fill_(1.0), ended.zero_(), timed_out.zero_()
                        env.decide(retr.act(robs))
                    else:
                        env.decide(None)
                    # index_add_, not bincount: bincount reads the maximum back to the host
                    clip_counts.index_add_(0, env.retrieval.clip.long(), ones)
                    sync()
                    env_time += time.perf_counter() - te
                actions = ctrl.act(obs)
                sync()
                te = time.perf_counter()
                obs, reward, dones, extras = env.step(actions, self.discriminator)
                sync()
                env_time += time.perf_counter() - te
                ctrl.process_env_step(obs, reward, dones, extras)
                finished += dones.sum()
                finished_length += (extras["episode_length"] * dones).sum()
                acc += alive * (gamma**k) * extras["retriever_reward"]
                timed_out = torch.maximum(timed_out, alive * extras["time_outs"])
                ended |= dones
                alive *= (~dones).float()
                terminations += extras["terminated"].sum()
                if extras["disc_sample"] is not None:
                    samples.append(extras["disc_sample"])
                for name, v in extras["log"].items():
                    sums[name] = sums.get(name, 0.0) + v
                steps_done += 1
            ctrl.compute_returns(obs)
            if retr is not None:
                robs = env.retriever_obs()
                retr.process_env_step(robs, acc, ended, {"time_outs": timed_out})
                retr.compute_returns(robs)
        rollout_s = time.perf_counter() - t0
        clip_counts = clip_counts.cpu().numpy()
        stats = {}
        for k, v in ctrl.update().items():
            stats[f"controller/{k}"] = v
        if retr is not None:
            for k, v in retr.update().items():
                stats[f"retriever/{k}"] = v
        if self.disc_trainer is not None:
            policy = torch.cat(samples) if samples else None
            stats.update(self.disc_trainer.update(policy, steps=cfg.disc_updates_per_iteration))
        total_s = time.perf_counter() - t0
        for name, v in sums.items():
            stats[f"reward/{name}"] = float(v / steps_done)
        weights = env.last_weights
        stats.update(
            {
                "retrieval/weight_mean": float(weights.mean()),
                "retrieval/weight_std": float(weights.std()),
                "retrieval/rate_per_step": 1.0 / env.interval,
                "retrieval/distinct_clips": int((clip_counts > 0).sum()),
                "episode/terminations": float(terminations) / env.num_envs,
                "episode/finished": float(finished),
                "episode/mean_length_s": float(finished_length / finished.clamp_min(1)) / 30.0,
                "perf/env_steps_per_s": steps_done * env.num_envs * self.world_size / total_s,
                "perf/env_only_steps_per_s": steps_done * env.num_envs / max(env_time, 1e-9),
                "perf/rollout_s": rollout_s,
                "perf/iteration_s": total_s,
            }
        )
        self.iteration += 1
        self.stats = stats
        writer = self._writer()
        if writer is not None:
            for k, v in stats.items():
                writer.add_scalar(k, v, self.iteration)
            if clip_counts.sum() > 0:
                writer.add_histogram("retrieval/clip_id", np.repeat(np.arange(len(clip_counts)), clip_counts), self.iteration)
        for k, v in stats.items():
            if not np.isfinite(v):
                raise FloatingPointError(f"iteration {self.iteration}: {k} is not finite ({v})")
        return stats

    def learn(self, iterations: int, progress=None, checkpoint_every: int = 50) -> None:
        for _ in range(iterations):
            stats = self.run_iteration()
            if progress is not None:
                progress(self.iteration, stats)
            if self.out_dir is not None and self.rank == 0 and (self.iteration % checkpoint_every == 0):
                self.save(self.out_dir / f"model_{self.iteration}.pt")
        if self.out_dir is not None and self.rank == 0:
            self.save(self.out_dir / "model_last.pt")
        if self.writer is not None:
            self.writer.flush()

    # -- checkpoints ------------------------------------------------------------------------
    def state(self) -> dict:
        return {
            "version": CHECKPOINT_VERSION,
            "iteration": self.iteration,
            "config": self.config.to_dict(),
            "skeleton": skeleton_fingerprint(load_skeleton()),
            "state_dim": self.env.state_dim,
            "obs_dims": {"controller": self.env.controller_obs()["policy"].shape[1], "retriever": self.env.retriever_obs()["policy"].shape[1]},
            "databases": list(self.env.train_db_names),
            "controller": self.controller.save(),
            "retriever": self.retriever.save() if self.retriever is not None else None,
            "discriminator": self.discriminator.state_dict() if self.discriminator is not None else None,
            "disc_optimizer": self.disc_trainer.optimizer.state_dict() if self.disc_trainer is not None else None,
        }

    def save(self, path: str | Path) -> Path:
        """Write the checkpoint atomically (temporary file, then rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        os.close(fd)
        try:
            torch.save(self.state(), tmp)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        log.info("checkpoint %s (iteration %d)", path, self.iteration)
        return path

    def load(self, path: str | Path) -> None:
        ckpt = load_checkpoint(path, expect_config=self.config.name)
        self.controller.load(ckpt["controller"], None, strict=True)
        if self.retriever is not None:
            self.retriever.load(ckpt["retriever"], None, strict=True)
        if self.discriminator is not None:
            self.discriminator.load_state_dict(ckpt["discriminator"])
            self.disc_trainer.optimizer.load_state_dict(ckpt["disc_optimizer"])
        self.iteration = int(ckpt["iteration"])

def load_checkpoint(path: str | Path, expect_config: str | None = None) -> dict:
    """Read a checkpoint and check its version, skeleton and (optionally) configuration name."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:
        raise ValueError(f"{path}: not a racon checkpoint ({e})") from None
    if not isinstance(ckpt, dict) or ckpt.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{path}: not a racon checkpoint of version {CHECKPOINT_VERSION}")
    ours = skeleton_fingerprint(load_skeleton())
    if ckpt["skeleton"] != ours:
        raise ValueError(f"{path}: trained on another skeleton ({ckpt['skeleton']}), ours is {ours}")
    if expect_config is not None and ckpt["config"]["name"] != expect_config:
        raise ValueError(f"{path}: checkpoint of config {ckpt['config']['name']!r}, not {expect_config!r}")
    return ckpt


def parameter_checksum(module: torch.nn.Module) -> float:
    """Sum of all parameters in float64: equal on every rank after a synchronised update."""
    return float(sum(p.detach().double().sum() for p in module.parameters()))


def export_policies(checkpoint: str | Path, out_dir: str | Path, onnx: bool = True) -> list[Path]:
    """TorchScript (and ONNX) of the deterministic controller and retriever of a checkpoint.

    Inputs are the flat observation vectors of :class:`~racon_warp.learning.env.RaconEnv`
    (``controller_obs`` / ``retriever_obs``); outputs are actions (controller: 28 PD-target
    actions; retriever: 21 log-weights).
    """
    from tensordict import TensorDict

    from .configs import TrainConfig

    ckpt = load_checkpoint(checkpoint)
    cfg = TrainConfig.from_dict(ckpt["config"])
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, pcfg, num_actions in (("controller", cfg.controller, 28), ("retriever", cfg.retriever, 21)):
        state = ckpt[name]
        if state is None:
            continue
        obs = TensorDict({"policy": torch.zeros(1, ckpt["obs_dims"][name])}, batch_size=[1])
        dist = {"class_name": "GaussianDistribution", "init_std": pcfg.init_std, "std_type": "log"}
        actor = MLPModel(obs, {"actor": ["policy"]}, "actor", num_actions, list(pcfg.hidden_dims), pcfg.activation, obs_normalization=True, distribution_cfg=dist)
        actor.load_state_dict(state["actor_state_dict"])
        actor.eval()
        path = out_dir / f"{name}.pt"
        with warnings.catch_warnings():
            # torch 2.13 marks torch.jit.script deprecated, but TorchScript is still what libtorch
            # (C++) loads and what rsl-rl's as_jit() model is written for; torch.export has no
            # drop-in file format for it yet.
            warnings.filterwarnings("ignore", message=r"`torch\.jit\.script` is deprecated", category=DeprecationWarning)
            torch.jit.script(actor.as_jit()).save(str(path))
        written.append(path)
        if onnx:
            model = actor.as_onnx(verbose=False)
            model.eval()
            opath = out_dir / f"{name}.onnx"
            onnx_log = logging.getLogger("torch.onnx")
            level = onnx_log.level
            # The exporter logs a warning per torchvision operator it cannot register when
            # torchvision is absent; an MLP uses none of them.
            onnx_log.setLevel(logging.ERROR)
            with warnings.catch_warnings():
                # Raised inside torch's own exporter (its pytree use), not by our call.
                warnings.filterwarnings("ignore", message=r"`isinstance\(treespec, LeafSpec\)` is deprecated", category=FutureWarning)
                try:
                    torch.onnx.export(model, model.get_dummy_inputs(), str(opath), input_names=model.input_names, output_names=model.output_names, dynamo=True, verbose=False)
                finally:
                    onnx_log.setLevel(level)
            written.append(opath)
    return written
