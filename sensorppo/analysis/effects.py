"""Claim effects computed inside one stratified bootstrap over seeds, with what the design could detect.

A *cell* (env × encoder × training condition × evaluation condition) holds returns grouped by seed; a
seed is identified by (run directory, seed number). One bootstrap resample draws, in every cell, as many
seeds as the cell has, with replacement (the cells are the strata, the seed the unit of replication), and
takes the cell's statistic (median, P10, ...) over the pooled episodes of the drawn seeds. The draws of a
cell are fixed by the report seed and the cell's seeds, so every statistic and every claim sees the same
resamples, and two cells holding the same policies (one agent evaluated under two conditions) get the
same draws: a comparison between them is paired.

An *effect* is a function of cell statistics (a difference, a ratio, X minus the best other) applied
alike to the point estimates and to every resample; its interval is the percentile interval of the
resampled values. Beside it the same effect from the pooled-episode bootstrap (episodes resampled as if
independent, the paper's statistic) is kept for display only. docs/statistics.md defines the effects.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats as sps

from sensorppo.analysis import stats
from sensorppo.analysis.verdicts import MIN_SEEDS, judge

POWER = 0.8
DETECTABLE_METHOD = ("smallest effect detectable at 80% power, two-sided 5%: (z_0.975 + z_0.80) × the "
                     "effect's bootstrap standard error over seeds × √(n/(n−1)), n = fewest seeds of a cell")


@dataclass(frozen=True)
class CellStat:
    """One cell's statistic: point estimate (all episodes pooled), replicates over seeds and over pooled
    episodes (one per resample), and the cell's seed and episode counts."""

    point: float
    seeds: np.ndarray
    episodes: np.ndarray
    n_seeds: int
    n_episodes: int


class Resampler:
    """Cell statistics over one set of seed draws per cell, computed on request and kept.

    ``cells`` maps a cell key to ``(arrays, ids)``: the returns, one array per seed, and one hashable id
    per seed (run, seed). The same ``cells``, ``n_resamples`` and ``seed`` give the same replicates.
    """

    def __init__(self, cells: Mapping[Hashable, tuple[Sequence[np.ndarray], Sequence[Hashable]]],
                 n_resamples: int, seed: int = 0) -> None:
        if n_resamples < 1:
            raise ValueError(f"n_resamples must be >= 1, got {n_resamples}")
        self.n_resamples, self.seed = n_resamples, seed
        self._cells = {k: (stats.as_seed_arrays(list(a), f"cell {k}"), tuple(ids)) for k, (a, ids) in cells.items()}
        self._cache: dict[tuple[Hashable, str], CellStat] = {}

    def __contains__(self, key: Hashable) -> bool:
        return key in self._cells

    def keys(self) -> list[Hashable]:
        """The cell keys, in the order given."""
        return list(self._cells)

    def _rng(self, ids: tuple, tag: int) -> np.random.Generator:
        # Keyed by the cell's seeds, not its position: cells of the same policies draw alike (paired).
        return np.random.default_rng([self.seed, tag, zlib.crc32(repr(ids).encode())])

    def stat(self, key: Hashable, statistic: str = "median") -> CellStat:
        """``statistic`` of cell ``key`` with its replicates over seeds and over pooled episodes."""
        if (key, statistic) not in self._cache:
            if key not in self._cells:
                raise KeyError(f"no cell {key!r}")
            arrays, ids = self._cells[key]
            draws = stats.seed_draws(len(arrays), self.n_resamples, self._rng(ids, 0))
            self._cache[key, statistic] = CellStat(
                point=stats.point_estimate(arrays, statistic),
                seeds=stats.replicates_from_draws(arrays, statistic, draws),
                episodes=stats.pooled_replicates(arrays, statistic, self.n_resamples, self._rng(ids, 1)),
                n_seeds=len(arrays), n_episodes=int(sum(a.size for a in arrays)))
        return self._cache[key, statistic]


# ---------------------------------------------------------------------------------------- arithmetic


def best_of(values: Sequence[Any]) -> Any:
    """The element-wise maximum of scalars or of replicate arrays (the best other, per resample)."""
    return np.max(np.stack([np.asarray(v, dtype=float) for v in values]), axis=0)


def worst_of(values: Sequence[Any]) -> Any:
    """The element-wise minimum of scalars or of replicate arrays."""
    return np.min(np.stack([np.asarray(v, dtype=float) for v in values]), axis=0)


def middle_of(values: Sequence[Any]) -> Any:
    """The element-wise median of scalars or of replicate arrays."""
    return np.median(np.stack([np.asarray(v, dtype=float) for v in values]), axis=0)


def ratio(num: Any, den: Any) -> Any:
    """num / den, NaN where the denominator is not positive (a ratio to it says nothing)."""
    num, den = np.asarray(num, dtype=float), np.asarray(den, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, num / den, np.nan)


# ------------------------------------------------------------------------------------------- effects


def percentile_interval(replicates: np.ndarray, confidence: float = 0.95) -> tuple[float, float]:
    """The percentile interval of ``replicates``; NaN when any replicate is undefined."""
    if np.isnan(replicates).any():
        return float("nan"), float("nan")
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(replicates, [alpha, 1.0 - alpha])
    return float(low), float(high)


