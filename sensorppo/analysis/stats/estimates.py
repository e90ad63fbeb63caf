"""One cell's returns: point estimates with bootstrap confidence intervals (pooled or stratified over
seeds), and the resampling they share. The package docstring (:mod:`sensorppo.analysis.stats`) says what
the two kinds of interval mean; docs/statistics.md explains the choices."""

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
