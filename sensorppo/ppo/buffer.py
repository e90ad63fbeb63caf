"""Preallocated rollout storage for K seeds, and the minibatch index plans of PPO updates.

Every step stores the encoder state *entering* that step, so training can restart the encoder at any
step: the start of a segment, or ``burn_in`` steps before it.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from sensorppo.encoders import State


@dataclass(frozen=True)
class Minibatch:
    """One PPO minibatch, every field ``[L, K, B, ...]`` (L = 1 for single steps, seq_len for segments)."""

    obs: Tensor
    starts: Tensor
    actions: Tensor
    logprobs: Tensor
    values: Tensor
    advantages: Tensor
    returns: Tensor
    state: State
    """Encoder state entering the first step of each segment, ``[K, B, ...]`` ({} for stateless encoders)."""


class RolloutBuffer:
    """``[T, K, ...]`` tensors for one rollout of ``T`` steps of each of ``K`` seeds."""

    FIELDS = ("obs", "actions", "logprobs", "rewards", "values", "starts", "advantages", "returns")

    def __init__(self, num_steps: int, k: int, in_dim: int, act_dim: int, state_template: State,
                 device: torch.device | str = "cpu", discrete: bool = False):
        """``discrete``: actions are integers ``[T, K]`` (int64; ``act_dim`` is then the number of
        actions), otherwise float vectors ``[T, K, act_dim]``."""
        self.num_steps, self.k = num_steps, k
        self.device = torch.device(device)
        z = {"device": self.device}
        self.obs = torch.zeros(num_steps, k, in_dim, **z)
        self.actions = (torch.zeros(num_steps, k, dtype=torch.int64, **z) if discrete
                        else torch.zeros(num_steps, k, act_dim, **z))
        self.logprobs = torch.zeros(num_steps, k, **z)
        self.rewards = torch.zeros(num_steps, k, **z)
        self.values = torch.zeros(num_steps, k, **z)
        self.starts = torch.zeros(num_steps, k, dtype=torch.bool, **z)
        # state_template tensors are [K, 1, ...] (one stream per seed during the rollout)
        self.states = {key: torch.zeros(num_steps, k, *v.shape[2:], **z) for key, v in state_template.items()}
        self.advantages = torch.zeros(num_steps, k, **z)
        self.returns = torch.zeros(num_steps, k, **z)

    def to(self, device: torch.device | str) -> RolloutBuffer:
        """A copy of this rollout on ``device`` (the update's, when the rollout ran on another)."""
        out = copy.copy(self)
        out.device = torch.device(device)
        for name in self.FIELDS:
            setattr(out, name, getattr(self, name).to(out.device, non_blocking=True))
        out.states = {key: v.to(out.device, non_blocking=True) for key, v in self.states.items()}
        return out

    def add(self, t: int, *, obs: Tensor, start: Tensor, state: State, action: Tensor, logprob: Tensor,
            value: Tensor, reward: Tensor) -> None:
        """Record rollout step ``t`` of every seed: what the policy saw (``obs [K, D]``, ``start [K]``, the
        encoder ``state`` entering the step, each ``[K, 1, ...]``), what it did (``action [K, A]``, or ``[K]`` integers,
        ``logprob [K]``, ``value [K]``) and the learning reward ``[K]`` it got."""
        self.obs[t] = obs
        self.starts[t] = start
        for key, v in state.items():
            self.states[key][t] = v[:, 0]
        self.actions[t] = action
        self.logprobs[t] = logprob
        self.values[t] = value
        self.rewards[t] = reward

    def set_targets(self, advantages: Tensor, returns: Tensor) -> None:
        """GAE advantages and returns ``[T, K]`` for the update."""
        self.advantages, self.returns = advantages, returns

    def minibatch(self, tidx: Tensor, state: State | None = None) -> Minibatch:
        """The stored steps at time indices ``tidx [L, K, B]`` of each seed, each field ``[L, K, B, ...]``."""
        kidx = torch.arange(self.k, device=tidx.device).view(1, self.k, 1)
        return Minibatch(obs=self.obs[tidx, kidx], starts=self.starts[tidx, kidx],
                         actions=self.actions[tidx, kidx], logprobs=self.logprobs[tidx, kidx],
                         values=self.values[tidx, kidx], advantages=self.advantages[tidx, kidx],
                         returns=self.returns[tidx, kidx], state={} if state is None else state)

    def inputs(self, tidx: Tensor) -> tuple[Tensor, Tensor]:
        """Observations and episode starts at ``tidx [L, K, B]`` (what a burn-in replays)."""
        kidx = torch.arange(self.k, device=tidx.device).view(1, self.k, 1)
        return self.obs[tidx, kidx], self.starts[tidx, kidx]

    def gather_state(self, t0: Tensor) -> State:
        """Stored states at times ``t0 [K, B]`` -> each ``[K, B, ...]``."""
        kidx = torch.arange(self.k, device=t0.device).view(self.k, 1)
        return {key: v[t0, kidx] for key, v in self.states.items()}


def _permutations(rng: list[np.random.Generator], n: int, draw: Sequence[bool] | None) -> np.ndarray:
    """One permutation of ``range(n)`` per seed; seeds with ``draw[k]`` False get the identity, drawing nothing
    (a seed that stopped its epochs must leave its generator where the same seed run alone would)."""
    draw = [True] * len(rng) if draw is None else list(draw)
    return np.stack([g.permutation(n) if d else np.arange(n) for g, d in zip(rng, draw, strict=True)], axis=0)


def step_minibatches(rng: list[np.random.Generator], num_steps: int, num_minibatches: int,
                     draw: Sequence[bool] | None = None) -> Tensor:
    """CleanRL's shuffled single steps: ``[M, K, num_steps // M]`` time indices, one permutation per seed."""
    perms = _permutations(rng, num_steps, draw)  # [K, T]
    size = num_steps // num_minibatches
    return torch.from_numpy(perms.reshape(len(rng), num_minibatches, size).transpose(1, 0, 2).copy())


def segment_minibatches(
    rng: list[np.random.Generator], num_steps: int, seq_len: int, num_minibatches: int,
    draw: Sequence[bool] | None = None,
) -> Tensor:
    """Segment start times ``[M, K, S]``: each seed's segments of ``seq_len`` shuffled into M minibatches."""
    n_seg = num_steps // seq_len
    perms = _permutations(rng, n_seg, draw) * seq_len  # [K, n_seg]
    per_mb = n_seg // num_minibatches
    return torch.from_numpy(perms.reshape(len(rng), num_minibatches, per_mb).transpose(1, 0, 2).copy())
