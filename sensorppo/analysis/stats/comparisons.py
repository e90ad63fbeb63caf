"""Two samples and curves: retention (a ratio of two cells), the probability of improvement, and the area
under a robustness curve, each with a bootstrap interval over seeds (the resampling of
:mod:`sensorppo.analysis.stats.estimates`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np

from sensorppo.analysis.stats.estimates import (
    _BATCH_ELEMENTS,
    _LABELS,
    DEFAULT_RESAMPLES,
    Estimate,
    ReturnsBySeed,
    StatisticName,
    _check_common,
    _pad,
    _percentile_ci,
    _replicates,
    _statistic_fn,
    as_seed_arrays,
    point_estimate,
)
from sensorppo.util import counted

# ------------------------------------------------------------------------------------- two samples


def _ratio_replicates(
    p: list[np.ndarray], f: list[np.ndarray], statistic: str, method: str, n_resamples: int,
    rng: np.random.Generator,
) -> tuple[float, np.ndarray]:
    """statistic(p) / statistic(f) and its replicates (NaN throughout where a denominator is not positive)."""
    num = _replicates(p, statistic, method, n_resamples, rng, False)
    den = _replicates(f, statistic, method, n_resamples, rng, False)
    top, bottom = point_estimate(p, statistic), point_estimate(f, statistic)
    estimate = top / bottom if bottom > 0 else float("nan")
    reps = num / den if np.all(den > 0) else np.full(n_resamples, np.nan)
    return estimate, reps


def _retention_method(statistic: str, method: str, confidence: float, what: str = "retention") -> str:
    scheme = "pooled episodes" if method == "pooled" else "stratified bootstrap over seeds"
    return (f"{what} of {_LABELS[statistic]} (partial / full), {scheme}, independent samples, "
            f"percentile {100 * confidence:g}%")


def retention(
    partial: ReturnsBySeed,
    full: ReturnsBySeed,
    statistic: StatisticName = "median",
    method: Literal["stratified", "pooled"] = "stratified",
    confidence: float = 0.95,
    n_resamples: int = DEFAULT_RESAMPLES,
    seed: int = 0,
) -> Estimate:
    """Retention = statistic(partial) / statistic(full), with a percentile bootstrap CI.

    The two samples are resampled independently (they come from different runs), each with ``method``,
    and the ratio is taken replicate by replicate. The ratio is undefined when the full-observability
    statistic is not positive: the estimate is then NaN, and the CI is NaN when any replicate's
    denominator is not positive.
    """
    _check_common(confidence, n_resamples)
    p, f = as_seed_arrays(partial, "partial"), as_seed_arrays(full, "full")
    estimate, reps = _ratio_replicates(p, f, statistic, method, n_resamples, np.random.default_rng(seed))
    low, high = _percentile_ci(reps, confidence)
    return Estimate(
        estimate=float(estimate), low=low, high=high,
        method=_retention_method(statistic, method, confidence),
        n_seeds=(len(p), len(f)), n_episodes=(sum(a.size for a in p), sum(a.size for a in f)),
        confidence=confidence,
    )


def mean_retention(
    pairs: Sequence[tuple[ReturnsBySeed, ReturnsBySeed]],
    statistic: StatisticName = "median",
    method: Literal["stratified", "pooled"] = "stratified",
    confidence: float = 0.95,
    n_resamples: int = DEFAULT_RESAMPLES,
    seed: int = 0,
) -> Estimate:
    """The mean over envs of retention, one ``(partial, full)`` pair per env, with a percentile CI.

    Each env's two samples are resampled independently of every other (they come from different runs);
    replicate i of the mean is the mean of the envs' replicates i. NaN as in :func:`retention` when any
    env's ratio is undefined. ``n_seeds`` and ``n_episodes`` are totals over the envs.
    """
    _check_common(confidence, n_resamples)
    if not pairs:
        raise ValueError("mean_retention needs at least one (partial, full) pair, got none")
    rng = np.random.default_rng(seed)
    estimates, reps, seeds, episodes = [], [], [0, 0], [0, 0]
    for i, (partial, full) in enumerate(pairs):
        p, f = as_seed_arrays(partial, f"partial #{i}"), as_seed_arrays(full, f"full #{i}")
        est, rep = _ratio_replicates(p, f, statistic, method, n_resamples, rng)
        estimates.append(est)
        reps.append(rep)
        seeds = [seeds[0] + len(p), seeds[1] + len(f)]
        episodes = [episodes[0] + sum(a.size for a in p), episodes[1] + sum(a.size for a in f)]
    low, high = _percentile_ci(np.mean(reps, axis=0), confidence)
    return Estimate(
        estimate=float(np.mean(estimates)), low=low, high=high,
        method=_retention_method(statistic, method, confidence, f"mean over {counted(len(pairs), 'env')} of retention"),
        n_seeds=(seeds[0], seeds[1]), n_episodes=(int(episodes[0]), int(episodes[1])), confidence=confidence,
    )


def _seed_scores(arrays: list[np.ndarray], per_seed: str) -> np.ndarray:
    if per_seed == "mean":
        return np.array([a.mean() for a in arrays])
    if per_seed == "median":
        return np.array([np.median(a) for a in arrays])
    raise ValueError(f"unknown per_seed score {per_seed!r}; allowed: mean, median")


def _prob_greater(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) + P(X = Y) / 2 over all pairs, row-wise for [..., N] and [..., M]."""
    diff = x[..., :, None] - y[..., None, :]
    return np.mean((diff > 0) + 0.5 * (diff == 0), axis=(-2, -1))


