"""Tests of an effect on tiny arrays with hand-computed answers: bootstrap p, Holm, BCa, permutation, run IQM."""

import math
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from sensorppo.analysis import inference as I
from sensorppo.analysis.lengths import curve_slope
from sensorppo.analysis.tables import evaluation_summary


def test_bootstrap_p_is_twice_the_smaller_tail_ties_on_both_sides():
    assert I.bootstrap_p(np.array([1.0, 2.0, 3.0, 4.0]), 0.0) == 0.0  # no resample reaches the null
    assert I.bootstrap_p(np.array([-1.0, 1.0, 2.0, 3.0]), 0.0) == pytest.approx(0.5)  # 2 x 1/4
    assert I.bootstrap_p(np.array([0.0, 1.0, 2.0, 3.0]), 0.0) == pytest.approx(0.5)  # a tie counts below too
    assert I.bootstrap_p(np.array([0.5, 0.9, 1.2, 2.0]), 1.0) == pytest.approx(1.0)  # capped at 1
    assert math.isnan(I.bootstrap_p(np.array([1.0, np.nan]), 0.0))
    assert I.side(2.0, np.array([1.0, 2.0, 3.0]), 0.0) == "above"
    assert I.side(-2.0, np.array([-1.0, -3.0]), 0.0) == "below"
    assert I.side(2.0, np.array([-1.0, -3.0, 1.0]), 0.0) is None  # estimate and resamples disagree


def test_holm_against_a_hand_computation():
    # Sorted: 0.005 x 4 = 0.02, 0.01 x 3 = 0.03, 0.03 x 2 = 0.06, 0.04 x 1 = 0.04 -> made monotone: 0.06.
    np.testing.assert_allclose(I.holm([0.01, 0.04, 0.03, 0.005]), [0.03, 0.06, 0.06, 0.02])
    out = I.holm([0.02, np.nan, 0.5])  # NaN is not counted in m
    assert math.isnan(out[1]) and out[0] == pytest.approx(0.04) and out[2] == pytest.approx(0.5)
    np.testing.assert_allclose(I.holm([0.3, 0.6]), [0.6, 0.6])
    assert I.holm([]).size == 0


def test_bca_matches_scipy_on_the_same_replicates():
    """BCa over our replicates and jackknife equals scipy.stats.bootstrap(method="BCa") handed the same
    bootstrap distribution (n_resamples=0, bootstrap_result)."""
    rng = np.random.default_rng(3)
    x = rng.lognormal(size=12)  # skewed: BCa differs from the percentile interval
    reps = x[rng.integers(0, x.size, size=(4000, x.size))].mean(axis=1)
    jack = np.array([np.delete(x, i).mean() for i in range(x.size)])
    a = I.bca_acceleration([jack])
    low, high = I.bca_interval(reps, float(x.mean()), a)
    ref = sps.bootstrap((x,), np.mean, method="BCa", n_resamples=0,
                        bootstrap_result=SimpleNamespace(bootstrap_distribution=reps))
    assert low == pytest.approx(ref.confidence_interval.low, rel=1e-10)
    assert high == pytest.approx(ref.confidence_interval.high, rel=1e-10)
    # The p-value BCa implies is alpha where the null sits on a bound (up to the replicates' spacing, coarser
    # in the long tail).
    assert I.bca_p(reps, float(x.mean()), a, low) == pytest.approx(0.05, abs=0.006)
    assert I.bca_p(reps, float(x.mean()), a, high) == pytest.approx(0.05, abs=0.006)
    assert I.bca_p(reps, float(x.mean()), a, -1.0) == 0.0  # beyond every replicate
    assert I.bca_acceleration([np.ones(5)]) == 0.0


def test_permutation_test_enumerates_every_split_when_few():
    # x lies wholly below y: median(x) - median(y) = -3. Of the 20 splits of 6 seeds into 3 + 3, two reach
    # -3 ({1, 2, 3} and {1, 2, 4}: median 2 against 5) -> one-sided 2 / 20, two-sided 2 x 2 / 20.
    perm = I.permutation_test([1.0, 2.0, 3.0], [4.0, 5.0, 6.0])
    assert (perm.statistic, perm.exact, perm.n, perm.se) == (-3.0, True, 20, 0.0)
    assert perm.p == pytest.approx(0.2)
    # Paired, 5 seeds all one way: 2^5 sign flips, the observed and its mirror the extremes -> 2 / 32.
    paired = I.permutation_test([2.0, 3.0, 4.0, 5.0, 6.0], [1.0, 1.5, 2.0, 2.5, 3.0], paired=True)
    assert paired.exact and paired.n == 32 and paired.p == pytest.approx(2 / 32)
    assert "exact, 32 sign flips" in paired.format()
    # 8 + 8 seeds: 12,870 splits, all enumerated; with a lower limit, Monte Carlo with its standard error.
    rng = np.random.default_rng(0)
    a, b = rng.normal(0, 1, 8), rng.normal(1, 1, 8)
    assert I.permutation_test(a, b).n == 12_870 and I.permutation_test(a, b).exact
    mc = I.permutation_test(a, b, limit=500)
    assert not mc.exact and mc.n == 500 and mc.se == pytest.approx(math.sqrt(mc.p * (1 - mc.p) / 500))
    assert "Monte Carlo" in mc.format()
    with pytest.raises(ValueError, match="one value per seed"):
        I.permutation_test([1.0, 2.0], [1.0], paired=True)


