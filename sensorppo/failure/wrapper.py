"""A gymnasium wrapper that applies the two-layer failure model to any flat Box observation."""

from __future__ import annotations

import copy
import math
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sensorppo.failure.model import FailureParams, GroupsSpec
from sensorppo.failure.presets import resolve_failure
from sensorppo.failure.process import MaskProcess, failure_rng
from sensorppo.failure.settings import apply_mask


class SensorFailure(gym.Wrapper[np.ndarray, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """Hide failed features and (by default) append the 0/1 mask to the observation.

    The observation becomes ``concat(where(mask, obs, fill_value), mask)`` as float32, whatever the
    env's dtype (the mask is exactly representable and the agents consume float32). Feature bounds are
    widened to include ``fill_value``; the mask part lies in [0, 1]. ``info["sensor_mask"]`` carries the
    mask of the returned observation.

    Parameters: the probabilities and ``groups`` default to ``None``, meaning "take the preset's value";
    the preset defaults to ``"paper"`` (0.01 / 0.90 / 0.55 / 0.90, 3 contiguous groups), so
    ``SensorFailure(env)`` is the paper setting and ``SensorFailure(env, preset="mixed", p_fail=0.2)``
    overrides one field of a preset. ``preset`` may also be a :class:`FailureParams`.

    Seeding: ``reset(seed=s)`` reseeds the failure generator with ``failure_rng(s)``, a stream disjoint
    from the env's own. A first reset without a seed derives one from a copy of ``env.np_random`` (so it
    is reproducible whenever the env is, and the env's stream is left untouched). Every episode reset
    redraws the failure state with ``start`` ("stationary" or "all_up").
    """

    def __init__(
        self,
        env: gym.Env,
        p_fail: float | None = None,
        p_recover: float | None = None,
        p_group_fail: float | None = None,
        p_group_recover: float | None = None,
        groups: GroupsSpec | None = None,
        preset: str | FailureParams | None = None,
        append_mask: bool = True,
        fill_value: float = 0.0,
        start: str = "stationary",
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, p_fail=p_fail, p_recover=p_recover, p_group_fail=p_group_fail,
            p_group_recover=p_group_recover, groups=groups, preset=preset, append_mask=append_mask,
            fill_value=fill_value, start=start,
        )
        gym.Wrapper.__init__(self, env)
        space = env.observation_space
        if not isinstance(space, spaces.Box) or len(space.shape) != 1:
            raise TypeError(
                f"SensorFailure needs a flat 1-D Box observation space, got {space}; "
                "flatten the observation first (e.g. gymnasium.wrappers.FlattenObservation)"
            )
        if not math.isfinite(float(fill_value)):
            raise ValueError(f"fill_value must be finite, got {fill_value}")
        self.params = resolve_failure(
            "paper" if preset is None else preset, p_fail=p_fail, p_recover=p_recover,
            p_group_fail=p_group_fail, p_group_recover=p_group_recover, groups=groups,
        )
        self.obs_dim = int(space.shape[0])
        self.append_mask = bool(append_mask)
        self.fill_value = float(fill_value)
        # Placeholder generator; replaced at the first reset (seeded or derived from the env).
        self.process = MaskProcess(self.params, self.obs_dim, failure_rng(0), start=start)
        self._rng_ready = False

        low = np.minimum(space.low.astype(np.float64), self.fill_value)
        high = np.maximum(space.high.astype(np.float64), self.fill_value)
        if self.append_mask:
            low = np.concatenate([low, np.zeros(self.obs_dim)])
            high = np.concatenate([high, np.ones(self.obs_dim)])
        self.observation_space = spaces.Box(low.astype(np.float32), high.astype(np.float32),
                                            dtype=np.float32)

    def _observe(self, obs: np.ndarray, mask: np.ndarray) -> np.ndarray:
        seen = apply_mask(np.asarray(obs, dtype=np.float64), mask, self.append_mask, self.fill_value)
        return seen.astype(np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset the env and redraw the failure state; see the class docstring for seeding."""
        obs, info = self.env.reset(seed=seed, options=options)
        if seed is not None:
            self.process.rng = failure_rng(seed)
        elif not self._rng_ready:
            # Draw from a copy: the env's own random stream must not shift because of the wrapper.
            probe = copy.deepcopy(self.env.np_random)
            self.process.rng = failure_rng(int(probe.integers(2**63)))
        self._rng_ready = True
        mask = self.process.reset()
        info = dict(info)
        info["sensor_mask"] = mask.copy()
        return self._observe(obs, mask), info

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the env and the failure process together."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        mask = self.process.step()
        info = dict(info)
        info["sensor_mask"] = mask.copy()
        return self._observe(obs, mask), reward, terminated, truncated, info
