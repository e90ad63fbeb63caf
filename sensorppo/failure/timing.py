"""Time in sensors: delayed readings, slow (sample-and-hold) sensors and delay jitter.

A sensor's *timing* says which of its true readings it reports at each step, before the failure chains
decide whether it reports anything (a failure hides the delayed reading):

- ``period = r`` (default 1), ``phase = p`` (default 0, ``0 <= p < r``): the sensor takes a fresh reading
  at the steps ``t >= p`` with ``(t - p) % r == 0`` and holds it in between (sample-and-hold);
- ``delay = d`` (default 0): each reading arrives ``d`` steps after it was taken; ``delay_max = D > d`` adds
  jitter, every reading's delay drawn uniformly from ``{d, ..., D}`` (from a stream of its own);
- at step ``t`` the sensor reports the newest reading that has arrived (a reading overtaken by a newer one
  is never reported, as a driver that keeps the latest packet does); until the first one arrives, the
  episode's first reading (step 0). Without jitter this is the reading of step ``max(tau - d, 0)``, ``tau``
  the last sampling step at or before ``t - d``; for ``period = 1`` the reading ``d`` steps back.
- ``stale_mask = true``: the mask bit shown to the policy is also 0 at the steps where no new reading
  arrived (the reading is stale); by default it stays 1 (stale is not missing). The value shown is the
  held reading either way, and the failure chains are untouched.

Timing belongs to the sensor model (condition files, the wrapper, the training and evaluation pipelines),
never to the policy: a deployed or exported policy takes the readings as its sensors deliver them.
:class:`TimingModel` keeps the state of ``n`` envs; each keeps the last ``D + 1`` readings. The closed
forms per sensor (:func:`timing_forms`) are the steady-state age of the reported reading and the share of
steps that bring a new reading.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

MAX_DELAY = 1_000
"""The largest ``delay`` / ``delay_max`` (steps): every env keeps that many readings per sensor."""
MAX_PERIOD = 1_000
"""The largest ``period`` (steps)."""
TIMING_STREAM = 2
"""The ``failure_rng`` stream of the delay jitter (masks use stream 0, fault readings stream 1)."""
TIMING_KEYS = ("delay", "delay_max", "period", "phase", "stale_mask")
"""The keys of a sensor's timing, in condition files and :class:`SensorTiming`."""
_NEVER = np.iinfo(np.int64).max // 4  # the arrival step of a step that took no reading


