"""Fault modes: what a faulty sensor reports, independent of the chains that decide when it is faulty.

The mask process decides *when* sensor ``i`` is faulty (``x_i = 0``); the fault mode decides *what* it
reports then. Readings are in the units of the features the model is given (normalized units in the
training pipeline):

- ``zero``: 0, the paper's model and the default;
- ``hold``: its last healthy reading, stale; a sensor faulty from the episode's first step holds the fill
  value (0);
- ``noise``: the true reading plus Gaussian noise of standard deviation ``scale``;
- ``drift``: the true reading plus a bias ``B`` that grows while the sensor is faulty, a random walk
  ``B_n = B_{n-1} + scale * xi_n`` (``drift_kind="walk"``, ``xi_n ~ N(0, 1)``) or a ramp
  ``B_n = B_{n-1} + scale`` (``"ramp"``); on recovery ``B`` is cleared (``drift_reset=True``) or kept for the
  sensor's next fault. After ``n`` faulty steps from ``B = 0``: ``E|B_n| = scale * sqrt(2 n / pi)`` (walk),
  ``scale * n`` (ramp);
- ``sample``: a draw from the sensor's distribution under healthy operation, ``mean + std * xi`` with
  ``xi ~ N(0, 1)`` fresh every faulty step: the caller gives ``(mean, std)`` (the training pipeline: from the
  run's normalization statistics, so the reading looks in distribution to the network), else a running
  estimate over the sensor's healthy readings is used (the standalone wrapper; before the first healthy
  reading the fill value is reported). It carries no information about the true reading.

Every episode starts afresh (no held value, ``B = 0``). A healthy sensor is never touched: the model only
supplies the readings of faulty sensors, and :func:`sensorppo.failure.settings.apply_mask` puts them where
the mask is 0. The random modes draw from a generator of their own (``fault_rng``), so the mask stream is
the same whatever the fault mode.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sensorppo.seeds import failure_rng

FAULT_KINDS = ("zero", "hold", "noise", "drift", "sample")
DRIFT_KINDS = ("walk", "ramp")
FAULT_STREAM = 1
"""The ``failure_rng`` stream of the fault readings (the mask process uses stream 0)."""


@dataclass(frozen=True)
class FaultSpec:
    """A fault mode and its parameters (see the module docstring)."""

    kind: str = "zero"
    """What a faulty sensor reports: zero, hold, noise, drift or sample."""
    scale: float = 0.1
    """noise: standard deviation; drift: step size of the walk or slope of the ramp (per step)."""
    drift_kind: str = "walk"
    """drift: walk (random walk) or ramp (linear growth)."""
    drift_reset: bool = True
    """drift: clear the bias when the sensor recovers (False: keep it for the next fault)."""

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"fault must be one of {', '.join(FAULT_KINDS)}, got {self.kind!r}")
        scale = self.scale
        if isinstance(scale, bool) or not isinstance(scale, int | float) or not math.isfinite(scale) or scale < 0:
            raise ValueError(f"fault_scale must be a finite number >= 0, got {scale!r}")
        object.__setattr__(self, "scale", float(scale))
        if self.drift_kind not in DRIFT_KINDS:
            raise ValueError(f"drift_kind must be one of {', '.join(DRIFT_KINDS)}, got {self.drift_kind!r}")
        if not isinstance(self.drift_reset, bool | np.bool_):
            raise ValueError(f"drift_reset must be True or False, got {self.drift_reset!r}")
        object.__setattr__(self, "drift_reset", bool(self.drift_reset))

    @property
    def is_zero(self) -> bool:
        """True for the paper's model (faulty sensors read 0): no state, no random numbers."""
        return self.kind == "zero"

    @property
    def needs_rng(self) -> bool:
        """Whether the readings draw random numbers (noise, sample, and the drift random walk)."""
        return self.kind in ("noise", "sample") or (self.kind == "drift" and self.drift_kind == "walk")

    def describe(self) -> dict[str, Any]:
        """The parameters that matter for this mode, by name."""
        out: dict[str, Any] = {"fault": self.kind}
        if self.kind in ("noise", "drift"):
            out["fault_scale"] = self.scale
        if self.kind == "drift":
            out["drift_kind"], out["drift_reset"] = self.drift_kind, self.drift_reset
        return out


