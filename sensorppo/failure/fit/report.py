"""What a fit of the failure process gives back: the condition file it writes, the estimates with their
intervals, and the goodness of fit (availability, pairwise co-failure, outage lengths), each for the log,
the fitted two-layer model and the one-layer fit.

The file is written as text and read back through :mod:`sensorppo.failure.condition_file`, so the model
the figures and numbers describe is exactly the one ``--failure PATH.toml`` trains under.
"""

from __future__ import annotations

import json
import tomllib
from typing import Any

import numpy as np

from sensorppo.failure.condition_file import build_params
from sensorppo.failure.features import stationary_up
from sensorppo.failure.fit.driver import PARAMS, Fit
from sensorppo.failure.model import FailureParams
from sensorppo.failure.outages import outage_lengths
from sensorppo.failure.plot import simulate_masks
from sensorppo.failure.process import failure_rng


def _key(name: str) -> str:
    return json.dumps(name)  # a TOML basic string


def _num(v: float) -> str:
    return repr(float(v))  # shortest round-trip repr: the file gives back the fitted numbers exactly


def condition_text(fit: Fit, one_layer: bool = False, header: str = "") -> str:
    """The condition file of the fitted model (``one_layer``: of the independent-sensors fit)."""
    log = fit.problem.log
    named = not any(n.isdigit() for n in log.names)
    ref = (lambda i: _key(log.names[i])) if named else str
    est = fit.estimate
    pf, pr = (fit.one_layer.fail, fit.one_layer.recover) if one_layer else (est.p_fail, est.p_recover)
    lines = [f"# {line}" for line in header.splitlines()] if header else []
    lines.append(f"name = {_key('fit-one-layer' if one_layer else 'fit')}")
    names = "[" + ", ".join(_key(n) for n in log.names) + "]"
    lines.append(f"sensors = {names if named else len(log.names)}")
    shared = not fit.per_sensor
    if shared:
        lines += [f"p_fail = {_num(pf[0])}", f"p_recover = {_num(pr[0])}"]
        if not one_layer and fit.problem.groups:
            lines += [f"p_group_fail = {_num(est.p_group_fail[0])}",
                      f"p_group_recover = {_num(est.p_group_recover[0])}"]
    if not one_layer:
        for g, (idx, name) in enumerate(zip(fit.problem.groups, fit.problem.group_names, strict=True)):
            lines += ["", "[[groups]]", f"name = {_key(name)}", "sensors = [" + ", ".join(ref(i) for i in idx) + "]"]
            if not shared:
                lines += [f"p_group_fail = {_num(est.p_group_fail[g])}",
                          f"p_group_recover = {_num(est.p_group_recover[g])}"]
    if not shared:
        for i in range(len(log.names)):
            lines += ["", f"[sensor.{ref(i)}]", f"p_fail = {_num(pf[i])}", f"p_recover = {_num(pr[i])}"]
    return "\n".join(lines) + "\n"


def fitted_params(fit: Fit, one_layer: bool = False) -> FailureParams:
    """The model the written file describes."""
    text = condition_text(fit, one_layer)
    return build_params(tomllib.loads(text), "fit (one layer)" if one_layer else "fit")


# --------------------------------------------------------------------------- estimates and intervals


def _interval(fit: Fit, name: str, i: int) -> dict[str, float]:
    return {"estimate": float(getattr(fit.estimate, name)[i]), "low": float(getattr(fit.low, name)[i]),
            "high": float(getattr(fit.high, name)[i])}


def estimates(fit: Fit) -> dict[str, Any]:
    """Per parameter ``{"estimate", "low", "high"}``; with per-sensor rates, one such per sensor or group."""
    out: dict[str, Any] = {}
    names, groups = fit.problem.log.names, fit.problem.group_names
    for name in PARAMS:
        labels = groups if "group" in name else names
        if fit.per_sensor:
            out[name] = {label: _interval(fit, name, i) for i, label in enumerate(labels)}
        elif labels:
            out[name] = _interval(fit, name, 0)
    return out


# --------------------------------------------------------------------------- goodness of fit


def co_failure(masks: np.ndarray) -> np.ndarray:
    """[d, d] fraction of steps on which sensors i and j are both down."""
    down = (~np.asarray(masks, dtype=bool)).astype(np.float64)
    return down.T @ down / len(down)


