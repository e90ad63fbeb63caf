"""Preallocated rollout storage for K seeds, and the minibatch index plans of PPO updates.

Every step stores the encoder state *entering* that step, so training can restart the encoder at any
step: the start of a segment, or ``burn_in`` steps before it.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from sensorppo.encoders import State


class RolloutBuffer:
    """``[T, K, ...]`` tensors for one rollout of ``T`` steps of each of ``K`` seeds."""

    def __init__(self, num_steps: int, k: int, in_dim: int, act_dim: int, state_template: State):
        self.num_steps, self.k = num_steps, k
        self.obs = torch.zeros(num_steps, k, in_dim)
        self.actions = torch.zeros(num_steps, k, act_dim)
        self.logprobs = torch.zeros(num_steps, k)
        self.rewards = torch.zeros(num_steps, k)
        self.values = torch.zeros(num_steps, k)
        self.starts = torch.zeros(num_steps, k, dtype=torch.bool)
        # state_template tensors are [K, 1, ...] (one stream per seed during the rollout)
        self.states = {key: torch.zeros(num_steps, k, *v.shape[2:]) for key, v in state_template.items()}
        self.advantages = torch.zeros(num_steps, k)
        self.returns = torch.zeros(num_steps, k)

    def store(self, t: int, obs: Tensor, start: Tensor, state: State) -> None:
        self.obs[t] = obs
        self.starts[t] = start
        for key, v in state.items():
            self.states[key][t] = v[:, 0]

    def gather(self, name: str, tidx: Tensor) -> Tensor:
        """``getattr(self, name)`` at time indices ``tidx [L, K, B]`` of each seed -> ``[L, K, B, ...]``."""
        kidx = torch.arange(self.k).view(1, self.k, 1)
        return getattr(self, name)[tidx, kidx]

    def gather_state(self, t0: Tensor) -> State:
        """Stored states at times ``t0 [K, B]`` -> each ``[K, B, ...]``."""
        kidx = torch.arange(self.k).view(self.k, 1)
        return {key: v[t0, kidx] for key, v in self.states.items()}


def step_minibatches(rng: list[np.random.Generator], num_steps: int, num_minibatches: int) -> Tensor:
    """CleanRL's shuffled single steps: ``[M, K, num_steps // M]`` time indices, one permutation per seed."""
    perms = np.stack([g.permutation(num_steps) for g in rng], axis=0)  # [K, T]
    size = num_steps // num_minibatches
    return torch.as_tensor(perms.reshape(len(rng), num_minibatches, size).transpose(1, 0, 2).copy())


def segment_minibatches(
    rng: list[np.random.Generator], num_steps: int, seq_len: int, num_minibatches: int
) -> Tensor:
    """Segment start times ``[M, K, S]``: each seed's segments of ``seq_len`` shuffled into M minibatches."""
    n_seg = num_steps // seq_len
    perms = np.stack([g.permutation(n_seg) for g in rng], axis=0) * seq_len  # [K, n_seg]
    per_mb = n_seg // num_minibatches
    return torch.as_tensor(perms.reshape(len(rng), num_minibatches, per_mb).transpose(1, 0, 2).copy())
