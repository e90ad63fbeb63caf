"""Tests of an effect: bootstrap and BCa p-values, Holm's correction, the seed-permutation test, run scores.

Pure functions over small arrays (replicates of an effect, per-seed scores), so each can be checked on a
tiny matrix. docs/statistics.md says how the report uses them:

- :func:`bootstrap_p`: the two-sided p-value of an effect from its bootstrap replicates, the same
  replicates that give its percentile interval;
- :func:`holm`: Holm's step-down adjustment of a family of p-values;
- :func:`bca_interval`, :func:`bca_p`: the bias-corrected and accelerated interval (the same formula as
  ``scipy.stats.bootstrap(method="BCa")``, over the replicates given) and the p-value it implies, for
  tail statistics whose percentile intervals under-cover;
- :func:`permutation_test`: the seed-permutation test of two cells (all splits when they are few
  enough, Monte Carlo with its standard error otherwise), through ``scipy.stats.permutation_test``;
- :func:`run_scores`, :func:`iqm_of_runs`: rliable's interquartile mean over run scores (each seed's mean
  return) with its stratified bootstrap interval.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import special
from scipy import stats as sps

EXACT_LIMIT = 20_000
"""The permutation test enumerates every split of the seeds when there are at most this many
(8 + 8 seeds: 12,870; paired 8 seeds: 256), and draws this many at random otherwise."""


# ------------------------------------------------------------------------------------- p-values


def bootstrap_p(replicates: np.ndarray, null: float) -> float:
    """Two-sided bootstrap p-value of an effect against ``null``: min(1, 2·min(P*(θ* ≤ null),
    P*(θ* ≥ null))) over the replicates (ties count on both sides). NaN when a replicate is undefined.
    Zero when no replicate reaches the null: the resolution is 1 / (number of replicates)."""
    reps = np.asarray(replicates, dtype=float)
    if reps.size == 0 or np.isnan(reps).any():
        return float("nan")
    return float(min(1.0, 2.0 * min(np.mean(reps <= null), np.mean(reps >= null))))


def side(estimate: float, replicates: np.ndarray, null: float) -> str | None:
    """"above" / "below": the side of ``null`` where the estimate and the bulk of the replicates (their
    median) both lie; None when they disagree or either sits on the null."""
    reps = np.asarray(replicates, dtype=float)
    if not math.isfinite(estimate) or reps.size == 0 or np.isnan(reps).any():
        return None
    centre = float(np.median(reps))
    if estimate > null and centre > null:
        return "above"
    if estimate < null and centre < null:
        return "below"
    return None


def holm(pvalues: Sequence[float]) -> np.ndarray:
    """Holm's step-down adjusted p-values, in the input order: the k-th smallest of m is multiplied by
    m − k + 1, made non-decreasing, capped at 1. NaN entries stay NaN and are not counted in m."""
    p = np.asarray(pvalues, dtype=float)
    out = np.full(p.shape, np.nan)
    finite = np.flatnonzero(np.isfinite(p))
    m = finite.size
    if m == 0:
        return out
    order = finite[np.argsort(p[finite], kind="stable")]
    scaled = np.minimum(1.0, p[order] * (m - np.arange(m)))
    out[order] = np.maximum.accumulate(scaled)
    return out


# ------------------------------------------------------------------------------------------- BCa


def bca_acceleration(jackknife: Sequence[np.ndarray]) -> float:
    """The BCa acceleration from the jackknife values of an effect, one array per sample (a stratum of
    the bootstrap: one cell, or cells holding the same seeds), each value the effect with one seed of that
    sample left out. The multi-sample formula of ``scipy.stats.bootstrap``: with U = (n − 1)(mean − θ_(i)),
    a = Σ_samples ΣU³/n³ / (6 (Σ_samples ΣU²/n²)^{3/2}). Zero when the jackknife does not vary."""
    nums, dens = 0.0, 0.0
    for values in jackknife:
        v = np.asarray(values, dtype=float)
        n = v.size
        if n < 2:
            continue
        u = (n - 1) * (v.mean() - v)
        nums += float(np.sum(u**3)) / n**3
        dens += float(np.sum(u**2)) / n**2
    return 0.0 if dens == 0 else nums / (6.0 * dens**1.5)


def _z0(replicates: np.ndarray, estimate: float) -> float:
    """Bias correction: Φ⁻¹ of the share of replicates below the estimate (ties half), as scipy takes it."""
    share = (np.mean(replicates < estimate) + np.mean(replicates <= estimate)) / 2.0
    return float(sps.norm.ppf(share))


def bca_interval(replicates: np.ndarray, estimate: float, acceleration: float,
                 confidence: float = 0.95) -> tuple[float, float]:
    """The BCa interval over ``replicates``: their quantiles at Φ(z0 + (z0 + z)/(1 − a(z0 + z))) for
    z = ±z_{(1+confidence)/2}. NaN when a replicate is undefined or the bias correction is infinite (the
    estimate lies beyond every replicate)."""
    reps = np.asarray(replicates, dtype=float)
    if reps.size == 0 or np.isnan(reps).any() or not math.isfinite(estimate):
        return float("nan"), float("nan")
    z0 = _z0(reps, estimate)
    if not math.isfinite(z0):
        return float("nan"), float("nan")
    z = sps.norm.ppf((1.0 + confidence) / 2.0)
    levels = [sps.norm.cdf(z0 + (z0 + s) / (1.0 - acceleration * (z0 + s))) for s in (-z, z)]
    low, high = np.quantile(reps, levels)
    return float(low), float(high)


def bca_p(replicates: np.ndarray, estimate: float, acceleration: float, null: float) -> float:
    """The two-sided p-value the BCa interval implies: 2·min(β, 1 − β), β the level at which the BCa
    bound reaches ``null`` (the inverse of the BCa map, with the null's place G among the replicates,
    ties half: Φ⁻¹(G) − z0 = w, β = Φ(w / (1 + a·w) − z0)). Zero when the null lies beyond every
    replicate or outside the map's range; NaN when a replicate is undefined."""
    reps = np.asarray(replicates, dtype=float)
    if reps.size == 0 or np.isnan(reps).any() or not math.isfinite(estimate):
        return float("nan")
    z0 = _z0(reps, estimate)
    g = (np.mean(reps < null) + np.mean(reps <= null)) / 2.0
    if not math.isfinite(z0) or g <= 0.0 or g >= 1.0:
        return 0.0
    w = float(sps.norm.ppf(g)) - z0
    if 1.0 + acceleration * w <= 0.0:
        return 0.0
    beta = float(sps.norm.cdf(w / (1.0 + acceleration * w) - z0))
    return float(min(1.0, 2.0 * min(beta, 1.0 - beta)))


