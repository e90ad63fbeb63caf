"""Generalized advantage estimation as a pure function over ``[T, ...]`` arrays."""

from __future__ import annotations

import torch
from torch import Tensor


def compute_gae(
    rewards: Tensor,
    values: Tensor,
    episode_starts: Tensor,
    next_value: Tensor,
    next_episode_start: Tensor,
    gamma: float,
    gae_lambda: float,
) -> tuple[Tensor, Tensor]:
    """CleanRL's GAE: returns ``(advantages, returns)``, both shaped like ``rewards`` ``[T, ...]``.

    ``episode_starts[t]`` is 1 where observation ``t`` began an episode (CleanRL's stored ``dones[t]``);
    the episode that step ``t`` belongs to ended at ``t`` iff ``episode_starts[t + 1]`` (or
    ``next_episode_start`` for the last step). No value is bootstrapped across that boundary: time-limit
    truncations that should bootstrap are handled by adding ``gamma * V(final obs)`` to the reward.
    """
    if rewards.device.type != "cpu":
        # 2048 steps of a few tiny ops are ~10^4 kernel launches on a GPU: the CPU does them faster, and
        # elementwise float arithmetic gives the same numbers there.
        adv, ret = compute_gae(rewards.cpu(), values.cpu(), episode_starts.cpu(), next_value.cpu(),
                               next_episode_start.cpu(), gamma, gae_lambda)
        return adv.to(rewards.device), ret.to(rewards.device)
    num_steps = rewards.shape[0]
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    starts = episode_starts.to(rewards.dtype)
    for t in reversed(range(num_steps)):
        if t == num_steps - 1:
            nonterminal = 1.0 - next_episode_start.to(rewards.dtype)
            next_values = next_value
        else:
            nonterminal = 1.0 - starts[t + 1]
            next_values = values[t + 1]
        delta = rewards[t] + gamma * next_values * nonterminal - values[t]
        last = delta + gamma * gae_lambda * nonterminal * last
        advantages[t] = last
    return advantages, advantages + values