def _whole(value: Any, name: str, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not low <= value <= high:
        raise ValueError(f"{name} must be a whole number of steps in [{low}, {high}], got {value!r}")
    return int(value)


@dataclass(frozen=True)
class SensorTiming:
    """When a sensor's readings are taken and arrive (see the module docstring); the default is instant."""

    delay: int = 0
    """Steps from taking a reading to reporting it (the smallest delay with jitter)."""
    delay_max: int | None = None
    """The largest delay: with ``delay_max > delay`` each reading's delay is drawn from {delay..delay_max};
    None means ``delay`` (no jitter)."""
    period: int = 1
    """A fresh reading every ``period`` steps, held in between."""
    phase: int = 0
    """The first sampling step, ``0 <= phase < period``."""
    stale_mask: bool = False
    """Show the mask bit as 0 at the steps that bring no new reading."""

    def __post_init__(self) -> None:
        delay = _whole(self.delay, "delay", 0, MAX_DELAY)
        top = delay if self.delay_max is None else _whole(self.delay_max, "delay_max", 0, MAX_DELAY)
        if top < delay:
            raise ValueError(f"delay_max must be >= delay ({delay}), got {top}")
        period = _whole(self.period, "period", 1, MAX_PERIOD)
        phase = _whole(self.phase, "phase", 0, MAX_PERIOD)
        if phase >= period:
            raise ValueError(f"phase must be in [0, period) = [0, {period}), got {phase}")
        if not isinstance(self.stale_mask, bool | np.bool_):
            raise ValueError(f"stale_mask must be true or false, got {self.stale_mask!r}")
        for name, value in (("delay", delay), ("delay_max", top), ("period", period), ("phase", phase),
                            ("stale_mask", bool(self.stale_mask))):
            object.__setattr__(self, name, value)

    @property
    def instant(self) -> bool:
        """Every step reports that step's reading: nothing to keep."""
        return self.delay_max == 0 and self.period == 1

    @property
    def jitter(self) -> bool:
        """Whether the delays are drawn (``delay_max > delay``)."""
        return bool(self.delay_max > self.delay)  # type: ignore[operator]

    def describe(self) -> dict[str, Any]:
        """The keys that differ from the instant default, by name."""
        return {k: getattr(self, k) for k in TIMING_KEYS if getattr(self, k) != getattr(INSTANT, k)
                and not (k == "delay_max" and self.delay_max == self.delay)}


INSTANT = SensorTiming()


def _exceed(lo: int, hi: int, j: np.ndarray) -> np.ndarray:
    """P(delay > j) for a delay uniform on {lo..hi}."""
    return np.clip((hi - j) / (hi - lo + 1), 0.0, 1.0) * (j >= lo) + (j < lo)


def timing_forms(timing: SensorTiming) -> dict[str, float]:
    """Steady-state closed forms of a sensor's timing (away from the episode's start).

    - ``mean_age``: the expected age ``t - s`` of the reported reading (taken at step ``s``). For the sampling
      position ``p = (t - phase) % r`` the samples lie ``p + k r`` steps back and the one ``j`` steps back has
      arrived with probability ``P(delay <= j)``, so ``P(age > a)`` is the product of ``P(delay > j)`` over
      the samples within ``a`` steps; averaged over ``p``. Without jitter: ``delay + (r - 1) / 2``.
    - ``max_age``: ``delay_max + r - 1``.
    - ``fresh_rate``: the share of steps at which a new reading arrives, ``(1/r) sum_delta P(delay = delta)
      prod_{k >= 1, k r <= delta} P(delay > delta - k r)`` (a reading is reported unless a newer one arrived
      first). Without jitter: ``1 / r``.
    """
    lo, hi, r = timing.delay, int(timing.delay_max), timing.period  # type: ignore[arg-type]
    n_k = (hi + r) // r + 1
    total = 0.0
    for p in range(r):
        lags = p + r * np.arange(n_k)
        total += p + r * float(np.cumprod(_exceed(lo, hi, lags)).sum())
    width = hi - lo + 1
    fresh = 0.0
    for delta in range(lo, hi + 1):
        earlier = delta - r * np.arange(1, delta // r + 1)
        fresh += float(np.prod(_exceed(lo, hi, earlier))) / width
    return {"mean_age": total / r, "max_age": float(hi + r - 1), "fresh_rate": fresh / r}


class TimingModel:
    """The timing state of ``n`` envs with ``d`` sensors (``timings[i]``: sensor ``i``'s).

    :meth:`step` takes one observation per row (the true readings and whether each is a valid number) and
    returns what the sensors report, whether that is valid, and whether it is new this step. Only the
    sensors that are not instant are kept and processed. With jitter, every step draws one delay per timed
    sensor and row from the row's own generator, whatever the state, so the draws depend only on the
    generator and the number of steps.
    """

    def __init__(self, timings: Sequence[SensorTiming], n: int,
                 rngs: Sequence[np.random.Generator] | None = None) -> None:
        self.timings = list(timings)
        self.n, self.d = int(n), len(self.timings)
        self.cols = np.array([i for i, t in enumerate(self.timings) if not t.instant], dtype=np.int64)
        timed = [self.timings[i] for i in self.cols]
        self.lo = np.array([t.delay for t in timed], dtype=np.int64)
        self.hi = np.array([t.delay_max for t in timed], dtype=np.int64)
        self.period = np.array([t.period for t in timed], dtype=np.int64)
        self.phase = np.array([t.phase for t in timed], dtype=np.int64)
        self.stale = np.zeros(self.d, dtype=bool)
        self.stale[self.cols] = [t.stale_mask for t in timed]
        self.jitter = bool((self.hi > self.lo).any())
        if self.jitter and (rngs is None or len(rngs) != self.n):
            raise ValueError(f"delay jitter draws random numbers: give one generator per env ({self.n})")
        self.rngs: list[np.random.Generator | None] = list(rngs) if rngs is not None else [None] * self.n
        self.h = int(self.hi.max()) + 1 if len(self.cols) else 1  # readings kept per sensor
        m = len(self.cols)
        self.t = np.zeros(self.n, dtype=np.int64)  # steps of the episode so far (the next reading's step)
        self.value = np.zeros((self.n, self.h, m))
        self.valid = np.ones((self.n, self.h, m), dtype=bool)
        self.arrival = np.full((self.n, self.h, m), _NEVER, dtype=np.int64)
        self.shown = np.zeros((self.n, m))  # the reported reading
        self.shown_valid = np.ones((self.n, m), dtype=bool)
        self.source = np.zeros((self.n, m), dtype=np.int64)  # the step it was taken at

    def reset(self, rows: Sequence[int] | np.ndarray | None = None,
              rngs: Sequence[np.random.Generator] | None = None) -> None:
        """Start new episodes in ``rows`` (all by default); ``rngs`` replaces their generators."""
        idx = np.arange(self.n) if rows is None else np.asarray(rows, dtype=np.int64).reshape(-1)
        self.t[idx] = 0
        if rngs is not None:
            if len(rngs) != len(idx):
                raise ValueError(f"reset got {len(rngs)} generators for {len(idx)} rows")
            for k, rng in zip(idx, rngs, strict=True):
                self.rngs[int(k)] = rng

    def _delays(self, idx: np.ndarray) -> np.ndarray:
        if not self.jitter:
            return np.broadcast_to(self.lo, (len(idx), len(self.cols)))
        out = np.empty((len(idx), len(self.cols)), dtype=np.int64)
        for i, k in enumerate(idx):
            rng = self.rngs[int(k)]
            assert rng is not None  # checked in __init__
            out[i] = rng.integers(self.lo, self.hi + 1)
        return out

    def step(self, features: np.ndarray, valid: np.ndarray | None = None,
             rows: Sequence[int] | np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """``(reported [m, d], reported_valid [m, d] or None, fresh [m, d] bool)`` for this step's readings."""
        idx = np.arange(self.n) if rows is None else np.asarray(rows, dtype=np.int64).reshape(-1)
        features = np.asarray(features)
        fresh = np.ones(features.shape, dtype=bool)
        if not len(self.cols):
            return features, valid, fresh
        t = self.t[idx]
        now = features[:, self.cols].astype(np.float64)
        ok = np.ones(now.shape, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)[:, self.cols]
        slot = t % self.h
        self.value[idx, slot] = now
        self.valid[idx, slot] = ok
        taken = (t[:, None] >= self.phase) & ((t[:, None] - self.phase) % self.period == 0)
        self.arrival[idx, slot] = np.where(taken, t[:, None] + self._delays(idx), _NEVER)
        # The newest reading that has arrived by now: the smallest lag whose arrival step is <= t.
        lag_steps = t[:, None] - np.arange(self.h)[None, :]
        arrivals = self.arrival[idx[:, None], lag_steps % self.h]  # [m, h, sensors]
        arrived = (arrivals <= t[:, None, None]) & (lag_steps >= 0)[:, :, None]
        newest = t[:, None] - arrived.argmax(axis=1)
        first = (t == 0)[:, None]
        new = (arrived.any(axis=1) & (newest > self.source[idx])) | first
        newest = np.where(first, 0, np.where(new, newest, self.source[idx]))
        cols = np.arange(len(self.cols))[None, :]
        got = self.value[idx[:, None], newest % self.h, cols]
        got_valid = self.valid[idx[:, None], newest % self.h, cols]
        self.shown[idx] = np.where(new, got, self.shown[idx])
        self.shown_valid[idx] = np.where(new, got_valid, self.shown_valid[idx])
        self.source[idx] = newest
        self.t[idx] = t + 1
        out = features.copy()
        out[:, self.cols] = self.shown[idx].astype(features.dtype)
        fresh[:, self.cols] = new
        shown_valid = self.shown_valid[idx]
        if valid is None and shown_valid.all():
            return out, None, fresh
        out_valid = np.ones(features.shape, dtype=bool) if valid is None else np.asarray(valid, dtype=bool).copy()
        out_valid[:, self.cols] = shown_valid
        return out, out_valid, fresh

    def mask_bits(self, mask: np.ndarray, fresh: np.ndarray) -> np.ndarray:
        """The mask bits shown to the policy: ``mask``, and 0 where a ``stale_mask`` sensor brought nothing new."""
        if not self.stale.any():
            return mask
        return np.where(self.stale & ~fresh, np.zeros_like(mask), mask)

    def state_dict(self) -> dict[str, Any]:
        """Everything a resume needs: the kept readings, what is shown, the step counts, the generators."""
        out: dict[str, Any] = {k: getattr(self, k).copy() for k in _STATE_ARRAYS}
        out["rngs"] = [None if r is None else copy.deepcopy(r.bit_generator.state) for r in self.rngs]
        return out

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned; the readings then continue exactly as before."""
        from sensorppo.seeds import restore_generator

        for key in _STATE_ARRAYS:
            value = np.asarray(state[key])
            mine = getattr(self, key)
            if value.shape != mine.shape:
                raise ValueError(f"timing state {key} has shape {value.shape}, this model needs {mine.shape} "
                                 "(it was saved for other sensor timings)")
            setattr(self, key, value.astype(mine.dtype, copy=True))
        if len(state["rngs"]) != self.n:
            raise ValueError(f"timing state holds {len(state['rngs'])} generators, this model has {self.n} envs")
        self.rngs = [None if s is None else restore_generator(s) for s in state["rngs"]]


_STATE_ARRAYS = ("t", "value", "valid", "arrival", "shown", "shown_valid", "source")


def make_timing_model(timings: Sequence[SensorTiming], n: int,
                      rngs: Sequence[np.random.Generator] | None) -> TimingModel | None:
    """The timing model of ``n`` envs, or None when every sensor is instant (nothing to keep)."""
    if all(t.instant for t in timings):
        return None
    return TimingModel(timings, n, rngs if any(t.jitter for t in timings) else None)


__all__ = ["INSTANT", "MAX_DELAY", "MAX_PERIOD", "TIMING_KEYS", "TIMING_STREAM", "SensorTiming", "TimingModel",
           "make_timing_model", "timing_forms"]
