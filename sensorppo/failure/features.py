"""Per-feature rates of a failure model: sensors and groups that fail at different rates.

A :class:`~sensorppo.failure.model.FailureParams` holds one pair of sensor rates and one pair of group
rates (the paper's model), plus optional exceptions: ``sensor_rates`` lists ``(feature, p_fail,
p_recover)`` for the sensors whose own chain differs, ``group_rates`` lists ``(group, p_group_fail,
p_group_recover)``, ``group_faults`` lists ``(group, FaultSpec)``. This module turns those into arrays and
gives each feature's closed forms: feature ``i`` in group ``g`` is the paper's model with sensor rates
``i``'s and group rates ``g``'s, so every closed form of the paper holds per feature. The model's scalar
closed forms are then means over the observed features (:func:`feature_mean`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from sensorppo.failure.faults import FaultSpec
from sensorppo.failure.timing import INSTANT, SensorTiming, timing_forms

if TYPE_CHECKING:
    from sensorppo.failure.model import FailureParams

RATE_NAMES = ("p_fail", "p_recover", "p_group_fail", "p_group_recover")


def _prob(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise TypeError(f"{what} must be a number, got {value!r}")
    if not 0.0 <= float(value) <= 1.0:  # also rejects NaN
        raise ValueError(f"{what} must be in [0, 1], got {value}")
    return float(value)


def normalise_rates(entries: Any, n: int | None, what: str) -> tuple[tuple[int, float, float], ...]:
    """``((index, fail, recover), ...)`` sorted by index, each index in ``0..n-1`` once, rates in [0, 1]."""
    try:
        rows = [(int(i), a, b) for i, a, b in entries]
    except (TypeError, ValueError) as err:
        raise TypeError(f"{what} must be a sequence of (index, fail, recover) triples, got {entries!r}") from err
    seen: set[int] = set()
    out = []
    for i, a, b in sorted(rows):
        if i < 0 or (n is not None and i >= n):
            raise ValueError(f"{what}: index {i} is out of range (0..{'?' if n is None else n - 1})")
        if i in seen:
            raise ValueError(f"{what}: index {i} is given twice")
        seen.add(i)
        out.append((i, _prob(a, f"{what}[{i}] fail"), _prob(b, f"{what}[{i}] recover")))
    return tuple(out)


def normalise_faults(entries: Any, n: int) -> tuple[tuple[int, FaultSpec], ...]:
    """``((group, FaultSpec), ...)`` sorted by group, each group once and in range."""
    out: dict[int, FaultSpec] = {}
    for j, spec in entries:
        j = int(j)
        if not 0 <= j < n:
            raise ValueError(f"group_faults: group {j} is out of range (0..{n - 1})")
        if j in out:
            raise ValueError(f"group_faults: group {j} is given twice")
        if not isinstance(spec, FaultSpec):
            raise TypeError(f"group_faults: group {j} needs a FaultSpec, got {spec!r}")
        out[j] = spec
    return tuple(sorted(out.items()))


def normalise_timing(entries: Any, n: int | None) -> tuple[tuple[int, SensorTiming], ...]:
    """``((feature, SensorTiming), ...)`` sorted by feature, each once and in range; instant ones dropped."""
    out: dict[int, SensorTiming] = {}
    try:
        pairs = [(int(i), spec) for i, spec in entries]
    except (TypeError, ValueError) as err:
        raise TypeError(f"timing must be a sequence of (feature, SensorTiming) pairs, got {entries!r}") from err
    for i, spec in pairs:
        if i < 0 or (n is not None and i >= n):
            raise ValueError(f"timing: feature {i} is out of range (0..{'?' if n is None else n - 1})")
        if i in out:
            raise ValueError(f"timing: feature {i} is given twice")
        if not isinstance(spec, SensorTiming):
            raise TypeError(f"timing: feature {i} needs a SensorTiming, got {spec!r}")
        if not spec.instant:
            out[i] = spec
    return tuple(sorted(out.items()))


def sensor_timings(params: FailureParams, obs_dim: int) -> list[SensorTiming]:
    """Each feature's :class:`SensorTiming`, a list of length ``obs_dim``."""
    out = [INSTANT] * obs_dim
    for i, spec in params.timing:
        if i >= obs_dim:
            raise ValueError(f"timing names feature {i}, but the observation has {obs_dim} features")
        out[i] = spec
    return out


