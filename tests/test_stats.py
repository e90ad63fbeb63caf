"""Statistics on tiny matrices with hand-computed answers."""

import numpy as np
import pytest
from scipy.stats import trim_mean

from sensorppo.analysis import stats as S
from sensorppo.analysis.stats import estimates as E

SMALL = 400  # resamples: enough for stable intervals on these tiny samples, fast


def test_hand_computed_median_and_iqm():
    # Pooled: 1 2 3 4 5 6 7 8 -> median 4.5; IQM drops int(0.25 * 8) = 2 from each end -> mean(3,4,5,6) = 4.5.
    by_seed = [[1, 2, 3, 4], [5, 6, 7, 8]]
    assert S.point_estimate(by_seed, "median") == 4.5
    assert S.point_estimate(by_seed, "mean") == 4.5
    assert S.iqm([1, 2, 3, 4, 5, 6, 7, 100]) == pytest.approx(4.5)  # the outlier is trimmed away
    # Ragged seeds: pooled 0 0 0 1 10 -> median 0, IQM drops one from each end -> mean(0, 0, 1) = 1/3.
    ragged = [[0, 0, 0], [1, 10]]
    assert S.point_estimate(ragged, "median") == 0.0
    assert S.point_estimate(ragged, "iqm") == pytest.approx(1 / 3)
    assert S.stratified_bootstrap_ci(ragged, "iqm", n_resamples=10).estimate == pytest.approx(1 / 3)


def test_rowwise_iqm_matches_trim_mean():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(4, 13))
    padded = np.full((4, 20), np.nan)
    padded[:, :13] = x
    expected = [trim_mean(row, 0.25) for row in x]
    np.testing.assert_allclose(E._nan_iqm(x), expected)
    np.testing.assert_allclose(E._nan_iqm(padded), expected)
    np.testing.assert_allclose(E._iqm_rows(x), expected)
    np.testing.assert_allclose(E._iqm_rows(x[:, :3]), x[:, :3].mean(axis=1))  # int(0.75) = 0: nothing cut


@pytest.mark.parametrize("statistic", S.STATISTICS)
def test_ci_contains_estimate_and_is_reproducible(statistic):
    rng = np.random.default_rng(0)
    by_seed = rng.normal(100.0, 10.0, size=(4, 30))
    a = S.stratified_bootstrap_ci(by_seed, statistic, n_resamples=SMALL, seed=7)
    b = S.stratified_bootstrap_ci(by_seed, statistic, n_resamples=SMALL, seed=7)
    c = S.stratified_bootstrap_ci(by_seed, statistic, n_resamples=SMALL, seed=8)
    assert a == b
    assert (a.low, a.high) != (c.low, c.high)
    assert a.low <= a.estimate <= a.high
    p = S.pooled_bootstrap_ci(by_seed, statistic, n_resamples=SMALL, seed=7)
    assert p.low <= p.estimate <= p.high
    assert p.estimate == a.estimate
    assert (a.n_seeds, a.n_episodes) == (4, 120)


def test_median_ci_pooled_is_the_papers_statistic():
    rng = np.random.default_rng(1)
    by_seed = {s: rng.normal(s, 1.0, size=50) for s in range(3)}
    est = S.median_ci_pooled(by_seed, n_resamples=SMALL, seed=0)
    assert est.estimate == pytest.approx(np.median(np.concatenate(list(by_seed.values()))))
    assert est.low <= est.estimate <= est.high
    assert est.method == "median, pooled episodes, percentile bootstrap 95%"
    assert est == S.median_ci_pooled(by_seed, n_resamples=SMALL, seed=0)
    iqm = S.stratified_bootstrap_ci(by_seed, "iqm")
    assert iqm.method == "IQM of pooled episodes, stratified bootstrap over seeds 95%"


def test_constant_sample_gives_zero_width_ci():
    const = np.full((3, 10), 42.0)
    for est in (
        S.median_ci_pooled(const, n_resamples=SMALL),
        S.stratified_bootstrap_ci(const, "iqm", n_resamples=SMALL),
        S.stratified_bootstrap_ci(const, "mean", n_resamples=SMALL, within_seed=True),
    ):
        assert (est.estimate, est.low, est.high) == (42.0, 42.0, 42.0)
        assert est.width == 0.0


def test_stratified_ci_wider_than_pooled_when_seeds_differ():
    # Five seeds whose returns sit at 0, 10, 20, 30, 40 with little noise: the pooled median hardly moves
    # when episodes are resampled, but resampling seeds moves it across clusters.
    rng = np.random.default_rng(2)
    by_seed = [rng.normal(m, 1.0, size=100) for m in (0, 10, 20, 30, 40)]
    pooled = S.median_ci_pooled(by_seed, n_resamples=SMALL)
    strat = S.stratified_bootstrap_ci(by_seed, "median", n_resamples=SMALL)
    assert pooled.width < 2.0
    assert strat.width > 10 * pooled.width
    two_stage = S.stratified_bootstrap_ci(by_seed, "median", n_resamples=SMALL, within_seed=True)
    assert two_stage.width > 10 * pooled.width


