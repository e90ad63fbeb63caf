"""Claim effects computed inside one stratified bootstrap over seeds, with their tests.

A *cell* (env × encoder × training condition × evaluation condition) holds returns grouped by seed; a
seed is identified by (run directory, seed number). One bootstrap resample draws, in every cell, as many
seeds as the cell has, with replacement (the cells are the strata, the seed the unit of replication), and
takes the cell's statistic (median, P10, ...) over the pooled episodes of the drawn seeds. The draws of a
cell are fixed by the report seed and the cell's seeds, so every statistic and every claim sees the same
resamples, and two cells holding the same policies (one agent evaluated under two conditions) get the
same draws: a comparison between them is paired.

An *effect* is made by a recipe (:mod:`sensorppo.analysis.recipes`): a function of cell statistics (a
difference, a ratio, X minus the best other), or a summary over seeds of a per-seed paired contrast,
applied alike to the point estimates and to every resample. Its interval is the percentile interval of the
resampled values (BCa for the tail statistics), its p-value the two-sided bootstrap p from the same
replicates; the family's correction (:mod:`sensorppo.analysis.family`) adds the adjusted p-value that
decides the verdict. Beside it: the same effect from the pooled-episode bootstrap (episodes as if
independent, display only), a seed-permutation test, and leave-one-seed-out stability.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import stats as sps

from sensorppo.analysis import inference, stats
from sensorppo.analysis.verdicts import (
    ALPHA,
    DECISIVE_SEEDS,
    DESCRIPTIVE,
    MIN_SEEDS,
    NOT_TESTABLE,
    decide,
    judge,
)

POWER = 0.8
DETECTABLE_METHOD = ("smallest effect detectable at 80% power, two-sided 5%: (z_0.975 + z_0.80) × the "
                     "effect's bootstrap standard error over seeds × √(n/(n−1)), n = fewest seeds of a cell")
PRIMARY, FAMILY = "primary", "family"
ROLES = (PRIMARY, FAMILY, DESCRIPTIVE)
NO_DROP: frozenset = frozenset()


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
    per seed (run, seed). The same ``cells``, ``n_resamples`` and ``seed`` give the same replicates. A
    cell with some seeds dropped (leave-one-seed-out, the jackknife) draws from its remaining seeds' own
    stream, so cells of the same policies stay paired after a drop.
    """

    def __init__(self, cells: Mapping[Hashable, tuple[Sequence[np.ndarray], Sequence[Hashable]]],
                 n_resamples: int, seed: int = 0) -> None:
        if n_resamples < 1:
            raise ValueError(f"n_resamples must be >= 1, got {n_resamples}")
        self.n_resamples, self.seed = n_resamples, seed
        self._cells = {k: (stats.as_seed_arrays(list(a), f"cell {k}"), tuple(ids)) for k, (a, ids) in cells.items()}
        self._cache: dict[tuple, Any] = {}

    def __contains__(self, key: Hashable) -> bool:
        return key in self._cells

    def keys(self) -> list[Hashable]:
        """The cell keys, in the order given."""
        return list(self._cells)

    def ids(self, key: Hashable) -> tuple:
        """The seed ids (run, seed) of cell ``key``, in the cell's order."""
        return self._cells[key][1]

    def _rng(self, ids: tuple, tag: int) -> np.random.Generator:
        # Keyed by the cell's seeds, not its position: cells of the same policies draw alike (paired).
        return np.random.default_rng([self.seed, tag, zlib.crc32(repr(ids).encode())])

    def _kept(self, key: Hashable, drop: frozenset) -> tuple[list[np.ndarray], tuple]:
        if key not in self._cells:
            raise KeyError(f"no cell {key!r}")
        arrays, ids = self._cells[key]
        if not drop or not drop.intersection(ids):
            return arrays, ids
        kept = [i for i, s in enumerate(ids) if s not in drop]
        return [arrays[i] for i in kept], tuple(ids[i] for i in kept)

    def draws(self, ids: tuple) -> np.ndarray:
        """The [n_resamples, len(ids)] seed draws of a cell holding seeds ``ids`` (any cell with these seeds
        gets these draws)."""
        if ("draws", ids) not in self._cache:
            self._cache["draws", ids] = stats.seed_draws(len(ids), self.n_resamples, self._rng(ids, 0))
        return self._cache["draws", ids]

    def stat(self, key: Hashable, statistic: str = "median", drop: frozenset = NO_DROP) -> CellStat:
        """``statistic`` of cell ``key`` (without the seeds in ``drop``) with its replicates over seeds and,
        when nothing is dropped, over pooled episodes (NaN otherwise: only the seed-level test is redone)."""
        arrays, ids = self._kept(key, drop)
        tag = ("stat", key, statistic, ids)
        if tag not in self._cache:
            if not arrays:
                raise ValueError(f"cell {key!r} has no seed left after dropping {sorted(map(str, drop))}")
            episodes = (stats.pooled_replicates(arrays, statistic, self.n_resamples, self._rng(ids, 1))
                        if ids == self._cells[key][1] else np.full(self.n_resamples, np.nan))
            self._cache[tag] = CellStat(
                point=stats.point_estimate(arrays, statistic),
                seeds=stats.replicates_from_draws(arrays, statistic, self.draws(ids)), episodes=episodes,
                n_seeds=len(arrays), n_episodes=int(sum(a.size for a in arrays)))
        return self._cache[tag]

    def point(self, key: Hashable, statistic: str = "median", drop: frozenset = NO_DROP) -> float:
        """The point estimate of ``statistic`` of cell ``key`` without the seeds in ``drop`` (no resampling:
        what the jackknife needs)."""
        arrays, ids = self._kept(key, drop)
        tag = ("point", key, statistic, ids)
        if tag not in self._cache:
            self._cache[tag] = stats.point_estimate(arrays, statistic)
        return self._cache[tag]

    def seed_scores(self, key: Hashable, statistic: str = "median", drop: frozenset = NO_DROP
                    ) -> tuple[tuple, np.ndarray]:
        """(ids, the statistic of each seed's own episodes): per-seed scores for permutation tests and
        per-seed paired contrasts."""
        arrays, ids = self._kept(key, drop)
        return ids, np.array([stats.point_estimate([a], statistic) for a in arrays])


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
class Stability:
    """Leave-one-seed-out: the verdict recomputed with each seed the effect uses left out in turn (its
    cells lose that seed; the other cases' p-values and the family's correction as they were).
    ``changed`` lists (seed, verdict without it, adjusted p without it) for every drop that changes it."""

    drops: int
    changed: tuple[tuple[str, str, float], ...] = ()

    @property
    def survives(self) -> bool:
        return not self.changed

    def short(self) -> str:
        """"survives every drop (24)" or "changes without 13 of 24 seeds"."""
        if self.survives:
            return f"survives every drop ({self.drops})"
        return f"changes without {len(self.changed)} of {self.drops} seeds"

    def format(self) -> str:
        """:meth:`short`, then each seed whose drop changes the verdict, with the verdict and p it gives."""
        if self.survives:
            return f"survives every drop ({self.drops})"
        return (f"changes without {len(self.changed)} of {self.drops} seeds: "
                + "; ".join(f"{s} → {v} (p_adj {p:.3g})" for s, v, p in self.changed))


