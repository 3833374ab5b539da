"""Reward terms of RACon (paper section 2), each a Warp kernel over the batch, logged apart.

- goal: r_g = exp(-d(g, q_t)) on the character's horizontal root velocity; r~_g the same on the
  retrieved reference's velocity. d = w_cos (1 - cos(v, g_dir)) + w_norm | |v| - g_speed | [m/s].
- reference: r_ref = w_h r_h + w_rrot r_rrot + w_ravel r_ravel + w_loc r_loc, each exp(-k err^2):
  root height [m], heading-free root rotation angle [rad], root angular velocity in the root
  frame [rad/s], key bodies relative to the root in the root frame [m] (errors summed).

These are the task terms: the environment computes them and returns them from each step. The
learned terms (the discriminator's prior r_prior, ASE's mutual information r_mi) and the sums
that pay each policy are the learner's (:mod:`racon_warp.learning.rewards`), which reads the
weights of :class:`RewardConfig` (the run's reward definition, kept in one place).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
import warp as wp

from ..character import load_skeleton
from ..errors import RaconError
from . import kernels


@dataclass(frozen=True, kw_only=True)
class RewardConfig:
    """Weights and scales of every reward term (the paper gives none; these are ours)."""

    w_g: float = 0.5
    """Controller goal weight."""
    w_ref: float = 0.5
    """Controller reference weight."""
    w_prior: float = 0.5
    """Prior weight (both policies; the learner pays it, :mod:`racon_warp.learning.rewards`)."""
    w_g_retr: float = 1.0
    """Retriever goal weight (w~_g)."""
    w_mi: float = 0.0
    """Controller weight of the mutual-information reward r_mi (ASE's skill pre-training; 0 elsewhere; the learner pays it)."""
    goal_w_cos: float = 1.0
    """Weight of the cosine dissimilarity in d."""
    goal_w_norm: float = 1.0
    """Weight of the speed difference [1/(m/s)] in d."""
    w_h: float = 0.15
    w_rrot: float = 0.25
    w_ravel: float = 0.1
    w_loc: float = 0.5
    w_pose: float = 0.0
    """Reference sub-weights; they sum to 1 so perfect tracking gives r_ref = 1. ``w_pose`` weighs
    full-pose (hinge angle) tracking, used by the DReCon baseline."""
    k_h: float = 100.0
    """Root height scale [1/m^2]: 10 cm error gives exp(-1)."""
    k_rrot: float = 4.0
    """Root rotation scale [1/rad^2]: 0.5 rad gives exp(-1)."""
    k_ravel: float = 0.1
    """Root angular velocity scale [s^2/rad^2]."""
    k_loc: float = 10.0
    """Key-body position scale [1/m^2], on the sum over the five key bodies."""
    k_pose: float = 0.5
    """Full-pose scale [1/rad^2], on the sum over the 28 hinges."""
    prior_alpha: float = 1.0
    """alpha of r_prior."""
    prior_eps: float = 1e-4
    """epsilon of r_prior."""

    def __post_init__(self):
        for name in ("k_h", "k_rrot", "k_ravel", "k_loc", "k_pose", "prior_alpha", "prior_eps"):
            if getattr(self, name) <= 0:
                raise RaconError(f"RewardConfig.{name} must be > 0, got {getattr(self, name)}")
        total = self.w_h + self.w_rrot + self.w_ravel + self.w_loc + self.w_pose
        if abs(total - 1.0) > 1e-6:
            raise RaconError(f"RewardConfig reference sub-weights must sum to 1, got {total}")

    def reference_params(self) -> kernels.ReferenceRewardParams:
        p = kernels.ReferenceRewardParams()
        for name in ("w_h", "w_rrot", "w_ravel", "w_loc", "w_pose", "k_h", "k_rrot", "k_ravel", "k_loc", "k_pose"):
            setattr(p, name, getattr(self, name))
        return p


class Rewards:
    """Reusable reward buffers for N environments; every term is a torch view."""

    TERMS = ("r_g", "r_g_retr", "r_h", "r_rrot", "r_ravel", "r_loc", "r_pose", "r_ref")

    def __init__(self, num_envs: int, config: RewardConfig | None = None, device=None):
        self.config = config or RewardConfig()
        self.device = wp.get_device(device)
        self._terms = {t: wp.zeros(num_envs, dtype=float, device=self.device) for t in self.TERMS}
        self.terms = {t: wp.to_torch(a) for t, a in self._terms.items()}
        """Per-term rewards (num_envs,) as torch views, for logging."""
        self._params = self.config.reference_params()
        self._key_bodies = wp.array(load_skeleton().key_body_ids, dtype=wp.int32, device=self.device)

    def goal(
        self, velocity: torch.Tensor, command_dir: torch.Tensor, command_speed: torch.Tensor, term: str = "r_g"
    ) -> torch.Tensor:
        """velocity (N, 3) [m/s] world; command_dir (N, 2) unit world; command_speed (N,) [m/s]."""
        c = self.config
        wp.launch(
            kernels.goal_reward_kernel,
            dim=len(command_speed),
            inputs=[
                wp.from_torch(velocity, dtype=wp.vec3),
                wp.from_torch(command_dir, dtype=wp.vec2),
                wp.from_torch(command_speed),
                c.goal_w_cos,
                c.goal_w_norm,
            ],
            outputs=[self._terms[term]],
            device=self.device,
        )
        return self.terms[term]

    def reference(
        self,
        root_pos,
        root_rot,
        root_ang_vel,
        body_pos,
        dofs,
        ref_root_pos,
        ref_root_rot,
        ref_root_ang_vel,
        ref_body_pos,
        ref_dofs,
    ) -> torch.Tensor:
        """r_ref of the character against the reference s_retr(t+1) (shapes as the world views)."""
        f = wp.from_torch
        wp.launch(
            kernels.reference_reward_kernel,
            dim=root_pos.shape[0],
            inputs=[
                f(root_pos, dtype=wp.vec3),
                f(root_rot, dtype=wp.quat),
                f(root_ang_vel, dtype=wp.vec3),
                f(body_pos, dtype=wp.vec3),
                f(dofs, dtype=wp.float32),
                f(ref_root_pos, dtype=wp.vec3),
                f(ref_root_rot, dtype=wp.quat),
                f(ref_root_ang_vel, dtype=wp.vec3),
                f(ref_body_pos, dtype=wp.vec3),
                f(ref_dofs, dtype=wp.float32),
                self._key_bodies,
                self._params,
            ],  # fmt: skip
            outputs=[self._terms[t] for t in ("r_h", "r_rrot", "r_ravel", "r_loc", "r_pose", "r_ref")],
            device=self.device,
        )
        return self.terms["r_ref"]

    def controller_task(self) -> torch.Tensor:
        """(N,) the controller's task reward w_g r_g + w_ref r_ref (the fault check reads it)."""
        c = self.config
        return c.w_g * self.terms["r_g"] + c.w_ref * self.terms["r_ref"]


def term_means(terms: Mapping[str, torch.Tensor], faulted: torch.Tensor) -> dict[str, torch.Tensor]:
    """{name: mean over the environments that did not fault} of reward terms {name: (N,)}
    (device scalars, for the logs)."""
    count = (~faulted).sum().clamp_min(1)
    means = torch.where(faulted, 0.0, torch.stack(tuple(terms.values()))).sum(1) / count
    return dict(zip(terms, means.unbind()))