def test_probability_of_improvement_known_answers():
    low = [[1.0, 2.0], [3.0, 4.0], [2.0, 2.0]]
    high = [[10.0, 11.0], [12.0, 13.0]]
    sep = S.probability_of_improvement(high, low, n_resamples=SMALL)
    assert (sep.estimate, sep.low, sep.high) == (1.0, 1.0, 1.0)
    assert S.probability_of_improvement(low, high, n_resamples=SMALL).estimate == 0.0
    same = S.probability_of_improvement(low, low, n_resamples=SMALL)
    assert same.estimate == 0.5
    assert same.low <= 0.5 <= same.high
    # Seed means x = (1, 3), y = (2): pairs 1<2, 3>2 -> 1/2; a tie counts 1/2.
    assert S.probability_of_improvement([[1.0], [3.0]], [[2.0]]).estimate == 0.5
    assert S.probability_of_improvement([[2.0], [3.0]], [[2.0]]).estimate == 0.75
    assert sep.n_seeds == (2, 3) and sep.n_episodes == (4, 6)


def test_retention_ratio_and_ci():
    rng = np.random.default_rng(4)
    full = rng.normal(100.0, 5.0, size=(4, 40))
    partial = full * 0.5
    r = S.retention(partial, full, n_resamples=SMALL)
    assert r.estimate == pytest.approx(0.5)
    assert r.low <= 0.5 <= r.high and r.high < 1.0
    assert r.n_seeds == (4, 4)
    assert r == S.retention(partial, full, n_resamples=SMALL)
    undefined = S.retention(partial, -full, n_resamples=SMALL)
    assert np.isnan(undefined.estimate) and np.isnan(undefined.low)


def test_bad_input_is_rejected_with_a_clear_message():
    with pytest.raises(ValueError, match="empty"):
        S.median_ci_pooled([])
    with pytest.raises(ValueError, match="seed #1 has no episodes"):
        S.median_ci_pooled([[1.0], []])
    with pytest.raises(ValueError, match="non-finite"):
        S.stratified_bootstrap_ci([[1.0, float("nan")]])
    with pytest.raises(ValueError, match="allowed: median, iqm, mean"):
        S.stratified_bootstrap_ci([[1.0]], "mode")
    with pytest.raises(ValueError, match="confidence"):
        S.median_ci_pooled([[1.0]], confidence=95)
    with pytest.raises(ValueError, match="allowed: pooled, stratified"):
        S.retention([[1.0]], [[1.0]], method="episodes")


def test_single_episode_gives_a_point_interval():
    from sensorppo.analysis.stats import median_ci_pooled

    est = median_ci_pooled([[42.0]])
    assert (est.estimate, est.low, est.high) == (42.0, 42.0, 42.0)


def test_tail_ratio_is_p10_over_median():
    # Pooled 1..10 -> numpy's linear P10 = 1.9, median 5.5.
    by_seed = [[1, 2, 3, 4, 5], [6, 7, 8, 9, 10]]
    assert S.point_estimate(by_seed, "tail") == pytest.approx(1.9 / 5.5)
    est = S.stratified_bootstrap_ci(by_seed, "tail", n_resamples=SMALL)
    assert est.low <= est.estimate <= est.high
    assert est.method == "tail ratio (P10 / median), stratified bootstrap over seeds 95%"
    ragged = S.stratified_bootstrap_ci([[1, 2, 3], [4, 5, 6, 7, 8, 9, 10]], "tail", n_resamples=SMALL)
    assert ragged.estimate == pytest.approx(1.9 / 5.5) and ragged.low <= ragged.estimate <= ragged.high
    # A ratio to a median that is not positive says nothing about the tail: NaN, not a number.
    undefined = S.stratified_bootstrap_ci([[-3.0, -1.0], [-2.0, 4.0]], "tail", n_resamples=SMALL)
    assert np.isnan(undefined.estimate) and np.isnan(undefined.low) and np.isnan(undefined.high)


def test_mean_retention_averages_envs_replicate_by_replicate():
    rng = np.random.default_rng(5)
    full_a, full_b = rng.normal(100.0, 5.0, size=(4, 40)), rng.normal(1000.0, 50.0, size=(3, 40))
    m = S.mean_retention([(0.2 * full_a, full_a), (0.6 * full_b, full_b)], n_resamples=SMALL)
    assert m.estimate == pytest.approx(0.4)
    assert m.low <= 0.4 <= m.high and m.high < 0.6
    assert m.n_seeds == (7, 7) and m.n_episodes == (280, 280)
    assert m.method.startswith("mean over 2 envs of retention of median (partial / full)")
    # One env: the same resamples as retention() with the same seed.
    one = S.mean_retention([(0.2 * full_a, full_a)], n_resamples=SMALL, seed=3)
    ret = S.retention(0.2 * full_a, full_a, n_resamples=SMALL, seed=3)
    assert (one.estimate, one.low, one.high) == pytest.approx((ret.estimate, ret.low, ret.high))
    assert np.isnan(S.mean_retention([(full_a, -full_a), (full_b, full_b)], n_resamples=SMALL).low)
    with pytest.raises(ValueError, match="at least one"):
        S.mean_retention([])
