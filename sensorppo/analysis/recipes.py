"""How each effect is made from the cells, so that it can be remade with seeds left out.

Two kinds of recipe, both computed in the cells' one bootstrap (:class:`sensorppo.analysis.effects.Resampler`):

- :class:`CellRecipe`: a function of cell statistics (each cell's median, P10, ... over its pooled
  episodes), e.g. the Transformer's median minus the best other's;
- :class:`SeedRecipe`: a per-seed paired contrast (cells holding the same agents), summarised over seeds by
  its median, e.g. each seed's retention under ``paper+hold`` minus under ``paper``.

:func:`measure` turns a recipe into an :class:`~sensorppo.analysis.effects.Effect` (interval, p-value,
detectable effect, the seed-permutation test); :func:`jackknife` and :func:`recheck` remake it without a
seed, for the BCa acceleration and for leave-one-seed-out stability.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable, Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from sensorppo.analysis import inference
from sensorppo.analysis.effects import NO_DROP, Effect, Resampler, from_replicates, percentile_interval


@dataclass(frozen=True)
class CellRecipe:
    """``fn`` of the cells ``cells`` (label -> (cell key, statistic)); ``contrast`` names the two labels
    whose seeds the permutation test compares (None: not a two-cell contrast)."""

    cells: tuple[tuple[str, Hashable, str], ...]
    fn: Callable[[Mapping[str, Any]], Any]
    contrast: tuple[str, str] | None = None

    def ids(self, rs: Resampler) -> list[Hashable]:
        return list(dict.fromkeys(s for _, key, _ in self.cells for s in rs.ids(key)))

    def groups(self, rs: Resampler) -> list[tuple]:
        """The strata of the bootstrap: the distinct seed sets (cells of the same agents share one)."""
        return list(dict.fromkeys(rs.ids(key) for _, key, _ in self.cells))

    def point(self, rs: Resampler, drop: frozenset = NO_DROP) -> float:
        return float(self.fn({label: rs.point(key, st, drop) for label, key, st in self.cells}))

    def replicates(self, rs: Resampler, drop: frozenset = NO_DROP
                   ) -> tuple[float, np.ndarray, np.ndarray, tuple[tuple[str, int, int], ...]]:
        stats_ = {label: rs.stat(key, st, drop) for label, key, st in self.cells}
        point = float(self.fn({k: c.point for k, c in stats_.items()}))
        seeds = np.asarray(self.fn({k: c.seeds for k, c in stats_.items()}), dtype=float)
        episodes = np.asarray(self.fn({k: c.episodes for k, c in stats_.items()}), dtype=float)
        counts = tuple((k, c.n_seeds, c.n_episodes) for k, c in stats_.items())
        return point, seeds, episodes, counts

    def permutation(self, rs: Resampler, seed: int) -> inference.Permutation | None:
        if self.contrast is None:
            return None
        (ka, sa), (kb, sb) = ((key, st) for label in self.contrast for lab, key, st in self.cells if lab == label)
        ids_a, x = rs.seed_scores(ka, sa)
        ids_b, y = rs.seed_scores(kb, sb)
        if ids_a == ids_b:  # the same agents under two conditions: paired
            return inference.permutation_test(x, y, paired=True, seed=seed)
        return inference.permutation_test(x, y, paired=False, seed=seed)


@dataclass(frozen=True)
class SeedRecipe:
    """A per-seed paired contrast: ``fn`` maps each cell's per-seed medians (label -> array over the
    shared seeds, in one order) to one value per seed; the effect is the median over seeds, resampled with
    the seeds' one draw. ``pair`` (optional) maps the same medians to the two per-seed arrays whose
    paired permutation test is shown."""

    cells: tuple[tuple[str, Hashable], ...]
    fn: Callable[[Mapping[str, np.ndarray]], np.ndarray]
    pair: Callable[[Mapping[str, np.ndarray]], tuple[np.ndarray, np.ndarray]] | None = None

    def _values(self, rs: Resampler, drop: frozenset) -> tuple[tuple, dict[str, np.ndarray]]:
        scored = {label: rs.seed_scores(key, "median", drop) for label, key in self.cells}
        common = [s for s in next(iter(scored.values()))[0] if all(s in ids for ids, _ in scored.values())]
        values = {label: np.array([v[ids.index(s)] for s in common]) for label, (ids, v) in scored.items()}
        return tuple(common), values

    def ids(self, rs: Resampler) -> list[Hashable]:
        return list(self._values(rs, NO_DROP)[0])

    def groups(self, rs: Resampler) -> list[tuple]:
        return [self._values(rs, NO_DROP)[0]]

    def per_seed(self, rs: Resampler, drop: frozenset = NO_DROP) -> tuple[tuple, np.ndarray]:
        ids, values = self._values(rs, drop)
        return ids, np.asarray(self.fn(values), dtype=float)

    def point(self, rs: Resampler, drop: frozenset = NO_DROP) -> float:
        ids, d = self.per_seed(rs, drop)
        return float(np.median(d)) if d.size and not np.isnan(d).any() else float("nan")

    def replicates(self, rs: Resampler, drop: frozenset = NO_DROP
                   ) -> tuple[float, np.ndarray, np.ndarray, tuple[tuple[str, int, int], ...]]:
        ids, d = self.per_seed(rs, drop)
        if not ids:
            raise ValueError("a per-seed contrast needs seeds evaluated under every condition it compares")
        reps = np.median(d[rs.draws(ids)], axis=1) if not np.isnan(d).any() else np.full(rs.n_resamples, np.nan)
        counts = tuple((label, len(ids), len(ids)) for label, _ in self.cells)  # one score per seed
        point = float(np.median(d)) if not np.isnan(d).any() else float("nan")
        return point, reps, np.full(rs.n_resamples, np.nan), counts

    def permutation(self, rs: Resampler, seed: int) -> inference.Permutation | None:
        if self.pair is None:
            return None
        _, values = self._values(rs, NO_DROP)
        x, y = self.pair(values)
        return inference.permutation_test(x, y, paired=True, seed=seed)


Recipe = CellRecipe | SeedRecipe


def jackknife(rs: Resampler, recipe: Recipe, drop: frozenset = NO_DROP) -> list[np.ndarray]:
    """The effect's point estimate with each seed left out in turn (besides ``drop``), one array per
    stratum of the bootstrap (:meth:`CellRecipe.groups`)."""
    out = []
    for group in recipe.groups(rs):
        kept = [s for s in group if s not in drop]
        out.append(np.array([recipe.point(rs, drop | {s}) for s in kept]))
    return out


def _bca(rs: Resampler, recipe: Recipe, point: float, reps: np.ndarray, null: float, confidence: float,
         drop: frozenset = NO_DROP) -> tuple[float, float, float]:
    """(low, high, p) of the BCa interval, the acceleration from the jackknife over seeds."""
    a = inference.bca_acceleration(jackknife(rs, recipe, drop))
    low, high = inference.bca_interval(reps, point, a, confidence)
    return low, high, inference.bca_p(reps, point, a, null)


def measure(rs: Resampler, recipe: Recipe, what: str, null: float, claimed: str, digits: int = 1,
            interval: str = "percentile", confidence: float = 0.95) -> Effect:
    """The effect ``recipe`` makes in ``rs``'s bootstrap: estimate, interval (``"percentile"`` or
    ``"BCa"``; the BCa case also keeps the percentile bounds), raw p-value (the BCa p for a BCa interval),
    detectable effect, pooled-episode interval and the seed-permutation test where the recipe is a
    two-cell contrast."""
    if interval not in ("percentile", "BCa"):
        raise ValueError(f"interval must be 'percentile' or 'BCa', got {interval!r}")
    point, reps, episodes, counts = recipe.replicates(rs)
    extra: dict[str, Any] = {"recipe": recipe, "resampler": rs, "interval": interval}
    if min(n for _, n, _ in counts) >= 2:
        extra["permutation"] = recipe.permutation(rs, rs.seed)
    e = from_replicates(what, point, reps, episodes, counts, null, claimed, confidence, digits, **extra)
    if interval == "BCa" and math.isfinite(e.low) and e.min_seeds >= 2:
        low, high, p = _bca(rs, recipe, point, reps, null, confidence)
        e = replace(e, low=low, high=high, p=p)
    return e


def recheck(e: Effect, drop: frozenset) -> tuple[float, str | None]:
    """(raw p, side) of effect ``e`` remade without the seeds in ``drop`` (leave-one-seed-out)."""
    rs, recipe = e.resampler, e.recipe
    point, reps, _, _ = recipe.replicates(rs, drop)
    if e.interval == "BCa":
        p = _bca(rs, recipe, point, reps, e.null, e.confidence, drop)[2]
    else:
        p = inference.bootstrap_p(reps, e.null)
    return p, inference.side(point, reps, e.null)


__all__ = ["CellRecipe", "Recipe", "SeedRecipe", "jackknife", "measure", "percentile_interval", "recheck"]
