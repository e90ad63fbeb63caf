"""Measured degradation: the same policy with full and with masked observations, from the same starts.

By the performance-difference lemma, the expected discounted return gap between the full-observation
and the masked policy from a start s_0 is E[sum_t gamma^t Delta_t] (Delta_t as in the theorem, along the
masked trajectory), which is at most mu_S = E[S]. So the measured discounted loss estimates a quantity
that the theorem's mean bound must dominate (when the constants are right).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import stats

from sensorppo.failure import FailureParams, MaskProcess, apply_mask
from sensorppo.seeds import failure_rng

RolloutFn = Callable[[int, bool], np.ndarray]
"""``rollout_fn(env_seed, masked) -> rewards [T]`` of one episode from the start ``env_seed`` gives."""


def discounted_sum(rewards: np.ndarray, gamma: float) -> float:
    """sum_t gamma^t r_t."""
    r = np.asarray(rewards, dtype=np.float64).reshape(-1)
    return float(np.sum(r * gamma ** np.arange(len(r))))


def _interval(values: np.ndarray, confidence: float, n_resamples: int, seed: int) -> dict[str, float]:
    mean = float(values.mean())
    if np.ptp(values) == 0.0:  # a constant sample: the bootstrap (BCa) is undefined, the CI is the point
        return {"mean": mean, "ci_low": mean, "ci_high": mean}
    res = stats.bootstrap((values,), np.mean, confidence_level=confidence, n_resamples=n_resamples,
                          method="BCa", random_state=np.random.default_rng(seed))
    low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
    if not (np.isfinite(low) and np.isfinite(high)):  # BCa can fail on very skewed tiny samples
        res = stats.bootstrap((values,), np.mean, confidence_level=confidence, n_resamples=n_resamples,
                              method="percentile", random_state=np.random.default_rng(seed))
        low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
    return {"mean": mean, "ci_low": low, "ci_high": high}


def measured_degradation(
    rollout_fn: RolloutFn,
    env_seeds: Sequence[int],
    gamma: float,
    confidence: float = 0.95,
    n_resamples: int = 2000,
    bootstrap_seed: int = 0,
) -> dict[str, Any]:
    """Run each start with full and with masked observations and summarize the paired gaps.

    Per episode k: ``discounted_loss_k = sum_t gamma^t r_full_t - sum_t gamma^t r_masked_t`` (an episode
    that ends early contributes zeros afterwards) and ``return_gap_k`` = the undiscounted return gap.
    Each gets its mean and a bootstrap CI over episodes (``scipy.stats.bootstrap``, BCa).
    """
    seeds = [int(s) for s in env_seeds]
    if len(seeds) < 2:
        raise ValueError(f"need at least 2 env seeds for a bootstrap interval, got {len(seeds)}")
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma must be in (0, 1], got {gamma}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    disc_full, disc_masked, ret_full, ret_masked = [], [], [], []
    for s in seeds:
        full, masked = np.asarray(rollout_fn(s, False)), np.asarray(rollout_fn(s, True))
        disc_full.append(discounted_sum(full, gamma))
        disc_masked.append(discounted_sum(masked, gamma))
        ret_full.append(float(full.sum()))
        ret_masked.append(float(masked.sum()))
    loss = np.array(disc_full) - np.array(disc_masked)
    gap = np.array(ret_full) - np.array(ret_masked)
    return {
        "n_episodes": len(seeds),
        "gamma": gamma,
        "confidence": confidence,
        "discounted_loss": _interval(loss, confidence, n_resamples, bootstrap_seed),
        "return_gap": _interval(gap, confidence, n_resamples, bootstrap_seed),
        "discounted_return_full": float(np.mean(disc_full)),
        "discounted_return_masked": float(np.mean(disc_masked)),
        "return_full": float(np.mean(ret_full)),
        "return_masked": float(np.mean(ret_masked)),
        "per_episode": {"env_seed": seeds, "discounted_loss": loss.tolist(), "return_gap": gap.tolist()},
    }


# ----- rollouts of a Markov policy on a gymnasium env ----------------------------------------------------


@dataclass
class Trajectory:
    """One episode: raw observations, unmasked normalized features, masks, policy inputs and rewards."""

    raw_obs: np.ndarray
    features: np.ndarray
    masks: np.ndarray
    inputs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: bool
    snapshots: list[Any] = field(default_factory=list)


class PolicyRollout:
    """Episodes of a Markov policy with the training pipeline's observation path, masked or not.

    ``normalize(raw_obs) -> features`` is the frozen observation normalization (and clip);
    ``policy(inputs [N, D_in]) -> actions [N, A]`` the deterministic (mean) action. Masked episodes zero
    failed features and, with ``append_mask``, append the 0/1 mask; full episodes use mask = 1. The mask
    process of start ``env_seed`` uses ``failure_rng(env_seed)``, the generator the failure wrapper uses
    after ``reset(seed=env_seed)``. Actions are clipped to the action space. Calling the object
    satisfies the :data:`RolloutFn` protocol.
    """

    def __init__(
        self,
        env: Any,
        policy: Callable[[np.ndarray], np.ndarray],
        normalize: Callable[[np.ndarray], np.ndarray],
        params: FailureParams,
        append_mask: bool,
        max_steps: int = 1000,
        failure_start: str = "stationary",
        snapshot: Callable[[], Any] | None = None,
    ) -> None:
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        self.env, self.policy, self.normalize = env, policy, normalize
        self.params, self.append_mask = params, bool(append_mask)
        self.max_steps, self.failure_start = int(max_steps), failure_start
        self.snapshot = snapshot
        self.obs_dim = int(np.prod(env.observation_space.shape))

    def inputs(self, features: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """The policy input for ``features`` seen through ``mask``."""
        return apply_mask(features, mask, self.append_mask)

    def episode(self, env_seed: int, masked: bool, record_snapshots: bool = False) -> Trajectory:
        """One episode from ``env.reset(seed=env_seed)``."""
        process = MaskProcess(self.params, self.obs_dim, failure_rng(int(env_seed)), start=self.failure_start)
        obs, _ = self.env.reset(seed=int(env_seed))
        mask = process.reset() if masked else np.ones(self.obs_dim, dtype=np.float32)
        raw, feats, masks, inputs, actions, rewards, snaps = [], [], [], [], [], [], []
        terminated = False
        low, high = self.env.action_space.low, self.env.action_space.high
        for _ in range(self.max_steps):
            obs = np.asarray(obs, dtype=np.float64).reshape(-1)
            f = np.asarray(self.normalize(obs), dtype=np.float64)
            x = self.inputs(f, mask)
            if record_snapshots and self.snapshot is not None:
                snaps.append(self.snapshot())
            a = np.asarray(self.policy(x[None]), dtype=np.float64).reshape(-1)
            raw.append(obs), feats.append(f), masks.append(mask), inputs.append(x), actions.append(a)
            obs, reward, terminated, truncated, _ = self.env.step(np.clip(a, low, high))
            rewards.append(float(reward))
            if terminated or truncated:
                break
            if masked:
                mask = process.step()
        return Trajectory(
            raw_obs=np.asarray(raw), features=np.asarray(feats), masks=np.asarray(masks),
            inputs=np.asarray(inputs), actions=np.asarray(actions), rewards=np.asarray(rewards),
            terminated=bool(terminated), snapshots=snaps,
        )

    def __call__(self, env_seed: int, masked: bool) -> np.ndarray:
        return self.episode(env_seed, masked).rewards
