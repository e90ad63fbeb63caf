"""A gymnasium wrapper that applies the two-layer failure model to any flat Box observation."""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sensorppo.failure.faults import fault_rng
from sensorppo.failure.group_faults import feature_faults, make_fault_model
from sensorppo.failure.model import FailureParams, GroupsSpec
from sensorppo.failure.observe import failure_step, finite_readings
from sensorppo.failure.process import MaskProcess, failure_rng
from sensorppo.failure.settings import (
    FailureSettings,
    apply_mask,
    parse_condition,
    resolve_mask_visible,
    resolve_params,
)
from sensorppo.failure.timing import TIMING_STREAM, make_timing_model

# The wrapper's flat fault arguments and the FaultSpec fields they set.
_FAULT_FIELDS = {"fault": "kind", "fault_scale": "scale", "drift_kind": "drift_kind", "drift_reset": "drift_reset"}


class SensorFailure(gym.Wrapper[np.ndarray, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """Hide failed features and (by default) append the 0/1 mask to the observation.

    The observation becomes ``concat(where(mask, obs, reading), mask)`` as float32, whatever the env's
    dtype (the mask is exactly representable and the agents consume float32). ``reading`` is what a
    faulty sensor reports: ``fill_value`` (0) for the default fault ``zero``; for ``hold`` its last healthy
    reading (``fill_value`` before the first); for ``noise`` and ``drift`` the true reading plus noise or a
    growing bias, in the units of the observation the wrapper gets (see :mod:`sensorppo.failure.faults`);
    for ``sample`` a draw from a running estimate of the sensor's healthy readings (mean and variance,
    kept across episodes, restarted by a seeded reset). Feature bounds are widened to include
    ``fill_value`` (to all reals for noise, drift and sample); the mask part lies in [0, 1].
    ``info["sensor_mask"]`` carries the failure chains' mask of the returned observation.

    Delayed and slow sensors (a condition file's ``delay``, ``delay_max``, ``period``, ``phase``,
    ``stale_mask``; :mod:`sensorppo.failure.timing`) report earlier readings. ``nan_as_failure=True``: a
    non-finite reading from the env counts as that sensor failing at the step it is reported (mask bit 0,
    the fault's reading); ``info["nan_readings"]`` counts the env's non-finite readings of the episode so
    far. Without it a non-finite reading passes through as the env gave it.

    Parameters: the probabilities, ``groups`` and the fault arguments default to ``None``, meaning "take
    the preset's value"; the preset defaults to ``"paper"`` (0.01 / 0.90 / 0.55 / 0.90, 3 contiguous
    groups, fault zero), so ``SensorFailure(env)`` is the paper setting and
    ``SensorFailure(env, preset="mixed", p_fail=0.2)`` overrides one field of a preset. ``preset`` may be
    a failure condition (``"paper+hold"``, ``"velocity-only"`` on the MuJoCo v4 tasks) or a
    :class:`FailureParams`. ``mask_visible`` (``append_mask`` is its older name; both given must agree)
    decides whether the mask is appended; default True unless the condition says ``+hidden``.

    Seeding: ``reset(seed=s)`` reseeds the failure generator with ``failure_rng(s)``, a stream disjoint
    from the env's own, and the fault generator with ``failure_rng(s, stream=1)``. A first reset without a
    seed derives one from a copy of ``env.np_random`` (so it is reproducible whenever the env is, and the
    env's stream is left untouched). Every episode reset redraws the failure state with ``start``
    ("stationary" or "all_up") and clears the fault state. The delay jitter draws from
    ``failure_rng(s, stream=2)``.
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
        append_mask: bool | None = None,
        fill_value: float = 0.0,
        start: str = "stationary",
        fault: str | None = None,
        fault_scale: float | None = None,
        drift_kind: str | None = None,
        drift_reset: bool | None = None,
        mask_visible: bool | None = None,
        nan_as_failure: bool = False,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, p_fail=p_fail, p_recover=p_recover, p_group_fail=p_group_fail,
            p_group_recover=p_group_recover, groups=groups, preset=preset, append_mask=append_mask,
            fill_value=fill_value, start=start, fault=fault, fault_scale=fault_scale, drift_kind=drift_kind,
            drift_reset=drift_reset, mask_visible=mask_visible, nan_as_failure=nan_as_failure,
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
        self.obs_dim = int(space.shape[0])
        given = {"fault": fault, "fault_scale": fault_scale, "drift_kind": drift_kind, "drift_reset": drift_reset}
        faults = {k: v for k, v in given.items() if v is not None}
        condition = "paper" if preset is None else preset
        said_visible = None
        if isinstance(condition, FailureParams):
            base = condition
            if faults:
                base = dataclasses.replace(base, fault=dataclasses.replace(
                    base.fault, **{_FAULT_FIELDS[k]: v for k, v in faults.items()}))
        else:
            said_visible = parse_condition(condition).mask_visible
            env_id = env.spec.id if env.spec is not None else None
            base = FailureSettings(preset=condition, env=env_id, start=start, **faults).resolve(self.obs_dim)
        self.params = resolve_params(base, {"p_fail": p_fail, "p_recover": p_recover, "p_group_fail": p_group_fail,
                                            "p_group_recover": p_group_recover, "groups": groups})
        self.append_mask = resolve_mask_visible(default=True, append_mask=append_mask, mask_visible=mask_visible,
                                                condition=said_visible)
        self.fill_value = float(fill_value)
        # Placeholder generators; replaced at the first reset (seeded or derived from the env).
        self.process = MaskProcess(self.params, self.obs_dim, failure_rng(0), start=start)
        self.faults = make_fault_model(self.params, 1, self.obs_dim, [fault_rng(0)], self.fill_value)
        self.timing = make_timing_model(self.params.sensor_timings(self.obs_dim), 1,
                                        [failure_rng(0, TIMING_STREAM)])
        if not isinstance(nan_as_failure, bool | np.bool_):
            raise ValueError(f"nan_as_failure must be True or False, got {nan_as_failure!r}")
        self.nan_as_failure = bool(nan_as_failure)
        self.nan_readings = 0  # non-finite readings of this episode so far
        self._rng_ready = False

        low = np.minimum(space.low.astype(np.float64), self.fill_value)
        high = np.maximum(space.high.astype(np.float64), self.fill_value)
        if any(s.kind in ("noise", "drift", "sample") for s in feature_faults(self.params, self.obs_dim)):
            # a reading plus noise or bias can leave the env's bounds
            low, high = np.full(self.obs_dim, -np.inf), np.full(self.obs_dim, np.inf)
        if self.append_mask:
            low = np.concatenate([low, np.zeros(self.obs_dim)])
            high = np.concatenate([high, np.ones(self.obs_dim)])
        self.observation_space = spaces.Box(low.astype(np.float32), high.astype(np.float32),
                                            dtype=np.float32)

    def _observe(self, obs: np.ndarray, mask: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        features = np.asarray(obs, dtype=np.float64)
        if self.faults is None and self.timing is None and not self.nan_as_failure:
            return apply_mask(features, mask, self.append_mask, self.fill_value).astype(np.float32)
        valid = None
        if self.nan_as_failure:
            features, valid = finite_readings(features, self.fill_value)
            self.nan_readings += 0 if valid is None else int((~valid).sum())
            info["nan_readings"] = self.nan_readings
        seen = failure_step(features[None], mask[None], append_mask=self.append_mask, faults=self.faults,
                            timing=self.timing, valid=None if valid is None else valid[None],
                            fill_value=self.fill_value)
        return seen[0].astype(np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset the env and redraw the failure state; see the class docstring for seeding."""
        obs, info = self.env.reset(seed=seed, options=options)
        fault_seed = None
        if seed is not None:
            self.process.rng = failure_rng(seed)
            fault_seed = seed
        elif not self._rng_ready:
            # Draw from a copy: the env's own random stream must not shift because of the wrapper.
            probe = copy.deepcopy(self.env.np_random)
            fault_seed = int(probe.integers(2**63))
            self.process.rng = failure_rng(fault_seed)
        self._rng_ready = True
        mask = self.process.reset()
        if self.faults is not None:  # a new episode: nothing held, no bias; reseeded along with the masks
            self.faults.reset(rngs=None if fault_seed is None else [fault_rng(fault_seed)],
                              forget=fault_seed is not None)
        if self.timing is not None:  # a new episode: no readings yet
            self.timing.reset(rngs=None if fault_seed is None else [failure_rng(fault_seed, TIMING_STREAM)])
        self.nan_readings = 0
        info = dict(info)
        info["sensor_mask"] = mask.copy()
        return self._observe(obs, mask, info), info

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the env and the failure process together."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        mask = self.process.step()
        info = dict(info)
        info["sensor_mask"] = mask.copy()
        return self._observe(obs, mask, info), reward, terminated, truncated, info
