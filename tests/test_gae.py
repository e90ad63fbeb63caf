"""GAE against a hand-computed example and against a reference loop with terminations and truncations."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sensorppo.ppo.gae import compute_gae


def _t(x):
    return torch.tensor(x, dtype=torch.float32)


def test_three_step_hand_computed():
    rewards, values = _t([1.0, 1.0, 1.0]), _t([0.5, 0.5, 0.5])
    adv, ret = compute_gae(rewards, values, torch.tensor([True, False, False]), _t(0.5), torch.tensor(False),
                           gamma=0.9, gae_lambda=0.8)
    # delta = 1 + 0.9*0.5 - 0.5 = 0.95 at every step; A1 = 0.95 + 0.72*0.95; A0 = 0.95 + 0.72*A1
    np.testing.assert_allclose(adv.numpy(), [2.12648, 1.634, 0.95], rtol=1e-6)
    np.testing.assert_allclose(ret.numpy(), adv.numpy() + 0.5, rtol=1e-6)


def test_three_step_with_episode_end():
    # observation 2 starts a new episode, so step 1 was the last of its episode: no bootstrap from V(s2)
    adv, _ = compute_gae(_t([1.0, 1.0, 1.0]), _t([0.5, 0.5, 0.5]), torch.tensor([True, False, True]), _t(0.5),
                         torch.tensor(False), gamma=0.9, gae_lambda=0.8)
    np.testing.assert_allclose(adv.numpy(), [0.95 + 0.72 * 0.5, 0.5, 0.95], rtol=1e-6)


def _reference(rewards, values, next_values, terminated, truncated, final_values, gamma, lam, bootstrap):
    """Textbook GAE over explicit transitions (s_t, r_t, s_{t+1}) with the two kinds of episode end."""
    n = len(rewards)
    adv = np.zeros(n)
    running = 0.0
    for t in reversed(range(n)):
        done = terminated[t] or truncated[t]
        if terminated[t]:
            boot = 0.0
        elif truncated[t]:
            boot = final_values[t] if bootstrap else 0.0
        else:
            boot = next_values[t]
        delta = rewards[t] + gamma * boot - values[t]
        running = delta + gamma * lam * (0.0 if done else 1.0) * running
        adv[t] = running
    return adv


@pytest.mark.parametrize("bootstrap", [False, True])
def test_matches_reference_with_terminations_and_truncations(bootstrap):
    rng = np.random.default_rng(0)
    n, gamma, lam = 60, 0.99, 0.95
    rewards = rng.normal(size=n)
    v = rng.normal(size=n + 1)  # V(s_0..s_n) along the stored observations
    terminated = rng.random(n) < 0.08
    truncated = (rng.random(n) < 0.08) & ~terminated
    final_values = rng.normal(size=n)  # V(final obs) at truncations
    ref = _reference(rewards, v[:-1], v[1:], terminated, truncated, final_values, gamma, lam, bootstrap)
    # The trainer's convention: starts[t] marks the first observation of an episode; a bootstrapped
    # truncation adds gamma * V(final obs) to the reward.
    done = terminated | truncated
    starts = np.concatenate([[True], done[:-1]])
    r = rewards + (gamma * final_values * truncated if bootstrap else 0.0)
    adv, ret = compute_gae(torch.tensor(r), torch.tensor(v[:-1]), torch.tensor(starts), torch.tensor(v[-1]),
                           torch.tensor(done[-1]), gamma, lam)
    np.testing.assert_allclose(adv.numpy(), ref, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(ret.numpy(), ref + v[:-1], rtol=1e-10, atol=1e-10)


def test_batched_columns_are_independent():
    rng = np.random.default_rng(1)
    r, v = torch.tensor(rng.normal(size=(20, 3))), torch.tensor(rng.normal(size=(20, 3)))
    s = torch.tensor(rng.random((20, 3)) < 0.1)
    nv, ns = torch.tensor(rng.normal(size=3)), torch.tensor([False, True, False])
    adv, _ = compute_gae(r, v, s, nv, ns, 0.99, 0.95)
    for j in range(3):
        col, _ = compute_gae(r[:, j], v[:, j], s[:, j], nv[j], ns[j], 0.99, 0.95)
        torch.testing.assert_close(adv[:, j], col)