def detectable_effect(replicates: np.ndarray, n_seeds: int, confidence: float = 0.95,
                      power: float = POWER) -> float:
    """The smallest effect (distance from the null) this design detects with probability ``power`` at a
    two-sided level of 1 − ``confidence``: (z_{1−α/2} + z_power) · SE, SE the standard deviation of the
    effect's replicates over seeds times √(n/(n−1)) (a bootstrap over n seeds shrinks a mean's variance by
    (n−1)/n). ``n_seeds`` is the fewest seeds of a cell the effect uses; infinite below 2 seeds, NaN when
    a replicate is undefined."""
    if n_seeds < MIN_SEEDS:
        return float("inf")
    if np.isnan(replicates).any():
        return float("nan")
    se = float(np.std(replicates, ddof=1)) * math.sqrt(n_seeds / (n_seeds - 1)) if replicates.size > 1 else 0.0
    z = sps.norm.ppf(1.0 - (1.0 - confidence) / 2.0) + sps.norm.ppf(power)
    return float(z * se)


@dataclass(frozen=True)
class Effect:
    """A claim's effect: the estimate with its seed-level interval, the null it is judged against and
    the side the claim predicts, the smallest detectable effect, the pooled-episode interval (shown, not
    judged), and the cells behind it as (label, seeds, episodes)."""

    what: str
    estimate: float
    low: float
    high: float
    null: float
    claimed: str
    detectable: float
    pooled_low: float
    pooled_high: float
    cells: tuple[tuple[str, int, int], ...]
    confidence: float = 0.95
    digits: int = 1

    @property
    def min_seeds(self) -> int:
        return min((n for _, n, _ in self.cells), default=0)

    @property
    def verdict(self) -> str:
        """The seed-level verdict (:func:`sensorppo.analysis.verdicts.judge`)."""
        return judge(self.low, self.high, self.null, self.claimed, self.min_seeds)

    @property
    def pooled_verdict(self) -> str:
        """What the pooled-episode interval would say (episodes treated as independent); display only."""
        return judge(self.pooled_low, self.pooled_high, self.null, self.claimed)

    @property
    def thin_cells(self) -> list[str]:
        """Cells with too few seeds for a seed-level interval."""
        return [label for label, n, _ in self.cells if n < MIN_SEEDS]


def evaluate(cells: Mapping[str, CellStat], fn: Callable[[Mapping[str, Any]], Any]) -> tuple[float, np.ndarray,
                                                                                           np.ndarray]:
    """``fn`` of the cells' point estimates, of their replicates over seeds and over pooled episodes."""
    point = float(fn({k: c.point for k, c in cells.items()}))
    over_seeds = np.asarray(fn({k: c.seeds for k, c in cells.items()}), dtype=float)
    over_episodes = np.asarray(fn({k: c.episodes for k, c in cells.items()}), dtype=float)
    return point, over_seeds, over_episodes


def effect(cells: Mapping[str, CellStat], fn: Callable[[Mapping[str, Any]], Any], what: str, null: float,
           claimed: str, confidence: float = 0.95, digits: int = 1) -> Effect:
    """The effect ``fn`` of the labelled ``cells`` (label -> :class:`CellStat`), resampled alike: ``fn``
    takes a mapping label -> value and works on scalars and on replicate arrays element-wise. ``digits``
    is how the report prints it."""
    point, over_seeds, over_episodes = evaluate(cells, fn)
    low, high = percentile_interval(over_seeds, confidence)
    plow, phigh = percentile_interval(over_episodes, confidence)
    counts = tuple((label, c.n_seeds, c.n_episodes) for label, c in cells.items())
    fewest = min(c.n_seeds for c in cells.values())
    return Effect(what=what, estimate=point, low=low, high=high, null=null, claimed=claimed,
                  detectable=detectable_effect(over_seeds, fewest, confidence), pooled_low=plow,
                  pooled_high=phigh, cells=counts, confidence=confidence, digits=digits)


def ranking(points: Mapping[str, float], replicates: Mapping[str, np.ndarray],
            higher_first: bool = True) -> list[tuple[str, int, float, float]]:
    """(label, rank, point, P(first)) per item, rank 1 = highest point (lowest with ``higher_first=False``);
    P(first) = the share of resamples in which the item ranks first. Items with an undefined point or
    replicate are ranked last and get P(first) NaN."""
    labels = list(points)
    if not labels:
        return []
    sign = 1.0 if higher_first else -1.0
    reps = np.stack([sign * np.asarray(replicates[k], dtype=float) for k in labels])
    defined = ~np.isnan(reps).any(axis=1)
    first = np.full(len(labels), np.nan)
    if defined.any():
        winners = np.argmax(np.where(defined[:, None], reps, -np.inf), axis=0)
        first[defined] = np.bincount(winners, minlength=len(labels))[defined] / reps.shape[1]
    order = sorted(labels, key=lambda k: (math.isnan(points[k]), -sign * points[k] if not math.isnan(points[k])
                                          else 0.0))
    return [(k, i + 1, float(points[k]), float(first[labels.index(k)])) for i, k in enumerate(order)]
