"""Claims along training, and whether each training curve has flattened.

At 20% of training a verdict mixes robustness with learning speed, so the report judges every claim at
each training length for which runs have evaluations: ``eval.csv`` is the final model (its step: the
run's global_step), ``eval-at-STEP.csv`` the model kept at STEP (``train --keep-models-at``). Each length
is its own bootstrap and its own family (the report's plan, applied within the length):
:func:`claims_by_length` gives ``tables/claims_by_length.csv``.

:func:`learning_curves` summarises each training curve (env × encoder × training condition) by the slope
of its seeds' mean episodic return over the last 10% of training (metrics.csv), with a bootstrap interval
over seeds. It calls a curve flat only when the whole interval of the return's change over that window
lies within ±5% of the window's level: an interval that merely contains 0 is not evidence of a plateau.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from sensorppo.analysis import robustness
from sensorppo.analysis.claims import Claim, check_claims
from sensorppo.analysis.plan import Plan
from sensorppo.analysis.tables import cell_resampler, check_pooling
from sensorppo.analysis.verdicts import MIN_SEEDS
from sensorppo.util import counted

LENGTH_COLUMNS = ["claim", "key", "condition", "case", "steps", "verdict", "role", "effect", "estimate", "low", "high",
                  "null", "interval", "p", "p_adjusted", "min_seeds"]
LAST_FRACTION = 0.1
"""The part of training the learning-curve slope is taken over (the last 10% of the steps)."""
FLAT_MARGIN = 0.05
"""A curve is flat when its return changes by less than this share of its level over that window."""
CURVE_COLUMNS = ["env", "encoder", "train_failure", "window", "seeds", "level", "slope_per_100k", "low", "high",
                 "change", "change_low", "change_high", "reading", "method"]
CURVE_METHOD = ("OLS slope of the seeds' mean episodic return (metrics.csv) against steps over the last 10% of "
                "training, bootstrap over seeds (the mean curve recomputed from the drawn seeds), percentile 95%; "
                "flat = the whole interval of the change over the window within ±5% of the window's mean level")


def length_frames(records: Sequence[Any]) -> dict[int, pd.DataFrame]:
    """Training step -> the evaluation rows of the models at that step (sweep rows left out): each run's
    ``eval.csv`` at its final step and each ``eval-at-STEP.csv`` at STEP."""
    parts: dict[int, list[pd.DataFrame]] = {}
    for r in records:
        if r.eval is not None and r.final_step is not None:
            parts.setdefault(r.final_step, []).append(r.eval)
        for step, df in getattr(r, "evals_at", {}).items():
            parts.setdefault(int(step), []).append(df)
    out = {}
    for step in sorted(parts):
        df = pd.concat(parts[step], ignore_index=True)
        check_pooling(df)
        out[step] = robustness.split_sweep(df)[0]
    return out


def length_rows(claims: Sequence[Claim], steps: int) -> list[dict[str, Any]]:
    """One row per case of ``claims`` judged at ``steps``."""
    rows = []
    for cl in claims:
        for c in cl.cases:
            e = c.effect
            rows.append({"claim": cl.title, "key": cl.key, "condition": cl.condition, "case": c.name,
                         "steps": steps,
                         "verdict": e.verdict, "role": e.role, "effect": e.what, "estimate": e.estimate,
                         "low": e.low, "high": e.high, "null": e.null, "interval": e.interval, "p": e.p,
                         "p_adjusted": e.p_adjusted, "min_seeds": e.min_seeds})
    return rows


def claims_by_length(frames: dict[int, pd.DataFrame], n_resamples: int, seed: int, plan: Plan | None = None,
                     known: dict[int, Sequence[Claim]] | None = None) -> pd.DataFrame:
    """Every claim judged at each length of ``frames`` (one bootstrap and one family per length; no
    leave-one-out). ``known`` gives claims already judged at a length (the report's own), reused."""
    rows: list[dict[str, Any]] = []
    for steps, df in frames.items():
        if known and steps in known:
            claims = known[steps]
        else:
            claims = check_claims(df, resampler=cell_resampler(df, n_resamples, seed), plan=plan, stability=False)
        rows += length_rows(claims, steps)
    return pd.DataFrame(rows, columns=LENGTH_COLUMNS)


# --------------------------------------------------------------------------------- learning curves


def _slopes(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Row-wise OLS slope of y [..., T] against x [T], ignoring NaN in y."""
    w = ~np.isnan(y)
    n = w.sum(axis=-1)
    xs = np.where(w, x, 0.0)
    ys = np.where(w, y, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):  # a row with no value: NaN slope, no warning
        xm = xs.sum(axis=-1) / n
        ym = ys.sum(axis=-1) / n
        cov = np.where(w, (x - xm[..., None]) * (y - ym[..., None]), 0.0).sum(axis=-1)
        var = np.where(w, (x - xm[..., None]) ** 2, 0.0).sum(axis=-1)
        return np.where(var > 0, cov / var, np.nan)


def curve_slope(steps: np.ndarray, returns: np.ndarray, n_resamples: int = 2000, seed: int = 0
                ) -> tuple[float, float, float, float]:
    """(slope, low, high, level) of the seeds' mean return against ``steps`` (``returns``: [steps,
    seeds], NaN where a seed finished no episode), the interval from resampling seeds; ``level`` is the
    mean of the mean curve over the window."""
    x = np.asarray(steps, dtype=float)
    y = np.asarray(returns, dtype=float)
    if y.ndim != 2 or y.shape[0] != x.size or y.shape[0] < 2:
        raise ValueError(f"need returns [steps, seeds] over at least 2 steps, got shape {y.shape}")
    draws = np.random.default_rng(seed).integers(0, y.shape[1], size=(n_resamples, y.shape[1]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a step where no drawn seed finished an episode
        mean = np.nanmean(y, axis=1)
        curves = np.nanmean(y[:, draws], axis=2).T  # [n_resamples, steps]
    reps = _slopes(x, curves)
    reps = reps[np.isfinite(reps)]
    low, high = (np.quantile(reps, [0.025, 0.975]) if reps.size else (np.nan, np.nan))
    return float(_slopes(x, mean[None, :])[0]), float(low), float(high), float(np.nanmean(mean))


def _reading(change_low: float, change_high: float, level: float, margin: float = FLAT_MARGIN) -> str:
    if not (np.isfinite(change_low) and np.isfinite(change_high)):
        return "undefined"
    if change_low > 0:
        return "still rising"
    if change_high < 0:
        return "falling"
    band = margin * abs(level)
    if -band < change_low and change_high < band:
        return f"flat (the change lies within ±{margin:.0%} of its level)"
    return "undecided (the interval holds 0 and changes larger than ±5% of its level: not evidence of a plateau)"


def learning_curves(metrics_df: pd.DataFrame, n_resamples: int = 2000, seed: int = 0,
                    fraction: float = LAST_FRACTION) -> pd.DataFrame:
    """Per env × encoder × training condition: the slope (per 100k steps) of the seeds' mean episodic
    return over the last ``fraction`` of training, its bootstrap interval over seeds, the change over the
    window, and the reading (still rising, falling, flat, undecided; not judged with one seed)."""
    rows = []
    if metrics_df is None or metrics_df.empty:
        return pd.DataFrame(columns=CURVE_COLUMNS)
    df = metrics_df.dropna(subset=["episodic_return"])
    keys = ["run", "seed"] if "run" in df.columns else ["seed"]
    for (env, enc, cond), g in df.groupby(["env", "encoder", "train_failure"], sort=False):
        wide = g.pivot_table(index="global_step", columns=keys, values="episodic_return", aggfunc="mean").sort_index()
        end = float(wide.index.max())
        window = wide[wide.index >= (1.0 - fraction) * end]
        # Only seeds that have trained through the window: a run still training has no curve there, or part
        # of one (counted, it inflates the seeds and the bootstrap draws empty seeds; a part curve would
        # bend the slope).
        last = window.apply(lambda col: col.last_valid_index() if col.notna().any() else -np.inf)
        through = last >= end - 0.1 * fraction * end
        left_out = int((~through).sum())
        window = window.loc[:, through.to_numpy()]
        row = {"env": env, "encoder": enc, "train_failure": cond, "seeds": window.shape[1], "method": CURVE_METHOD,
               "window": f"{int(window.index.min()):,}–{int(end):,}" if len(window) else ""}
        note = f"; {counted(left_out, 'seed')} not yet through the window left out" if left_out else ""
        if len(window) < 2 or window.shape[1] == 0:
            rows.append({**row, "reading": "undefined (fewer than 2 logged steps in the window)" + note})
            continue
        steps = window.index.to_numpy(float)
        slope, low, high, level = curve_slope(steps, window.to_numpy(float), n_resamples, seed)
        span = steps[-1] - steps[0]
        if window.shape[1] < MIN_SEEDS:  # resampling one seed gives a zero-width interval: nothing to judge
            rows.append({**row, "level": level, "slope_per_100k": 1e5 * slope, "change": slope * span,
                         "reading": f"not judged (1 seed: no interval over seeds){note}"})
            continue
        rows.append({**row, "level": level, "slope_per_100k": 1e5 * slope, "low": 1e5 * low, "high": 1e5 * high,
                     "change": slope * span, "change_low": low * span, "change_high": high * span,
                     "reading": _reading(low * span, high * span, level) + note})
    return pd.DataFrame(rows, columns=CURVE_COLUMNS)
