"""The retriever's semi-MDP: one transition per decision, its reward summed over the interval.

Between two retriever decisions ``interval`` control steps pass. The transition of the decision
at step t gets the reward R = sum_{k=0}^{K} gamma^k r_retr(t + k), summed up to the first step K
at which the episode ends (inclusive); the transition is terminal if the episode ended inside
the interval. Where it ended by a time-out after step K, the return is bootstrapped from the true
terminal state: R += gamma^(K+1) V(s_terminal). With the per-decision discount gamma^interval
(the PPO of the retriever), an interval without an episode end bootstraps from the next
decision's value, gamma^interval V(s_next decision), exactly as a per-step return would.
"""

from __future__ import annotations

import torch


class DecisionAccumulator:
    """Per-environment reward, end flag and time-out bootstrap of the current decision interval.

    ``reward`` (N,) the discounted sum so far; ``ended`` (N,) bool, the episode ended inside the
    interval. Call :meth:`begin` at each decision, :meth:`add` after each control step.
    """

    def __init__(self, num_envs: int, gamma: float, device):
        self.gamma = gamma
        self.reward = torch.zeros(num_envs, device=device)
        self.ended = torch.zeros(num_envs, dtype=torch.bool, device=device)
        self._alive = torch.ones(num_envs, device=device)

    def begin(self) -> None:
        self.reward.zero_()
        self.ended.zero_()
        self._alive.fill_(1.0)

    def add(
        self,
        k: int,
        reward: torch.Tensor,
        dones: torch.Tensor,
        time_outs: torch.Tensor,
        terminal_values: torch.Tensor | None = None,
    ) -> None:
        """Step k (0-based) of the interval: ``reward`` (N,) r_retr, ``dones`` (N,) bool episode
        ends after this step, ``time_outs`` (N,) float/bool of those ends that are time-outs,
        ``terminal_values`` (N,) V of the pre-reset state (used where a time-out happened)."""
        alive = self._alive
        self.reward += alive * (self.gamma**k) * reward
        if terminal_values is not None:
            self.reward += alive * time_outs.float() * (self.gamma ** (k + 1)) * terminal_values
        self.ended |= dones & alive.bool()
        self._alive = alive * (~dones).float()