def probability_of_improvement(
    x_by_seed: ReturnsBySeed,
    y_by_seed: ReturnsBySeed,
    per_seed: Literal["mean", "median"] = "mean",
    confidence: float = 0.95,
    n_resamples: int = DEFAULT_RESAMPLES,
    seed: int = 0,
) -> Estimate:
    """P(X > Y) over seeds, ties counting 1/2 (the Mann-Whitney U statistic divided by N*M).

    Each seed is scored by the ``per_seed`` statistic of its episodes (rliable scores runs); the
    estimate compares every seed of X with every seed of Y. The CI resamples the seeds of X and of Y
    independently.
    """
    _check_common(confidence, n_resamples)
    xs = _seed_scores(as_seed_arrays(x_by_seed, "x_by_seed"), per_seed)
    ys = _seed_scores(as_seed_arrays(y_by_seed, "y_by_seed"), per_seed)
    rng = np.random.default_rng(seed)
    batch = max(1, _BATCH_ELEMENTS // (xs.size * ys.size))
    reps = np.empty(n_resamples)
    for start in range(0, n_resamples, batch):
        b = min(batch, n_resamples - start)
        xb = xs[rng.integers(0, xs.size, size=(b, xs.size))]
        yb = ys[rng.integers(0, ys.size, size=(b, ys.size))]
        reps[start : start + b] = _prob_greater(xb, yb)
    low, high = _percentile_ci(reps, confidence)
    nx = sum(a.size for a in as_seed_arrays(x_by_seed))
    ny = sum(a.size for a in as_seed_arrays(y_by_seed))
    return Estimate(
        estimate=float(_prob_greater(xs, ys)), low=low, high=high,
        method=f"P(X > Y) over seeds (per-seed {per_seed}), stratified bootstrap over seeds "
        f"{100 * confidence:g}%",
        n_seeds=(xs.size, ys.size), n_episodes=(nx, ny), confidence=confidence,
    )


# ------------------------------------------------------------------------------- robustness curves


def area_under_curve(levels: Sequence[float], values: Sequence[float] | np.ndarray) -> np.ndarray:
    """Trapezoid area of ``values`` over ``levels``, divided by the range of the levels (the curve's mean
    height over the range, in return units). ``values`` is [..., n_levels]; levels need not be sorted."""
    x = np.asarray(levels, dtype=float)
    y = np.asarray(values, dtype=float)
    if x.ndim != 1 or x.size < 2 or y.shape[-1] != x.size:
        raise ValueError(f"need at least 2 levels and one value per level, got {x.size} levels and values of "
                         f"shape {y.shape}")
    if np.unique(x).size != x.size:
        raise ValueError(f"levels must be distinct, got {x.tolist()}")
    order = np.argsort(x)
    x, y = x[order], y[..., order]
    area = np.sum(np.diff(x) * (y[..., 1:] + y[..., :-1]) / 2.0, axis=-1)  # numpy 1.26 has no np.trapezoid
    return area / (x[-1] - x[0])


def _paired_replicates(per_level: list[list[np.ndarray]], statistic: str, n_resamples: int,
                       rng: np.random.Generator) -> np.ndarray:
    """[n_resamples, n_levels] replicates of ``statistic``: each replicate draws seeds once, with
    replacement, and takes the statistic over the pooled episodes of those seeds at every level."""
    data = [_pad(arrays) for arrays in per_level]
    fns = [_statistic_fn(statistic, nan_aware=bool(np.isnan(d).any())) for d in data]  # NaN only pads
    n_seeds, width = len(per_level[0]), max(d.shape[1] for d in data)
    batch = max(1, _BATCH_ELEMENTS // (n_seeds * width))
    out = np.empty((n_resamples, len(data)))
    for start in range(0, n_resamples, batch):
        b = min(batch, n_resamples - start)
        seeds = rng.integers(0, n_seeds, size=(b, n_seeds))  # the same seeds at every level: paired
        for j, (d, fn) in enumerate(zip(data, fns, strict=True)):
            out[start : start + b, j] = fn(d[seeds].reshape(b, -1))
    return out


def auc_stratified_ci(
    levels: Sequence[float],
    returns_by_level: Sequence[ReturnsBySeed],
    statistic: StatisticName = "median",
    confidence: float = 0.95,
    n_resamples: int = DEFAULT_RESAMPLES,
    seed: int = 0,
) -> Estimate:
    """Area under the curve of ``statistic`` against availability (:func:`area_under_curve`), with a CI
    from resampling seeds.

    ``returns_by_level[j]`` holds the returns at ``levels[j]`` grouped by seed, the seeds in the same order
    at every level (seed i is one trained policy evaluated at every level). A replicate draws seeds once
    and uses them at every level, so a policy's whole curve moves together (a paired cluster bootstrap);
    drawing seeds per level independently would mix curves of different policies.
    """
    _check_common(confidence, n_resamples)
    if len(levels) != len(returns_by_level):
        raise ValueError(f"got {len(levels)} levels but returns for {len(returns_by_level)}")
    per_level = [as_seed_arrays(r, f"returns at level {lv}") for lv, r in zip(levels, returns_by_level, strict=True)]
    n_seeds = {len(a) for a in per_level}
    if len(n_seeds) != 1:
        raise ValueError(f"every level needs the same seeds, got seed counts {[len(a) for a in per_level]}")
    point = [point_estimate(a, statistic) for a in per_level]
    estimate = float(area_under_curve(levels, point))
    reps = area_under_curve(levels, _paired_replicates(per_level, statistic, n_resamples,
                                                       np.random.default_rng(seed)))
    low, high = _percentile_ci(reps, confidence)
    return Estimate(
        estimate=estimate, low=low, high=high,
        method=(f"AUC of {_LABELS[statistic]} over availability (trapezoid / range), stratified bootstrap over "
                f"seeds, paired across levels {100 * confidence:g}%"),
        n_seeds=n_seeds.pop(), n_episodes=int(sum(a.size for arrays in per_level for a in arrays)),
        confidence=confidence,
    )