# ------------------------------------------------------------------------------- permutation test


@dataclass(frozen=True)
class Permutation:
    """A seed-permutation test: the statistic, its two-sided p-value, whether every arrangement was
    enumerated (exact) or ``n`` drawn at random (then ``se`` is the p-value's Monte Carlo standard
    error), and a label saying what was permuted."""

    statistic: float
    p: float
    exact: bool
    n: int
    se: float
    method: str

    def format(self) -> str:
        """"0.012 (exact, 12,870 splits)" or "0.031 ± 0.001 (Monte Carlo, 20,000 splits)"."""
        if not math.isfinite(self.p):
            return "undefined"
        if self.exact:
            return f"{self.p:.3g} (exact, {self.n:,} {'sign flips' if 'paired' in self.method else 'splits'})"
        return f"{self.p:.3g} ± {self.se:.1g} (Monte Carlo, {self.n:,})"


def _median_difference(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.median(x, axis=axis) - np.median(y, axis=axis)


def _mean(d: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.mean(d, axis=axis)


def permutation_test(x: Sequence[float], y: Sequence[float], paired: bool = False, seed: int = 0,
                     limit: int = EXACT_LIMIT) -> Permutation:
    """Two-sided seed-permutation test of two cells from per-seed scores ``x`` and ``y``.

    Independent cells (different agents): the statistic is median(x) − median(y) and the null
    distribution comes from every split of the pooled seeds into groups of the two sizes. Paired cells
    (the same agents under two conditions, ``x[i]`` and ``y[i]`` one seed): the statistic is the mean of
    the per-seed differences and the null flips the sign of each difference (Fisher-Pitman; the median's
    sign-flip distribution is too coarse: with 8 seeds all on one side it cannot go below 16/256). Every
    arrangement is
    enumerated when there are at most ``limit``; otherwise ``limit`` are drawn (``scipy`` then adds one
    to count and total) and the Monte Carlo standard error √(p(1 − p)/n) is given."""
    a, b = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if paired and a.shape != b.shape:
        raise ValueError(f"paired scores need one value per seed in both cells, got {a.size} and {b.size}")
    if a.size < 1 or b.size < 1 or np.isnan(a).any() or np.isnan(b).any():
        return Permutation(float("nan"), float("nan"), False, 0, float("nan"), "undefined")
    rng = np.random.default_rng(seed)
    if paired:
        total = 2 ** a.size
        res = sps.permutation_test((a - b,), _mean, permutation_type="samples", vectorized=True,
                                   n_resamples=limit, alternative="two-sided", rng=rng)
        method = "paired: mean of per-seed differences, signs flipped"
    else:
        total = int(special.comb(a.size + b.size, a.size, exact=True))
        res = sps.permutation_test((a, b), _median_difference, permutation_type="independent", vectorized=True,
                                   n_resamples=limit, alternative="two-sided", rng=rng)
        method = "independent: difference of the cells' medians of per-seed scores, seeds split anew"
    exact = total <= limit
    n = total if exact else limit
    p = float(res.pvalue)
    se = 0.0 if exact else math.sqrt(p * (1.0 - p) / n)
    return Permutation(float(res.statistic), p, exact, n, se, method)


# ------------------------------------------------------------------------------------ run scores


def run_scores(arrays: Sequence[np.ndarray]) -> np.ndarray:
    """rliable's run score: each seed's mean return, one value per seed."""
    return np.array([float(np.mean(a)) for a in arrays])


def iqm_of_runs(arrays: Sequence[np.ndarray], confidence: float = 0.95, n_resamples: int = 2000,
                seed: int = 0) -> tuple[float, float, float]:
    """rliable's IQM: ``scipy.stats.trim_mean`` (25% cut from each end, int(0.25·n) values) of the run
    scores, with the percentile interval of a bootstrap over seeds (one task: rliable's stratified
    bootstrap resamples the runs). Returns (estimate, low, high)."""
    scores = run_scores(arrays)
    if scores.size == 0:
        raise ValueError("IQM of run scores needs at least one seed")
    rng = np.random.default_rng(seed)
    draws = scores[rng.integers(0, scores.size, size=(n_resamples, scores.size))]
    reps = sps.trim_mean(draws, 0.25, axis=1)
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(reps, [alpha, 1.0 - alpha])
    return float(sps.trim_mean(scores, 0.25)), float(low), float(high)


IQM_RUNS_METHOD = ("IQM of run scores (each seed's mean return; rliable), scipy.stats.trim_mean 25%, "
                   "stratified bootstrap over seeds, percentile 95%")