def sensor_arrays(params: FailureParams, obs_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Each feature's sensor-chain (p_fail, p_recover), two float64 arrays of length ``obs_dim``."""
    pf, pr = np.full(obs_dim, params.p_fail), np.full(obs_dim, params.p_recover)
    for i, a, b in params.sensor_rates:
        if i >= obs_dim:
            raise ValueError(f"sensor_rates names feature {i}, but the observation has {obs_dim} features")
        pf[i], pr[i] = a, b
    return pf, pr


def group_arrays(params: FailureParams) -> tuple[np.ndarray, np.ndarray]:
    """Each group's (p_group_fail, p_group_recover), two float64 arrays of length G."""
    n = params.n_groups
    pf, pr = np.full(n, params.p_group_fail), np.full(n, params.p_group_recover)
    for j, a, b in params.group_rates:
        pf[j], pr[j] = a, b
    return pf, pr


def stationary_up(p_fail: np.ndarray, p_recover: np.ndarray) -> np.ndarray:
    """Element-wise stationary up-probability (1 where a chain cannot fail), as ``_two_state_pi``."""
    p_fail, p_recover = np.asarray(p_fail, dtype=np.float64), np.asarray(p_recover, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        pi = p_recover / (p_fail + p_recover)
    return np.where(p_fail == 0.0, 1.0, pi)


def group_fault(params: FailureParams, group: int) -> FaultSpec:
    """The fault mode of ``group``: its own, else the model's ``fault``."""
    return dict(params.group_faults).get(group, params.fault)


def feature_models(params: FailureParams, obs_dim: int) -> list[FailureParams]:
    """Feature ``i``'s own model: the paper's model with ``i``'s sensor rates, its group's rates and fault,
    one group holding it (and nothing hidden). Its closed forms are feature ``i``'s."""
    model = type(params)  # FailureParams, without importing its module (which imports this one)
    groups = params.group_index(obs_dim)
    spf, spr = sensor_arrays(params, obs_dim)
    gpf, gpr = group_arrays(params)
    return [model(float(spf[i]), float(spr[i]), float(gpf[g]), float(gpr[g]), groups=1,
                  fault=group_fault(params, int(g)))
            for i, g in enumerate(groups)]


def feature_mean(params: FailureParams, name: str) -> float:
    """Mean over the observed features of the closed form ``name`` of each feature's own model."""
    if params.dim is None:
        raise ValueError("a failure model with per-feature rates needs its number of features (explicit "
                         "groups or names)")
    keep = params.observed(params.dim)
    values = [getattr(m, name) for m, k in zip(feature_models(params, params.dim), keep, strict=True) if k]
    if not values:
        return 0.0 if name.startswith("pi_") else math.nan
    return float(np.mean(values))


PER_FEATURE_FORMS = ("p_fail", "p_recover", "p_group_fail", "p_group_recover", "pi_z", "pi_y", "pi_x",
                     "p_fail_eff", "p_recover_eff", "p_recover_stationary", "mean_outage")


def per_feature(params: FailureParams, obs_dim: int) -> list[dict[str, Any]]:
    """One row per feature: its name, group, fault mode and the paper's closed forms for it (a hidden
    feature has pi_x = 0 and no outages to speak of)."""
    hidden = set(params.hidden)
    groups = params.group_index(obs_dim)
    timings = sensor_timings(params, obs_dim)
    rows = []
    for i, (model, g) in enumerate(zip(feature_models(params, obs_dim), groups, strict=True)):
        row: dict[str, Any] = {"feature": i}
        if params.names:
            row["name"] = params.names[i]
        row["group"] = params.group_names[g] if params.group_names else int(g)
        row.update({k: getattr(model, k) for k in PER_FEATURE_FORMS})
        row["fault"] = model.fault.kind
        if params.timing:  # every row gets the columns, so the table stays rectangular
            timing = timings[i]
            row.update({k: getattr(timing, k) for k in ("delay", "delay_max", "period", "phase", "stale_mask")})
            row.update(timing_forms(timing))
        if i in hidden:
            row.update(hidden=True, pi_x=0.0)
        rows.append(row)
    return rows


def describe_features(params: FailureParams, obs_dim: int | None) -> dict[str, Any]:
    """What :meth:`FailureParams.describe` adds for a model with names, per-feature rates or per-group
    faults: the per-feature closed forms, and how the scalars and the mixing times are to be read."""
    if not (params.heterogeneous or params.names or params.group_faults or params.timing):
        return {}
    d = obs_dim if obs_dim is not None else params.dim
    out: dict[str, Any] = {}
    if params.label:
        out["source"] = params.label
    if params.timing:
        out["timing_note"] = ("delay and period change which reading a sensor reports, not when it fails: the "
                              "closed forms of the chains hold as they are; per_feature gives each sensor's "
                              "mean_age and max_age (steps from taking a reading to reporting it, steady state) "
                              "and fresh_rate (the share of steps that bring a new reading)")
    if params.heterogeneous:
        out["scalar_note"] = ("sensors or groups have rates of their own: p_fail .. p_group_recover above are "
                              "the shared defaults, pi_z .. mean_outage_feature the means over the observed "
                              "features, gap_sensor and gap_group the smallest gaps; per_feature has each")
    if d is not None:
        if not params.mixing_is_exact(d):
            out["t_mix_note"] = ("too many distinct rates for the exact sum: the mixing times are the union "
                                 "bound's (upper bounds)")
        out["availability_mean"] = float(params.availability(d).mean())
        out["per_feature"] = per_feature(params, d)
    return out


def scale_failures(params: FailureParams, scale: float) -> FailureParams:
    """``params`` with every failure probability (the shared ones and each exception) times ``scale``,
    capped at 1; the recoveries, groups, hidden features and faults stay."""
    def cap(p: float) -> float:
        return min(1.0, p * scale)

    return dataclasses.replace(
        params, p_fail=cap(params.p_fail), p_group_fail=cap(params.p_group_fail),
        sensor_rates=tuple((i, cap(a), b) for i, a, b in params.sensor_rates),
        group_rates=tuple((j, cap(a), b) for j, a, b in params.group_rates))


def failure_probabilities(params: FailureParams) -> list[float]:
    """Every failure probability of the model (shared and exceptions), for the severity search."""
    return [params.p_fail, params.p_group_fail, *(a for _, a, _ in params.sensor_rates),
            *(a for _, a, _ in params.group_rates)]


__all__ = ["PER_FEATURE_FORMS", "RATE_NAMES", "describe_features", "feature_mean", "feature_models",
           "failure_probabilities", "group_arrays", "group_fault", "normalise_faults", "normalise_rates",
           "normalise_timing", "per_feature", "scale_failures", "sensor_arrays", "sensor_timings", "stationary_up"]