def test_iqm_of_run_scores_against_a_hand_computation():
    # Eight seeds whose mean returns are 1..8 (seed k holds k episodes around its mean, so pooling episodes
    # weighs seeds unequally): rliable's IQM cuts int(0.25 x 8) = 2 run scores from each end: mean(3, 4, 5, 6).
    seeds = [np.array([k - 1.0, k + 1.0] * k) for k in range(1, 9)]
    est, low, high = I.iqm_of_runs(seeds, n_resamples=500)
    assert est == pytest.approx(4.5)
    assert low <= est <= high and (est, low, high) == I.iqm_of_runs(seeds, n_resamples=500)
    pooled = sps.trim_mean(np.concatenate(seeds), 0.25)
    assert pooled != pytest.approx(4.5)  # the pooled-episode IQM is another statistic
    # Five seeds: int(1.25) = 1 cut from each end of [0, 10, 20, 30, 100] -> mean(10, 20, 30) = 20.
    five = [np.full(3, v) for v in (10.0, 0.0, 20.0, 30.0, 100.0)]
    assert I.iqm_of_runs(five)[0] == pytest.approx(20.0)
    rows = [{"env": "E", "encoder": "mlp", "train_failure": "none", "eval_failure": "none", "seed": s,
             "episode": i, "return": r, "run": "r"} for s, a in enumerate(seeds) for i, r in enumerate(a)]
    summary = evaluation_summary(pd.DataFrame(rows), n_resamples=200)
    assert summary["iqm_runs"].iloc[0] == pytest.approx(4.5)
    assert "run scores" in summary["iqm_runs_method"].iloc[0]
    assert "pooled episodes" in summary["iqm_method"].iloc[0]


def test_learning_curve_slope_over_seeds():
    steps = np.arange(10.0) * 1000
    flat = np.tile(np.array([[100.0, 110.0, 90.0]]), (10, 1))
    rising = flat + 2.0 * steps[:, None] / 1000
    assert curve_slope(steps, rising, 200)[:3] == pytest.approx((0.002, 0.002, 0.002))  # the same slope in every seed
    slope, low, high, level = curve_slope(steps, flat, 200)
    assert (slope, low, high) == pytest.approx((0.0, 0.0, 0.0)) and level == pytest.approx(100.0)
    ragged = rising.copy()
    ragged[3, 1] = np.nan  # a seed that finished no episode in one iteration is skipped there
    assert np.isfinite(curve_slope(steps, ragged, 200)[0])
    with pytest.raises(ValueError, match="at least 2 steps"):
        curve_slope(steps[:1], rising[:1], 10)


def test_learning_curves_use_only_seeds_that_trained_through_the_window():
    """A cell whose later seeds are still training (their curves end at 40%) is judged on the seeds that
    reached the window, and says how many it left out (counted, they inflated the cell's seeds)."""
    from sensorppo.analysis.lengths import learning_curves

    steps = np.arange(1, 101) * 10_000
    rows = []
    for seed in (1, 2, 3, 4):  # rising by 100 per 100k steps, to 1M
        rows += [{"seed": seed, "global_step": s, "episodic_return": 500 + 0.001 * s + seed} for s in steps]
    for seed in (5, 6):  # still training, at 400k, far lower
        rows += [{"seed": seed, "global_step": s, "episodic_return": 50.0} for s in steps[:40]]
    df = pd.DataFrame(rows).assign(env="Hopper-v4", encoder="gru", train_failure="paper")
    row = learning_curves(df, n_resamples=200).iloc[0]
    assert row["seeds"] == 4 and "2 seeds not yet through the window left out" in row["reading"]
    assert row["slope_per_100k"] == pytest.approx(100.0) and row["reading"].startswith("still rising")
    done = learning_curves(df[df.seed <= 4], n_resamples=200).iloc[0]
    assert done["seeds"] == 4 and "left out" not in done["reading"]


def test_a_learning_curve_of_one_seed_is_not_judged():
    """One seed resampled gives a zero-width interval, which would call any wiggle "falling" or "still
    rising": the slope is shown, the interval left empty and the reading says why."""
    from sensorppo.analysis.lengths import learning_curves

    steps = np.arange(1, 101) * 10_000
    df = pd.DataFrame([{"seed": 1, "global_step": s, "episodic_return": 900 - 0.0001 * s} for s in steps])
    row = learning_curves(df.assign(env="Hopper-v4", encoder="transformer", train_failure="paper"),
                          n_resamples=200).iloc[0]
    assert row["seeds"] == 1 and row["reading"].startswith("not judged (1 seed")
    assert row["slope_per_100k"] == pytest.approx(-10.0) and np.isnan(row["low"]) and np.isnan(row["high"])
    from sensorppo.analysis.report.lengths import curves_view

    shown = curves_view(pd.DataFrame([row])).iloc[0]["slope per 100k steps [CI]"]
    assert shown == "-10.0 (no interval)"
