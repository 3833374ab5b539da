"""The retrieval-augmented discriminator (paper section 2.3) and its plain AMP variant.

A sample is ``history`` consecutive state-feature vectors concatenated: for RACon's
discriminator (``history=3``) demonstration samples are real (s_t, s_t+1, s_t+2) and policy
samples are (s_t, s_t+1, s~_t+2) with the retrieved s~_t+2; the AMP variant uses (s_t, s_t+1)
(``history=2``). Loss: binary cross-entropy on logits (demo -> 1, policy -> 0; eq. 5), or the
least-squares form; gradient penalty (w_gp / 2) E_demo ||d logit / d x||^2 on normalised demo
inputs; logit regularisation w_logit ||W_out||^2 on the output layer's weights (as AMP does).
The prior reward is computed by :func:`racon_warp.learning.rewards.prior_reward` from
:meth:`Discriminator.forward`'s logits, in the form that matches the loss: least squares (the
default) gives AMP's bounded max(0, 1 - (d - 1)^2 / 4) in [0, 1]; BCE the paper's
-alpha log max(1 - D, eps), which grows to -log(eps) where the policy fools the discriminator.

Updates scale with the rollout: each iteration runs ``epochs`` passes of ``batch_size``-sample
mini-batches over as many samples as the rollout produced, drawn from a replay buffer that holds
the last ``replay_iterations`` rollouts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import warp as wp
from rsl_rl.modules import MLP
from torch import nn

from ..errors import RaconError
from ..limits import Limit, brief_value, check_network
from ..options import Activation, DiscriminatorLoss, check_choice
from ..retrieval.table import FrameTable
from ..task.features import StateFeatures
from .graphs import CapturedStep, optimizer_inputs
from .skills import unit_latents
from .speed import DeviceCountNormalization, SpeedConfig, make_adam

MAX_DISC_BATCH = Limit("MAX_DISC_BATCH", 1 << 20, "samples")
"""Largest discriminator batch (the default is 4,096; a million samples of a few hundred values
is about a GiB with the gradient penalty's graph)."""
MAX_REPLAY_ITERATIONS = Limit("MAX_REPLAY_ITERATIONS", 256, "rollouts")
"""Most rollouts the discriminator's replay keeps (the default is 4): the buffer holds that many
times the environments times the steps per iteration."""
MAX_DISC_UPDATES = Limit("MAX_DISC_UPDATES", 100_000, "steps")
"""Most discriminator update steps per iteration (the default is 200)."""
MAX_DISC_EPOCHS = Limit("MAX_DISC_EPOCHS", 1000.0, "passes")
"""Most passes over the rollout's samples per iteration (the default is 1)."""


@dataclass(frozen=True, kw_only=True)
class DiscriminatorConfig:
    hidden_dims: tuple[int, ...] = (1024, 512)
    """MLP hidden sizes (the paper's [1024, 512])."""
    activation: Activation = "relu"
    """Hidden-layer activation (:data:`~racon_warp.options.Activation`)."""
    history: int = 3
    """States per sample: 3 = RACon's (s_t, s_t+1, s~_t+2); 2 = AMP's (s_t, s_t+1)."""
    loss: DiscriminatorLoss = "lsq"
    """``lsq`` (least squares on logits, targets +1 / -1; bounded prior reward) or ``bce`` (eq. 5)."""
    w_gp: float = 5.0
    """Gradient-penalty weight."""
    w_logit: float = 0.05
    """Weight of the squared output-layer weights (logit regularisation)."""
    learning_rate: float = 5e-5
    """Adam step size (the paper's 5e-5)."""
    batch_size: int = 4096
    """Demo and policy samples per update step (each)."""
    epochs: float = 1.0
    """Passes per iteration over as many samples as the rollout produced (at least one step)."""
    max_updates: int = 200
    """Upper bound on update steps per iteration."""
    replay_iterations: int = 4
    """Rollouts of policy samples kept in the replay buffer."""

    def __post_init__(self):
        check_network(self.hidden_dims, "DiscriminatorConfig.hidden_dims")
        if self.history not in (2, 3):  # the states a sample holds: AMP's (s_t, s_t+1) or RACon's triple
            raise RaconError(f"DiscriminatorConfig.history must be >= 2 and at most 3, got {brief_value(self.history)}")
        check_choice(self.loss, DiscriminatorLoss, "DiscriminatorConfig.loss")
        check_choice(self.activation, Activation, "DiscriminatorConfig.activation")
        if self.w_gp < 0 or self.w_logit < 0:
            raise RaconError(f"DiscriminatorConfig.w_gp and w_logit must be >= 0, got {self.w_gp}, {self.w_logit}")
        if self.batch_size <= 0 or self.epochs <= 0 or self.max_updates <= 0 or self.replay_iterations <= 0:
            raise RaconError("DiscriminatorConfig.batch_size, epochs, max_updates and replay_iterations must be > 0")
        for name, limit in (
            ("batch_size", MAX_DISC_BATCH),
            ("replay_iterations", MAX_REPLAY_ITERATIONS),
            ("max_updates", MAX_DISC_UPDATES),
            ("epochs", MAX_DISC_EPOCHS),
        ):
            if not limit.ok(getattr(self, name), 0):
                raise RaconError(
                    f"DiscriminatorConfig.{name} must be {limit.span(0)}, got {brief_value(getattr(self, name))}"
                )

    def update_steps(self, new_samples: int) -> int:
        """Optimiser steps for an iteration that produced ``new_samples`` policy samples."""
        return int(min(self.max_updates, max(1, round(self.epochs * new_samples / self.batch_size))))


AMP_CONFIG = DiscriminatorConfig(history=2)
"""The plain AMP discriminator on (s_t, s_t+1), for the AMP baseline and the w/o RA-GAIL ablation."""


class Discriminator(nn.Module):
    """Normalised MLP: (B, history * state_dim) -> logits (B,).

    With ``latent_dim`` > 0 it also carries ASE's encoder (:mod:`.skills`): a linear head on the
    MLP's last hidden layer (shared with the logit, as ASE's default network shares them) whose
    output, scaled to unit length, is the mean direction mu (B, latent_dim) of q(z | sample)."""

    def __init__(self, state_dim: int, config: DiscriminatorConfig = DiscriminatorConfig(), latent_dim: int = 0):
        super().__init__()
        if latent_dim < 0:
            raise RaconError(f"the encoder's latent_dim must be >= 0 (0: none), got {latent_dim}")
        self.config = config
        self.state_dim = state_dim
        self.input_dim = state_dim * config.history
        self.latent_dim = latent_dim
        self.normalizer = DeviceCountNormalization(self.input_dim)
        self.mlp = MLP(self.input_dim, 1, list(config.hidden_dims), activation=config.activation)
        self.encoder = nn.Linear(config.hidden_dims[-1], latent_dim) if latent_dim else None

    def _check(self, x: torch.Tensor) -> None:
        if x.shape[-1] != self.input_dim:
            raise RaconError(
                f"discriminator input must have {self.input_dim} features ({self.config.history} x {self.state_dim}), got {x.shape[-1]}"
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self._check(x)
        return self.mlp(self.normalizer(x)).squeeze(-1)

    def logits_normalized(self, x_normalized: torch.Tensor) -> torch.Tensor:
        return self.mlp(x_normalized).squeeze(-1)

    def logits_and_latents(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Logits (B,) and the encoder's unit mean directions mu (B, latent_dim) of samples (B, input_dim)."""
        self._check(x)
        return self.logits_and_latents_normalized(self.normalizer(x))

    def logits_and_latents_normalized(self, x_normalized: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.encoder is None:
            raise RaconError("this discriminator has no encoder (latent_dim 0)")
        *hidden_layers, output = self.mlp
        hidden = x_normalized
        for layer in hidden_layers:
            hidden = layer(hidden)
        return output(hidden).squeeze(-1), unit_latents(self.encoder(hidden))


class ReplayBuffer:
    """Ring buffer of policy samples on one device."""

    def __init__(self, capacity: int, dim: int, device):
        self.data = torch.zeros(capacity, dim, device=device)
        self.capacity = capacity
        self.size = 0
        self.head = 0

    def push(self, x: torch.Tensor) -> None:
        n = min(len(x), self.capacity)
        x = x[-n:]
        idx = (self.head + torch.arange(n, device=x.device)) % self.capacity
        self.data[idx] = x.detach()
        self.head = (self.head + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        if self.size == 0:
            raise RuntimeError("the replay buffer is empty: push policy samples first")
        idx = torch.randint(0, self.size, (n,), device=self.data.device, generator=generator)
        return self.data[idx]


class DemoSampler:
    """Demonstration samples (B, history * state_dim) from the frames of a :class:`FrameTable`:
    a database is drawn with probabilities ``database_weights`` (the environments' assignment
    probabilities, so demonstrations and policy samples cover the databases alike), then a clip
    of it and a start frame within the clip uniformly."""

    def __init__(self, table: FrameTable, history: int, clip_frames: int, database_weights=None, seed: int = 0):
        if history > clip_frames + 1:
            raise RaconError(f"history {history} exceeds the {clip_frames + 1} frames a clip holds")
        self.history = history
        self.table = table
        self.max_offset = clip_frames + 1 - history
        dev = table.clip_start.device
        num_db = len(table.db_clip_count)
        w = torch.ones(num_db) if database_weights is None else torch.as_tensor(database_weights, dtype=torch.float32)
        if w.shape != (num_db,) or not bool(torch.all(w >= 0)) or float(w.sum()) <= 0:
            raise RaconError(
                f"database_weights must be {num_db} non-negative numbers with a positive sum, got {database_weights}"
            )
        self.database_probs = (w / w.sum()).to(dev)
        self.generator = torch.Generator(device=dev).manual_seed(seed)
        self._features: dict[int, StateFeatures] = {}
        self.device = dev

    def frame_indices(self, n: int) -> torch.Tensor:
        t, g = self.table, self.generator
        db = torch.multinomial(self.database_probs, n, replacement=True, generator=g)
        clip = t.db_clip_offset[db] + t.random_clips(db, torch.rand(db.shape, device=db.device, generator=g))
        offsets = torch.randint(0, self.max_offset + 1, (n,), device=self.device, generator=g)
        return t.clip_start[clip] + offsets

    def features_at(self, frames: torch.Tensor) -> torch.Tensor:
        """(n,) frame indices -> (n, history * state_dim) samples starting there: the features of
        frames f, f + 1, ... side by side, from one gather and one kernel launch for all of them."""
        n, h = len(frames), self.history
        feats = self._features.get(n * h)
        if feats is None:
            feats = self._features[n * h] = StateFeatures(n * h, wp.device_from_torch(self.device))
        window = (frames[:, None] + torch.arange(h, device=frames.device)).reshape(
            -1
        )  # (n h,) row-major: sample, then frame
        return feats.from_frames(self.table.at(window)).clone().view(n, h * feats.layout.dim)

    def sample(self, n: int) -> torch.Tensor:
        return self.features_at(self.frame_indices(n))


def gradient_penalty(disc: Discriminator, demo_normalized: torch.Tensor) -> torch.Tensor:
    """E ||d logit / d x||^2 over normalised demo inputs (create_graph for the update)."""
    x = demo_normalized.detach().requires_grad_(True)
    logits = disc.logits_normalized(x)
    (grad,) = torch.autograd.grad(logits.sum(), x, create_graph=True)
    return grad.square().sum(-1).mean()


class DiscriminatorTrainer:
    """Owns the discriminator's optimiser and replay buffer; one :meth:`update` per call, which
    reads its statistics back to the host once. With an encoder (``disc.latent_dim`` > 0), a
    replay row is a policy sample followed by the latent z it was produced under (B,
    input_dim + latent_dim), and each step adds ``encoder_weight`` times the encoder loss
    -E[mu(sample) . z] over the policy batch (ASE's) to the discriminator's. On CUDA in one process (no ``reduce_grads``) with
    ``speed.graph_discriminator``, each optimiser step replays as a CUDA graph
    (:class:`~.graphs.CapturedStep`), reading its two batches from static buffers; the batches
    are drawn outside the graph, on their own random streams."""

    def __init__(
        self,
        disc: Discriminator,
        demo: DemoSampler,
        samples_per_iteration: int,
        device="cpu",
        seed: int = 0,
        reduce_grads=None,
        speed: SpeedConfig = SpeedConfig(),
        encoder_weight: float | None = None,
    ):
        if disc.latent_dim and encoder_weight is None:
            raise RaconError("a discriminator with an encoder needs the encoder loss's weight (encoder_weight)")
        self.encoder_weight = encoder_weight
        self.reduce_grads = reduce_grads
        """Called after each backward pass (multi-GPU: all-reduce the gradients)."""
        self.disc = disc
        self.demo = demo
        self.config = disc.config
        self.device = torch.device(device)
        # one process only: the all-reduced gradients and normaliser statistics cannot be captured
        graphed = (
            speed.graph_discriminator
            and self.device.type == "cuda"
            and reduce_grads is None
            and not torch.distributed.is_initialized()
        )
        # a captured step reads the step size from device memory, so that a rollback's smaller one applies
        lr = torch.tensor(self.config.learning_rate, device=self.device) if graphed else self.config.learning_rate
        self.optimizer = make_adam(disc.parameters(), lr, device, speed, capturable=graphed)
        self.replay = ReplayBuffer(
            self.config.replay_iterations * samples_per_iteration, disc.input_dim + disc.latent_dim, device
        )
        self.generator = torch.Generator(device=device).manual_seed(seed)
        self._graph: CapturedStep | None = None
        if graphed:
            b = self.config.batch_size
            self._demo_x = torch.zeros(b, disc.input_dim, device=self.device)
            self._policy_x = torch.zeros(b, self.replay.data.shape[1], device=self.device)
            self._graph = CapturedStep(
                self.device,
                lambda: self.eager_step(self._demo_x, self._policy_x),
                self._graph_inputs,
                "the discriminator step",
            )

    def _graph_inputs(self) -> list:
        """What the captured step reads or bakes in besides the optimiser's (normaliser buffers,
        train mode): for :class:`~.graphs.CapturedStep`."""
        return optimizer_inputs(self.optimizer) + list(self.disc.buffers()) + [self.disc.training]

    def _graphed_step(self, demo_x: torch.Tensor, policy_x: torch.Tensor) -> dict[str, torch.Tensor]:
        self._demo_x.copy_(demo_x)
        self._policy_x.copy_(policy_x)
        return self._graph()

    def eager_step(self, demo_x: torch.Tensor, policy_x: torch.Tensor) -> dict[str, torch.Tensor]:
        """One optimiser step on a demo batch (B, input_dim) and a policy batch of replay rows;
        returns the loss terms."""
        self.disc.normalizer.update(torch.cat([demo_x, policy_x[:, : self.disc.input_dim]]))
        terms = self.loss_terms(demo_x, policy_x)
        self.optimizer.zero_grad()
        terms["loss"].backward()
        if self.reduce_grads is not None:
            self.reduce_grads()
        self.optimizer.step()
        return terms

    def loss_terms(self, demo_x: torch.Tensor, policy_x: torch.Tensor) -> dict[str, torch.Tensor]:
        """The loss and its terms on a demo batch (B, input_dim) and a policy batch of replay rows."""
        disc = self.disc
        demo_n = disc.normalizer(demo_x)
        policy_n = disc.normalizer(policy_x[:, : disc.input_dim])
        d_demo = disc.logits_normalized(demo_n)
        if disc.latent_dim:
            d_policy, mu = disc.logits_and_latents_normalized(policy_n)
            encoder_loss = encoder_loss_of(mu, policy_x[:, disc.input_dim :])
        else:
            d_policy = disc.logits_normalized(policy_n)
        if self.config.loss == "bce":
            bce = nn.functional.binary_cross_entropy_with_logits
            loss = bce(d_demo, torch.ones_like(d_demo)) + bce(d_policy, torch.zeros_like(d_policy))
        else:
            loss = (d_demo - 1).square().mean() + (d_policy + 1).square().mean()
        gp = gradient_penalty(disc, demo_n) if self.config.w_gp > 0 else torch.zeros((), device=demo_x.device)
        logit_reg = disc.mlp[-1].weight.square().sum()
        total = loss + 0.5 * self.config.w_gp * gp + self.config.w_logit * logit_reg
        terms = {
            "disc_loss": loss,
            "grad_penalty": gp,
            "logit_reg": logit_reg,
            "logit_demo": d_demo,
            "logit_policy": d_policy,
        }
        if disc.latent_dim:
            total = total + self.encoder_weight * encoder_loss
            terms["encoder_loss"] = encoder_loss
        return {"loss": total, **terms}

    def update(self, policy_samples: torch.Tensor | None = None, steps: int | None = None) -> dict[str, float]:
        """Push new policy samples (replay rows), then ``steps`` optimiser steps (None: as the
        config scales them with the number of new samples); returns health statistics (accuracy
        and mean D on demo and policy samples, gradient penalty, loss, steps; with an encoder,
        its loss)."""
        if policy_samples is not None:
            self.replay.push(policy_samples)
        if steps is None:
            steps = self.config.update_steps(0 if policy_samples is None else len(policy_samples))
        if self._graph is not None:
            self._graph.check()
        step = self.eager_step if self._graph is None else self._graphed_step
        for _ in range(steps):
            terms = step(
                self.demo.sample(self.config.batch_size), self.replay.sample(self.config.batch_size, self.generator)
            )
        with torch.no_grad():
            ld, lp = terms["logit_demo"], terms["logit_policy"]
            health = [
                terms["disc_loss"],
                terms["grad_penalty"],
                terms["logit_reg"],
                (ld > 0).float().mean(),
                (lp < 0).float().mean(),
                ld.mean(),
                lp.mean(),
            ]
            health = torch.stack(health + ([terms["encoder_loss"]] if "encoder_loss" in terms else []))
        names = (
            "loss",
            "grad_penalty",
            "logit_reg",
            "accuracy_demo",
            "accuracy_policy",
            "mean_logit_demo",
            "mean_logit_policy",
            "encoder_loss",
        )
        stats = {f"disc/{k}": v for k, v in zip(names, health.tolist())}
        stats["disc/updates"] = float(steps)
        return stats


def encoder_loss_of(mu: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """ASE's encoder loss: -E[mu . z] of unit mean directions mu (B, D) and the latents z (B, D)
    the samples were produced under (the negative vMF log-likelihood over kappa, up to its constant)."""
    return -(mu * z).sum(-1).mean()


def shuffled_triples(samples: torch.Tensor, state_dim: int, generator: torch.Generator) -> torch.Tensor:
    """The same samples with their states in a random non-identity order (a negative set)."""
    h = samples.shape[1] // state_dim
    perms = [p for p in __import__("itertools").permutations(range(h)) if list(p) != list(range(h))]
    choice = torch.randint(0, len(perms), (len(samples),), generator=generator)
    parts = samples.view(len(samples), h, state_dim)
    order = torch.as_tensor(np.array(perms), device=samples.device)[choice.to(samples.device)]
    return torch.gather(parts, 1, order[..., None].expand(-1, -1, state_dim)).reshape(len(samples), -1)
