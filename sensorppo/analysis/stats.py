"""Statistics for evaluation returns: point estimates with bootstrap confidence intervals.

Every function is pure: it takes returns grouped by seed and gives back an :class:`Estimate`. Seeds are
the unit of replication (episodes of one seed share one trained policy and are not independent), so two
families of intervals are offered and labelled:

- *pooled*: episodes of all seeds are pooled and resampled as if independent (what the paper reports;
  too narrow when seeds differ);
- *stratified*: seeds are resampled with replacement, each drawn seed bringing its episodes (a cluster
  bootstrap, as rliable resamples runs); optionally the episodes within each drawn seed are resampled too.

All intervals are percentile bootstrap intervals. docs/statistics.md explains the choices.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy import stats as sps

from sensorppo.util import counted

ReturnsBySeed = Sequence[Sequence[float]] | Mapping[object, Sequence[float]] | np.ndarray
StatisticName = Literal["median", "iqm", "mean", "p10", "tail"]
# The summary statistics of a cell; "p10" and "tail" (below) describe the low-return tail, computed on
# request only.
STATISTICS: tuple[str, ...] = ("median", "iqm", "mean")
TAIL_QUANTILE = 0.1
_LABELS = {"median": "median", "iqm": "IQM of pooled episodes", "mean": "mean", "p10": "P10 (10th percentile)",
           "tail": "tail ratio (P10 / median)"}
DEFAULT_RESAMPLES = 10_000
# Bootstrap replicates are evaluated in batches so that memory stays bounded for large tables.
_BATCH_ELEMENTS = 2_000_000


@dataclass(frozen=True)
class Estimate:
    """A point estimate with a confidence interval.

    For two-sample quantities (retention, probability of improvement) ``n_seeds`` and ``n_episodes``
    are pairs: (first sample, second sample).
    """

    estimate: float
    low: float
    high: float
    method: str
    n_seeds: int | tuple[int, int]
    n_episodes: int | tuple[int, int]
    confidence: float = 0.95

    def format(self, digits: int = 1) -> str:
        """``estimate [low, high]`` with ``digits`` decimals (``nan`` where undefined)."""
        return f"{self.estimate:.{digits}f} [{self.low:.{digits}f}, {self.high:.{digits}f}]"

    @property
    def width(self) -> float:
        return self.high - self.low


# ---------------------------------------------------------------------------------------------- input


def as_seed_arrays(returns_by_seed: ReturnsBySeed, name: str = "returns_by_seed") -> list[np.ndarray]:
    """Normalize returns grouped by seed to a list of 1-D float arrays, one per seed.

    Accepts a 2-D array [seeds, episodes], a sequence of per-seed sequences (lengths may differ) or a
    mapping seed -> sequence. Rejects empty input, empty seeds and non-finite values.
    """
    if isinstance(returns_by_seed, Mapping):
        groups = list(returns_by_seed.values())
    elif isinstance(returns_by_seed, np.ndarray):
        if returns_by_seed.ndim != 2:
            raise ValueError(f"{name} as an array must be 2-D [seeds, episodes], got shape "
                             f"{returns_by_seed.shape}")
        groups = list(returns_by_seed)
    else:
        groups = list(returns_by_seed)
    if not groups:
        raise ValueError(f"{name} is empty: need at least one seed with at least one episode")
    arrays = []
    for i, g in enumerate(groups):
        a = np.asarray(g, dtype=float).reshape(-1)
        if a.size == 0:
            raise ValueError(f"{name}: seed #{i} has no episodes")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: seed #{i} holds non-finite returns (NaN or inf)")
        arrays.append(a)
    return arrays


def _check_common(confidence: float, n_resamples: int) -> None:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if n_resamples < 1:
        raise ValueError(f"n_resamples must be >= 1, got {n_resamples}")


def _statistic_fn(statistic: str, nan_aware: bool = False) -> Callable[[np.ndarray], np.ndarray]:
    """The row-wise version of a named statistic; ``nan_aware`` ignores NaN (which marks padding)."""
    if statistic not in (*STATISTICS, "p10", "tail"):
        raise ValueError(f"unknown statistic {statistic!r}; allowed: {', '.join(STATISTICS)}, p10, tail")
    if statistic == "tail":
        return lambda a: _tail_ratio_rows(a, nan_aware)
    if statistic == "p10":
        quantile = np.nanquantile if nan_aware else np.quantile
        return lambda a: quantile(a, TAIL_QUANTILE, axis=-1)
    if statistic == "iqm":
        return _nan_iqm if nan_aware else _iqm_rows
    # The NaN-aware reductions are several times slower, so they are used only where padding exists.
    if statistic == "median":
        reduce = np.nanmedian if nan_aware else np.median
    else:
        reduce = np.nanmean if nan_aware else np.mean
    return lambda a: reduce(a, axis=-1)


def _iqm_rows(a: np.ndarray) -> np.ndarray:
    """Row-wise interquartile mean of a NaN-free array (a partial sort: faster than :func:`_nan_iqm`)."""
    n = a.shape[-1]
    cut = int(n * 0.25)
    if cut == 0:
        return a.mean(axis=-1)
    middle = np.partition(a, [cut, n - cut - 1], axis=-1)[..., cut : n - cut]
    return middle.mean(axis=-1)


def _nan_iqm(a: np.ndarray) -> np.ndarray:
    """Row-wise interquartile mean ignoring NaN; matches scipy.stats.trim_mean(row, 0.25) per row."""
    a = np.sort(a, axis=-1)  # NaN sorts last
    n = np.sum(~np.isnan(a), axis=-1)
    cut = (n * 0.25).astype(int)  # trim_mean cuts int(proportion * n) values from each end
    csum = np.concatenate([np.zeros(a.shape[:-1] + (1,)), np.cumsum(np.nan_to_num(a), axis=-1)], axis=-1)
    hi = np.take_along_axis(csum, (n - cut)[..., None], axis=-1)[..., 0]
    lo = np.take_along_axis(csum, cut[..., None], axis=-1)[..., 0]
    return (hi - lo) / (n - 2 * cut)


def _tail_ratio_rows(a: np.ndarray, nan_aware: bool) -> np.ndarray:
    """Row-wise P10 / median (numpy's linear quantiles); NaN where the median is not positive.

    Lower means a heavier low-return tail relative to the typical return. A ratio to a median that is
    zero or negative says nothing about the tail, hence NaN there.
    """
    quantile = np.nanquantile if nan_aware else np.quantile
    low, mid = quantile(a, [TAIL_QUANTILE, 0.5], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(mid > 0, low / mid, np.nan)


def iqm(x: Sequence[float] | np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50% (scipy.stats.trim_mean with proportion 0.25)."""
    a = np.asarray(x, dtype=float).reshape(-1)
    if a.size == 0:
        raise ValueError("iqm of an empty sample is undefined")
    return float(sps.trim_mean(a, 0.25))


def point_estimate(returns_by_seed: ReturnsBySeed, statistic: StatisticName = "median") -> float:
    """The named statistic of all episodes pooled across seeds."""
    pooled = np.concatenate(as_seed_arrays(returns_by_seed))
    return float(_statistic_fn(statistic)(pooled[None, :])[0])


def _percentile_ci(replicates: np.ndarray, confidence: float) -> tuple[float, float]:
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(replicates, [alpha, 1.0 - alpha])
    return float(low), float(high)


# ---------------------------------------------------------------------------------------- resampling


def _pad(arrays: list[np.ndarray]) -> np.ndarray:
    """Seeds as rows of a [seeds, max_episodes] matrix, NaN-padded."""
    width = max(a.size for a in arrays)
    out = np.full((len(arrays), width), np.nan)
    for i, a in enumerate(arrays):
        out[i, : a.size] = a
    return out


def _stratified_replicates(
    arrays: list[np.ndarray], statistic: str, n_resamples: int, rng: np.random.Generator, within_seed: bool
) -> np.ndarray:
    """Bootstrap replicates of ``statistic`` over pooled episodes after resampling seeds (and episodes)."""
    data = _pad(arrays)
    counts = np.array([a.size for a in arrays])
    fn = _statistic_fn(statistic, nan_aware=bool(np.any(counts < data.shape[1])))
    n_seeds, width = data.shape
    batch = max(1, _BATCH_ELEMENTS // (n_seeds * width))
    out = np.empty(n_resamples)
    for start in range(0, n_resamples, batch):
        b = min(batch, n_resamples - start)
        seeds = rng.integers(0, n_seeds, size=(b, n_seeds))
        if within_seed:
            # Draw each slot's episodes from its own seed: index = floor(u * n_k), padding kept as NaN.
            u = rng.random((b, n_seeds, width))
            episodes = np.floor(u * counts[seeds][..., None]).astype(int)
            values = data[seeds[..., None], episodes]
            values[np.broadcast_to(np.arange(width) >= counts[seeds][..., None], values.shape)] = np.nan
        else:
            values = data[seeds]
        out[start : start + b] = fn(values.reshape(b, n_seeds * width))
    return out


def seed_draws(n_seeds: int, n_resamples: int, rng: np.random.Generator) -> np.ndarray:
    """[n_resamples, n_seeds] seed indices: each row draws ``n_seeds`` seeds with replacement."""
    _check_common(0.95, n_resamples)
    if n_seeds < 1:
        raise ValueError(f"need at least one seed to draw from, got {n_seeds}")
    return rng.integers(0, n_seeds, size=(n_resamples, n_seeds))


def replicates_from_draws(arrays: list[np.ndarray], statistic: str, draws: np.ndarray) -> np.ndarray:
    """One replicate of ``statistic`` per row of ``draws`` (from :func:`seed_draws`): the statistic over
    the pooled episodes of that row's seeds. Giving two cells the same draws pairs them (same policies)."""
    data = _pad(arrays)
    n_resamples, n_seeds = draws.shape
    if n_seeds != data.shape[0]:
        raise ValueError(f"draws pick among {counted(n_seeds, 'seed')} but the cell has {data.shape[0]}")
    fn = _statistic_fn(statistic, nan_aware=bool(np.isnan(data).any()))  # NaN only pads
    batch = max(1, _BATCH_ELEMENTS // data.size)
    out = np.empty(n_resamples)
    for start in range(0, n_resamples, batch):
        rows = draws[start : start + batch]
        out[start : start + rows.shape[0]] = fn(data[rows].reshape(rows.shape[0], -1))
    return out


def pooled_replicates(arrays: list[np.ndarray], statistic: str, n_resamples: int,
                      rng: np.random.Generator) -> np.ndarray:
    """Bootstrap replicates of ``statistic`` resampling pooled episodes as independent draws (the paper's
    resampling; too narrow when seeds differ)."""
    _check_common(0.95, n_resamples)
    return _pooled_replicates(arrays, statistic, n_resamples, rng)


def _pooled_replicates(
    arrays: list[np.ndarray], statistic: str, n_resamples: int, rng: np.random.Generator
) -> np.ndarray:
    """Bootstrap replicates of ``statistic`` resampling pooled episodes as independent draws."""
    fn = _statistic_fn(statistic)
    pooled = np.concatenate(arrays)
    batch = max(1, _BATCH_ELEMENTS // pooled.size)
    out = np.empty(n_resamples)
    for start in range(0, n_resamples, batch):
        b = min(batch, n_resamples - start)
        out[start : start + b] = fn(pooled[rng.integers(0, pooled.size, size=(b, pooled.size))])
    return out


def _replicates(arrays, statistic, method, n_resamples, rng, within_seed) -> np.ndarray:
    if method == "pooled":
        return _pooled_replicates(arrays, statistic, n_resamples, rng)
    if method == "stratified":
        return _stratified_replicates(arrays, statistic, n_resamples, rng, within_seed)
    raise ValueError(f"unknown bootstrap method {method!r}; allowed: pooled, stratified")


def _label(statistic: str, method: str, confidence: float, within_seed: bool = False) -> str:
    pct = f"{100 * confidence:g}%"
    if method == "pooled":
        return f"{_LABELS[statistic]}, pooled episodes, percentile bootstrap {pct}"
    scheme = "seeds then episodes" if within_seed else "seeds"
    return f"{_LABELS[statistic]}, stratified bootstrap over {scheme} {pct}"


# ------------------------------------------------------------------------------------- one sample


def median_ci_pooled(
    returns_by_seed: ReturnsBySeed,
    confidence: float = 0.95,
    n_resamples: int = DEFAULT_RESAMPLES,
    seed: int = 0,
) -> Estimate:
    """Median of all episodes pooled across seeds with a percentile bootstrap CI over pooled episodes.

    This is the paper's evaluation statistic. It treats episodes as independent, which ignores the
    seed-to-seed variation; see :func:`stratified_bootstrap_ci` for the interval over seeds.
    Computed with ``scipy.stats.bootstrap(method="percentile")``.
    """
    _check_common(confidence, n_resamples)
    arrays = as_seed_arrays(returns_by_seed)
    pooled = np.concatenate(arrays)
    if pooled.size < 2:  # one episode: nothing to resample, the interval is the point itself
        value = float(np.median(pooled))
        return Estimate(estimate=value, low=value, high=value, method=_label("median", "pooled", confidence),
                        n_seeds=len(arrays), n_episodes=int(pooled.size), confidence=confidence)
    res = sps.bootstrap(
        (pooled,), np.median, n_resamples=n_resamples, confidence_level=confidence, method="percentile",
        vectorized=True, batch=max(1, _BATCH_ELEMENTS // pooled.size), rng=np.random.default_rng(seed),
    )
    return Estimate(
        estimate=float(np.median(pooled)), low=float(res.confidence_interval.low),
        high=float(res.confidence_interval.high), method=_label("median", "pooled", confidence),
        n_seeds=len(arrays), n_episodes=int(pooled.size), confidence=confidence,
    )


def pooled_bootstrap_ci(
    returns_by_seed: ReturnsBySeed,
    statistic: StatisticName = "median",
    confidence: float = 0.95,
    n_resamples: int = DEFAULT_RESAMPLES,
    seed: int = 0,
) -> Estimate:
    """``statistic`` (median, iqm, mean) of pooled episodes with a percentile bootstrap CI over episodes."""
    _check_common(confidence, n_resamples)
    arrays = as_seed_arrays(returns_by_seed)
    reps = _pooled_replicates(arrays, statistic, n_resamples, np.random.default_rng(seed))
    low, high = _percentile_ci(reps, confidence)
    return Estimate(
        estimate=point_estimate(arrays, statistic), low=low, high=high,
        method=_label(statistic, "pooled", confidence), n_seeds=len(arrays),
        n_episodes=int(sum(a.size for a in arrays)), confidence=confidence,
    )


def stratified_bootstrap_ci(
    returns_by_seed: ReturnsBySeed,
    statistic: StatisticName = "median",
    confidence: float = 0.95,
    n_resamples: int = DEFAULT_RESAMPLES,
    seed: int = 0,
    within_seed: bool = False,
) -> Estimate:
    """``statistic`` (median, iqm, mean, tail) of pooled episodes with a CI from resampling seeds.

    Each replicate draws as many seeds as there are, with replacement; each drawn seed contributes all
    its episodes (a cluster bootstrap: seeds are the unit of replication). With ``within_seed=True`` the
    episodes of each drawn seed are resampled as well (a two-stage bootstrap, slightly wider). The point
    estimate is the statistic of all pooled episodes, the same as the pooled one. ``tail`` is
    P10 / median; its estimate and interval are NaN where a median (of the data or of any replicate) is
    not positive.
    """
    _check_common(confidence, n_resamples)
    arrays = as_seed_arrays(returns_by_seed)
    reps = _stratified_replicates(arrays, statistic, n_resamples, np.random.default_rng(seed), within_seed)
    low, high = _percentile_ci(reps, confidence)
    return Estimate(
        estimate=point_estimate(arrays, statistic), low=low, high=high,
        method=_label(statistic, "stratified", confidence, within_seed), n_seeds=len(arrays),
        n_episodes=int(sum(a.size for a in arrays)), confidence=confidence,
    )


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