@dataclass(frozen=True)
class Effect:
    """A claim's effect and its tests.

    The estimate with its seed-level interval (``interval`` names its kind: percentile, or BCa for tail
    statistics), the null and the side the claim predicts, the smallest detectable effect, the
    pooled-episode interval (shown, not judged), the cells behind it as (label, seeds, episodes); ``p`` is
    the raw two-sided p-value from the same bootstrap (BCa's for a BCa interval), ``p_adjusted`` the
    family's (NaN until a family sets it: the raw p then decides), ``role`` its place in the family
    (primary, family, descriptive). ``permutation`` and ``stability`` are second opinions, shown beside.
    ``recipe`` (with the resampler) recomputes the effect with seeds left out."""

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
    p: float = float("nan")
    side: str | None = None
    interval: str = "percentile"
    percentile_low: float = float("nan")
    percentile_high: float = float("nan")
    p_adjusted: float = float("nan")
    role: str = FAMILY
    alpha: float = ALPHA
    decisive_seeds: int = DECISIVE_SEEDS
    permutation: inference.Permutation | None = None
    stability: Stability | None = None
    recipe: Any = field(default=None, compare=False, repr=False)
    resampler: Any = field(default=None, compare=False, repr=False)

    @property
    def min_seeds(self) -> int:
        return min((n for _, n, _ in self.cells), default=0)

    @property
    def resolution(self) -> float:
        """The smallest nonzero bootstrap p-value: 1 / the number of resamples (NaN without them)."""
        n = getattr(self.resampler, "n_resamples", None)
        return 1.0 / n if n else float("nan")

    @property
    def p_used(self) -> float:
        """The p-value that decides: the adjusted one once a family has set it, else the raw one."""
        return self.p if math.isnan(self.p_adjusted) else self.p_adjusted

    def decide_with(self, p: float) -> str:
        """The verdict this effect would get with (adjusted) p-value ``p``."""
        if not (math.isfinite(self.low) and math.isfinite(self.high)):
            return NOT_TESTABLE
        return decide(p, self.side, self.claimed, self.min_seeds, self.alpha, self.decisive_seeds)

    @property
    def verdict(self) -> str:
        """The family-adjusted verdict (:func:`sensorppo.analysis.verdicts.decide`); ``descriptive`` for a
        testable case outside the family."""
        v = self.decide_with(self.p_used)
        return DESCRIPTIVE if self.role == DESCRIPTIVE and v != NOT_TESTABLE else v

    @property
    def raw_verdict(self) -> str:
        """The verdict before any correction (the raw p-value at α)."""
        return self.decide_with(self.p)

    @property
    def too_few_seeds(self) -> bool:
        """Decisive before the seed rule, held back to inconclusive by fewer than ``decisive_seeds``."""
        return (MIN_SEEDS <= self.min_seeds < self.decisive_seeds and self.side is not None
                and math.isfinite(self.p_used) and self.p_used < self.alpha)

    @property
    def pooled_verdict(self) -> str:
        """What the pooled-episode interval would say (episodes treated as independent); display only."""
        return judge(self.pooled_low, self.pooled_high, self.null, self.claimed, decisive_seeds=MIN_SEEDS)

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