def fault_rng(seed: int) -> np.random.Generator:
    """The fault generator of seed ``seed``: ``failure_rng(seed, stream=1)``, disjoint from the mask's."""
    return failure_rng(seed, stream=FAULT_STREAM)


def derived_fault_rng(mask_rng: np.random.Generator, stream: int = FAULT_STREAM) -> np.random.Generator:
    """A fault generator tied to a freshly seeded mask generator (an evaluation episode's): the child
    ``stream`` (``FAULT_STREAM``; the delay jitter: ``TIMING_STREAM``) of its seed sequence. Drawing nothing
    from ``mask_rng``, it leaves the masks as they are."""
    seq = mask_rng.bit_generator.seed_seq
    if not isinstance(seq, np.random.SeedSequence):
        raise ValueError("derived_fault_rng needs a generator built from a numpy SeedSequence")
    child = np.random.SeedSequence(seq.entropy, spawn_key=(*seq.spawn_key, int(stream)))
    return np.random.Generator(np.random.PCG64(child))


def _restore(state: dict[str, Any] | None) -> np.random.Generator | None:
    if state is None:
        return None
    from sensorppo.seeds import restore_generator

    return restore_generator(state)


class FaultModel:
    """The fault state of ``n`` envs (rows) with ``d`` sensors each, and the readings of faulty sensors.

    ``readings(features, mask, rows)`` returns what every sensor of those rows would report if faulty and
    advances the state by one observation: the held value follows healthy readings, the drift bias grows
    where the mask is 0. The random modes draw exactly ``d`` standard normals per row and observation,
    whatever the mask, from row ``k``'s own generator ``rngs[k]``.

    ``sample`` takes the healthy distribution as ``dist=(mean, std)`` in ``readings`` (arrays broadcastable
    to ``[rows, d]``); without it, a running estimate over each sensor's healthy readings (``estimate``,
    kept across episodes) is used and updated.
    """

    def __init__(self, spec: FaultSpec, n: int, d: int, rngs: Sequence[np.random.Generator] | None = None,
                 fill_value: float = 0.0) -> None:
        if spec.needs_rng and (rngs is None or len(rngs) != n):
            raise ValueError(f"fault {spec.kind!r} draws random numbers: give one generator per env ({n})")
        self.spec, self.n, self.d = spec, int(n), int(d)
        self.fill_value = float(fill_value)
        self.rngs: list[np.random.Generator | None] = list(rngs) if rngs is not None else [None] * self.n
        self.last = np.full((self.n, self.d), self.fill_value)  # hold: last healthy reading
        self.bias = np.zeros((self.n, self.d))  # drift: current bias
        # sample without a given distribution: count, mean and sum of squared deviations of healthy readings
        self.estimate: np.ndarray | None = np.zeros((3, self.n, self.d)) if self.samples else None

    @property
    def samples(self) -> bool:
        """Whether some sensor's mode is ``sample`` (its readings need a healthy distribution)."""
        return self.spec.kind == "sample"

    def reset(self, rows: Sequence[int] | np.ndarray | None = None,
              rngs: Sequence[np.random.Generator] | None = None, forget: bool = False) -> None:
        """Start new episodes in ``rows`` (all by default); ``rngs`` replaces their generators. The running
        estimate of ``sample`` spans episodes; ``forget`` clears it too (a seeded restart)."""
        idx = np.arange(self.n) if rows is None else np.asarray(rows, dtype=np.int64).reshape(-1)
        self.last[idx] = self.fill_value
        self.bias[idx] = 0.0
        if forget and self.estimate is not None:
            self.estimate[:, idx] = 0.0
        if rngs is not None:
            if len(rngs) != len(idx):
                raise ValueError(f"reset got {len(rngs)} generators for {len(idx)} rows")
            for k, rng in zip(idx, rngs, strict=True):
                self.rngs[int(k)] = rng

    def _normals(self, idx: np.ndarray) -> np.ndarray:
        out = np.empty((len(idx), self.d))
        for i, k in enumerate(idx):
            rng = self.rngs[int(k)]
            assert rng is not None  # checked in __init__
            out[i] = rng.standard_normal(self.d)
        return out

    def distribution(self, idx: np.ndarray, f: np.ndarray, down: np.ndarray,
                     dist: tuple[Any, Any] | None) -> tuple[np.ndarray, np.ndarray]:
        """``(mean, std)`` ``[len(idx), d]`` of the healthy readings for ``sample``: ``dist`` when given, else the
        running estimate, first updated with this observation's healthy readings (Welford's update)."""
        shape = (len(idx), self.d)
        if dist is not None:
            mean, std = dist
            return np.broadcast_to(np.asarray(mean, np.float64), shape), np.broadcast_to(np.asarray(std, np.float64),
                                                                                           shape)
        assert self.estimate is not None  # allocated for every model with a sample column
        count, mean, m2 = (self.estimate[j, idx] for j in range(3))
        up = ~down & np.isfinite(f)
        count = count + up
        delta = np.where(up, f - mean, 0.0)
        mean = mean + delta / np.maximum(count, 1.0)
        m2 = m2 + delta * np.where(up, f - mean, 0.0)
        self.estimate[:, idx] = np.stack([count, mean, m2])
        seen = count > 0
        # Before a sensor's first healthy reading there is nothing to draw from: it reports the fill value.
        return (np.where(seen, mean, self.fill_value),
                np.where(seen, np.sqrt(np.maximum(m2, 0.0) / np.maximum(count, 1.0)), 0.0))

    def readings(self, features: np.ndarray, mask: np.ndarray,
                 rows: Sequence[int] | np.ndarray | None = None, dist: tuple[Any, Any] | None = None) -> np.ndarray:
        """Readings ``[len(rows), d]`` of faulty sensors for ``features`` observed under ``mask`` (float64).

        Only the entries where ``mask`` is 0 are meant to be used; healthy sensors report ``features``.
        ``dist``: the healthy ``(mean, std)`` for ``sample`` (see the class docstring).
        """
        idx = np.arange(self.n) if rows is None else np.asarray(rows, dtype=np.int64).reshape(-1)
        f = np.asarray(features, dtype=np.float64).reshape(len(idx), self.d)
        down = np.asarray(mask).reshape(len(idx), self.d) <= 0
        spec = self.spec
        if spec.kind == "zero":
            return np.full_like(f, self.fill_value)
        if spec.kind == "sample":
            mean, std = self.distribution(idx, f, down, dist)
            return mean + std * self._normals(idx)
        if spec.kind == "hold":
            held = self.last[idx].copy()
            self.last[idx] = np.where(down, held, f)  # a healthy reading becomes the one to hold
            return held
        if spec.kind == "noise":
            return f + spec.scale * self._normals(idx)
        step = spec.scale * self._normals(idx) if spec.drift_kind == "walk" else spec.scale
        bias = self.bias[idx]
        healthy_bias = np.zeros_like(bias) if spec.drift_reset else bias
        bias = np.where(down, bias + step, healthy_bias)
        self.bias[idx] = bias
        return f + bias

    def state_dict(self) -> dict[str, Any]:
        """Everything a resume needs: held values, biases and the generators' states."""
        out = {"last": self.last.copy(), "bias": self.bias.copy(),
               "rngs": [None if r is None else copy.deepcopy(r.bit_generator.state) for r in self.rngs]}
        if self.estimate is not None:  # only with sample, so the other modes' checkpoints keep their keys
            out["estimate"] = self.estimate.copy()
        return out

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned; the readings then continue exactly as before."""
        last, bias = np.asarray(state["last"], dtype=np.float64), np.asarray(state["bias"], dtype=np.float64)
        if last.shape != (self.n, self.d) or bias.shape != (self.n, self.d) or len(state["rngs"]) != self.n:
            raise ValueError(f"fault state is for {last.shape} sensors, this model has ({self.n}, {self.d})")
        self.last, self.bias = last.copy(), bias.copy()
        self.rngs = [_restore(s) for s in state["rngs"]]
        if self.estimate is not None:
            estimate = np.asarray(state.get("estimate", np.zeros_like(self.estimate)), dtype=np.float64)
            if estimate.shape != self.estimate.shape:
                raise ValueError(f"fault state holds a sample estimate of shape {estimate.shape}, this model needs "
                                 f"{self.estimate.shape}")
            self.estimate = estimate.copy()


__all__ = ["DRIFT_KINDS", "FAULT_KINDS", "FAULT_STREAM", "FaultModel", "FaultSpec", "derived_fault_rng",
           "fault_rng"]