def co_failure_model(params: FailureParams, d: int) -> np.ndarray:
    """[d, d] stationary P(x_i = 0 and x_j = 0) of a failure model (each step of an episode started in the
    stationary law has it): independent across groups, ``1 - pi_x,i - pi_x,j + pi_y pi_z,i pi_z,j`` within."""
    pi_z = stationary_up(*params.sensor_arrays(d))
    pi_y = stationary_up(*params.group_arrays())
    g = params.group_index(d)
    px = params.availability(d)
    same = g[:, None] == g[None, :]
    within = 1 - px[:, None] - px[None, :] + pi_y[g][:, None] * pi_z[:, None] * pi_z[None, :]
    out = np.where(same, within, (1 - px)[:, None] * (1 - px)[None, :])
    np.fill_diagonal(out, 1 - px)
    return out


def log_outages(episodes: list[np.ndarray]) -> np.ndarray:
    """Complete outage lengths of every sensor, pooled (runs that touch an episode's edge are censored)."""
    parts = [outage_lengths(x) for x in episodes]
    return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)


def simulate_like(params: FailureParams, lengths: list[int], copies: int, seed: int) -> list[np.ndarray]:
    """Masks of ``params`` with the log's episode lengths, ``copies`` times (stationary starts)."""
    d = params.dim
    assert d is not None
    out = []
    for c in range(copies):
        for e, n in enumerate(lengths):
            out.append(simulate_masks(params, d, n, failure_rng(seed, stream=1000 + c * len(lengths) + e)) > 0)
    return out


def _tv(a: np.ndarray, b: np.ndarray, n_max: int) -> float:
    """Total variation between two samples of lengths, lengths above n_max pooled."""
    pa = np.bincount(np.minimum(a, n_max), minlength=n_max + 1) / max(len(a), 1)
    pb = np.bincount(np.minimum(b, n_max), minlength=n_max + 1) / max(len(b), 1)
    return 0.5 * float(np.abs(pa - pb).sum())