def from_replicates(what: str, point: float, over_seeds: np.ndarray, over_episodes: np.ndarray,
                    counts: tuple[tuple[str, int, int], ...], null: float, claimed: str, confidence: float = 0.95,
                    digits: int = 1, **extra: Any) -> Effect:
    """An :class:`Effect` from its point estimate and replicates: percentile interval, bootstrap p, side,
    detectable effect and pooled-episode interval. ``extra`` sets the other fields (BCa bounds, recipe)."""
    low, high = percentile_interval(over_seeds, confidence)
    plow, phigh = percentile_interval(over_episodes, confidence)
    fewest = min((n for _, n, _ in counts), default=0)
    fields = dict(what=what, estimate=point, low=low, high=high, null=null, claimed=claimed,
                  detectable=detectable_effect(over_seeds, fewest, confidence), pooled_low=plow, pooled_high=phigh,
                  cells=counts, confidence=confidence, digits=digits, p=inference.bootstrap_p(over_seeds, null),
                  side=inference.side(point, over_seeds, null), percentile_low=low, percentile_high=high)
    fields.update(extra)
    return Effect(**fields)


def effect(cells: Mapping[str, CellStat], fn: Callable[[Mapping[str, Any]], Any], what: str, null: float,
           claimed: str, confidence: float = 0.95, digits: int = 1) -> Effect:
    """The effect ``fn`` of the labelled ``cells`` (label -> :class:`CellStat`), resampled alike: ``fn``
    takes a mapping label -> value and works on scalars and on replicate arrays element-wise. ``digits``
    is how the report prints it. (Without a recipe: no leave-one-out, no BCa, no permutation test.)"""
    point, over_seeds, over_episodes = evaluate(cells, fn)
    counts = tuple((label, c.n_seeds, c.n_episodes) for label, c in cells.items())
    return from_replicates(what, point, over_seeds, over_episodes, counts, null, claimed, confidence, digits)


def ranking(points: Mapping[str, float], replicates: Mapping[str, np.ndarray],
            higher_first: bool = True) -> list[tuple[str, int, float, float]]:
    """(label, rank, point, first share) per item, rank 1 = highest point (lowest with
    ``higher_first=False``); the first share is the bootstrap frequency of ranking first (the share of
    resamples in which the item ranks first; not a probability that it is best). Items with an undefined
    point or replicate are ranked last and get NaN."""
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