def goodness(fit: Fit, seed: int = 0, sim_steps: int = 200_000) -> dict[str, Any]:
    """Availability, co-failure and outage lengths: the log against the two-layer and the one-layer fit.

    Co-failure and availability are stationary closed forms; outage lengths are compared with masks
    simulated from each fit with the log's episode lengths (censoring at the episode edges as in the log).
    """
    log = fit.problem.log
    d = len(log.names)
    lengths = [len(x) for x in log.episodes]
    copies = max(1, min(20, sim_steps // max(sum(lengths), 1)))
    models = {"two_layer": fitted_params(fit), "one_layer": fitted_params(fit, one_layer=True)}
    observed = co_failure(log.masks)
    off = ~np.eye(d, dtype=bool)
    out_log = log_outages(log.episodes)
    n_max = max(10, int(np.quantile(out_log, 0.99))) if out_log.size else 10
    result: dict[str, Any] = {"availability": {"log": (log.masks.mean(0)).tolist()}, "co_failure": {},
                              "outage_length": {"log": {"count": int(out_log.size),
                                                        "mean": float(out_log.mean()) if out_log.size else None}},
                              "n_max": n_max, "simulated_copies": copies}
    result["co_failure"]["log"] = observed.tolist()
    for key, params in models.items():
        model = co_failure_model(params, d)
        sim = log_outages(simulate_like(params, lengths, copies, seed))
        result["availability"][key] = params.availability(d).tolist()
        result["co_failure"][key] = model.tolist()
        result["co_failure"][f"rms_{key}"] = float(np.sqrt(np.mean((model - observed)[off] ** 2))) if d > 1 else 0.0
        result["outage_length"][key] = {"count": int(sim.size), "mean": float(sim.mean()) if sim.size else None,
                                        "tv_to_log": _tv(out_log, sim, n_max) if sim.size and out_log.size else None,
                                        "lengths": sim.tolist() if sim.size <= 500_000 else sim[:500_000].tolist()}
    result["outage_length"]["log"]["lengths"] = out_log.tolist()
    return result


def summary_json(fit: Fit, gof: dict[str, Any] | None = None) -> dict[str, Any]:
    """What ``--json`` prints: the estimates with intervals, the model comparison, notes, and the
    goodness-of-fit numbers (without the raw samples)."""
    out: dict[str, Any] = estimates(fit)
    out["interval"] = {"level": fit.level, "method": f"percentile bootstrap over episodes, {fit.n_boot} resamples"}
    out["log"] = {"source": fit.problem.log.source, "episodes": fit.problem.n_episodes, "steps": fit.problem.n_steps,
                  "sensors": list(fit.problem.log.names),
                  "groups": {n: [fit.problem.log.names[i] for i in g]
                             for n, g in zip(fit.problem.group_names, fit.problem.groups, strict=True)}}
    out["rates"] = "per sensor and group" if fit.per_sensor else "shared"
    out["model"] = fit.name
    if fit.models:
        out["models"] = [m.row() for m in fit.models]
        out["recommended"], out["recommendation"] = fit.recommended, fit.recommendation
    out["comparison"] = {k: float(v) for k, v in fit.comparison().items()}
    out["em_iterations"] = fit.estimate.iterations
    if gof is not None:
        out["goodness_of_fit"] = {
            "co_failure_rms": {k: gof["co_failure"][f"rms_{k}"] for k in ("two_layer", "one_layer")},
            "outage_length": {k: {kk: vv for kk, vv in v.items() if kk != "lengths"}
                              for k, v in gof["outage_length"].items()}}
    out["notes"] = list(fit.notes)
    return out


def _fmt(e: dict[str, float]) -> str:
    return f"{e['estimate']:.4g}  [{e['low']:.4g}, {e['high']:.4g}]"


def model_lines(fit: Fit) -> list[str]:
    """The BIC comparison of the candidate models, the recommendation and what was written."""
    if not fit.models:
        return []
    n = fit.problem.n_steps
    lines = ["", f"models compared by BIC = k ln(n) - 2 ln(L), n = {n} steps (lower is better):",
             f"  {'model':<30} {'log-likelihood':>16} {'parameters':>11} {'BIC':>12}"]
    for m in fit.models:
        mark = "  <- recommended" if m.name == fit.recommended else ""
        if m.refused is not None:
            lines.append(f"  {m.name:<30} not fitted: {m.refused}")
        else:
            lines.append(f"  {m.name:<30} {m.loglik:>16.2f} {m.n_params:>11d} {m.bic:>12.1f}{mark}")
    lines.append(f"recommended: {fit.recommendation}")
    chosen = "as recommended" if fit.name == fit.recommended else "as asked by --rates; not the recommended model"
    lines.append(f"fitted with intervals: {fit.name} ({chosen})")
    return lines


def summary_text(fit: Fit, gof: dict[str, Any] | None = None) -> str:
    """A readable summary: estimates with intervals, likelihoods against the one-layer fit, goodness of fit."""
    p = fit.problem
    pct = round(100 * fit.level)
    lines = [f"fitted {p.log.source}: {p.n_episodes} episodes, {p.n_steps} steps, {len(p.log.names)} sensors, "
             f"{len(p.groups)} groups; {fit.name}",
             f"{pct}% intervals: percentile bootstrap over episodes ({fit.n_boot} resamples)", ""]
    for name, value in estimates(fit).items():
        if fit.per_sensor:
            lines.append(f"{name}:")
            lines += [f"  {label:<16} {_fmt(e)}" for label, e in value.items()]
        else:
            lines.append(f"{name:<16} {_fmt(value)}")
    c = fit.comparison()
    better = "two-layer" if c["aic_two_layer"] < c["aic_one_layer"] else "one-layer"
    lines += model_lines(fit) or [
              "", f"log-likelihood: two-layer {c['loglik_two_layer']:.2f} ({c['params_two_layer']} parameters), "
              f"one-layer (independent sensors) {c['loglik_one_layer']:.2f} ({c['params_one_layer']}); "
              f"gain {c['loglik_gain']:.2f}",
              f"AIC: two-layer {c['aic_two_layer']:.1f}, one-layer {c['aic_one_layer']:.1f}; BIC: two-layer "
              f"{c['bic_two_layer']:.1f}, one-layer {c['bic_one_layer']:.1f} (lower is better: {better} by AIC)"]
    if gof is not None:
        ol = gof["outage_length"]
        co = gof["co_failure"]
        lines.append(f"co-failure rate, RMS error over sensor pairs: two-layer {co['rms_two_layer']:.4f}, "
                     f"one-layer {co['rms_one_layer']:.4f}")
        lines.append(f"outage length: log mean {ol['log']['mean'] or 0:.3g} ({ol['log']['count']} outages); two-layer "
                     f"mean {ol['two_layer']['mean'] or 0:.3g}, TV {ol['two_layer']['tv_to_log'] or 0:.3f}; one-layer "
                     f"mean {ol['one_layer']['mean'] or 0:.3g}, TV {ol['one_layer']['tv_to_log'] or 0:.3f}")
    lines += [f"note: {n}" for n in fit.notes]
    return "\n".join(lines)


__all__ = ["co_failure", "co_failure_model", "condition_text", "estimates", "fitted_params", "goodness",
           "log_outages", "model_lines", "simulate_like", "summary_json", "summary_text"]
