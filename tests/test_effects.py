"""Verdict rules and claim effects on tiny matrices with hand-computed answers."""

import math

import numpy as np
import pytest
from scipy.stats import norm

from sensorppo.analysis import effects as E
from sensorppo.analysis import stats as S
from sensorppo.analysis.verdicts import (
    ABOVE,
    BELOW,
    CONTRADICTED,
    INCONCLUSIVE,
    NOT_TESTABLE,
    SUPPORTED,
    combine,
    decide,
    judge,
    lean,
)


def test_judge_reads_the_effects_own_interval():
    assert judge(0.5, 2.0, 0.0, ABOVE) == SUPPORTED
    assert judge(-2.0, -0.5, 0.0, ABOVE) == CONTRADICTED
    assert judge(-1.0, 1.0, 0.0, ABOVE) == INCONCLUSIVE
    assert judge(0.0, 1.0, 0.0, ABOVE) == INCONCLUSIVE  # touching the null is not excluding it
    assert judge(0.36, 0.97, 1.0, BELOW) == SUPPORTED  # a retention interval below 1: a loss
    assert judge(1.1, 1.3, 1.0, BELOW) == CONTRADICTED
    assert judge(float("nan"), 1.0, 0.0, ABOVE) == NOT_TESTABLE
    assert judge(0.5, 2.0, 0.0, ABOVE, min_seeds=1) == NOT_TESTABLE  # one seed: no seed-level interval
    assert judge(0.5, 2.0, 0.0, ABOVE, min_seeds=2) == INCONCLUSIVE  # two seeds: shown, not decisive
    assert judge(0.5, 2.0, 0.0, ABOVE, min_seeds=4) == INCONCLUSIVE  # four seeds: still too few to decide
    assert judge(0.5, 2.0, 0.0, ABOVE, min_seeds=5) == SUPPORTED
    with pytest.raises(ValueError, match="claimed must be"):
        judge(0.0, 1.0, 0.0, "up")


def test_decide_reads_the_adjusted_p_value_the_side_and_the_seed_count():
    assert decide(0.01, ABOVE, ABOVE, min_seeds=5) == SUPPORTED
    assert decide(0.01, BELOW, ABOVE, min_seeds=8) == CONTRADICTED
    assert decide(0.05, ABOVE, ABOVE, min_seeds=8) == INCONCLUSIVE  # p must be below alpha
    assert decide(0.01, None, ABOVE, min_seeds=8) == INCONCLUSIVE  # estimate and resamples disagree
    assert decide(0.001, ABOVE, ABOVE, min_seeds=4) == INCONCLUSIVE  # fewer than 5 seeds: never decisive
    assert decide(0.001, ABOVE, ABOVE, min_seeds=1) == NOT_TESTABLE
    assert decide(float("nan"), ABOVE, ABOVE, min_seeds=8) == NOT_TESTABLE
    assert decide(0.03, ABOVE, ABOVE, min_seeds=8, alpha=0.01) == INCONCLUSIVE


def test_combine_counts_cases():
    s, c, i, n = SUPPORTED, CONTRADICTED, INCONCLUSIVE, NOT_TESTABLE
    # Every case (fraction 1): one contradiction contradicts, one open case leaves it open.
    assert combine([s, s, s]) == s and combine([s, c, s]) == c and combine([s, i, s]) == i
    assert combine([s, n]) == i and combine([n, n]) == n and combine([]) == n  # an untested case blocks "every"
    assert combine([s, s, n], 0.5) == s and combine([c, c, n], 0.5) == c and combine([s, n, n], 0.5) == i
    # At least half: 2 of 4 supported suffice; 3 of 4 contradicted leave too few to reach 2.
    assert combine([s, s, c, c], 0.5) == s
    assert combine([s, c, c, c], 0.5) == c and combine([c, c, c, i], 0.5) == c
    assert combine([s, c, c, i], 0.5) == i  # the open case could still make it 2
    assert combine([c, i], 0.5) == i and combine([c, c], 0.5) == c
    assert lean(1, 2, 0.5) == "leans toward the claim" and lean(0, 2, 0.5) == "leans against the claim"


def test_paired_cells_share_their_seed_draws():
    a = [np.full(5, v) for v in (1.0, 2.0, 3.0, 4.0)]
    ids = [("run", s) for s in range(4)]
    rs = E.Resampler({"x": (a, ids), "y": (a, ids), "z": (a, [("other", s) for s in range(4)])}, 200, seed=3)
    same = E.effect({"x": rs.stat("x"), "y": rs.stat("y")}, lambda v: v["x"] - v["y"], "x − y", 0.0, ABOVE)
    apart = E.effect({"x": rs.stat("x"), "z": rs.stat("z")}, lambda v: v["x"] - v["z"], "x − z", 0.0, ABOVE)
    assert (same.low, same.high) == (0.0, 0.0)  # the same policies drawn alike: no spurious spread
    assert apart.low < 0 < apart.high
    again = E.Resampler({"x": (a, ids)}, 200, seed=3).stat("x")
    np.testing.assert_array_equal(again.seeds, rs.stat("x").seeds)  # draws fixed by seed and the cell's seeds


def test_best_other_is_taken_per_resample():
    # X = 10 on every seed; two others each 9 or 11 on alternate seeds: either can be the best other in a
    # resample, so X minus the best other is at most 10 - 9 and often 10 - 11.
    x = [np.full(3, 10.0)] * 4
    o1 = [np.full(3, v) for v in (9.0, 11.0, 9.0, 11.0)]
    o2 = [np.full(3, v) for v in (11.0, 9.0, 11.0, 9.0)]
    rs = E.Resampler({k: (v, [(k, s) for s in range(4)]) for k, v in (("x", x), ("a", o1), ("b", o2))}, 500)
    cells = {k: rs.stat(k) for k in ("x", "a", "b")}
    gap = E.effect(cells, lambda v: v["x"] - E.best_of([v["a"], v["b"]]), "x − best other", 0.0, ABOVE)
    assert gap.estimate == pytest.approx(0.0)  # both medians are 10 on the points
    reps = cells["x"].seeds - np.maximum(cells["a"].seeds, cells["b"].seeds)
    assert (gap.low, gap.high) == E.percentile_interval(reps)
    assert gap.high <= 1.0 and gap.low <= -1.0


def test_ratio_is_undefined_below_a_positive_denominator():
    assert E.ratio(1.0, 2.0) == 0.5 and np.isnan(E.ratio(1.0, 0.0))
    np.testing.assert_array_equal(np.isnan(E.ratio(np.ones(3), np.array([1.0, -1.0, 2.0]))), [False, True, False])
    assert all(math.isnan(b) for b in E.percentile_interval(np.array([1.0, np.nan])))


def test_detectable_effect_is_z_sum_times_the_corrected_standard_error():
    reps = np.array([-1.0, 1.0] * 50)  # standard deviation (ddof=1) = sqrt(100 / 99)
    se = math.sqrt(100 / 99) * math.sqrt(4 / 3)  # with 4 seeds: x sqrt(n / (n - 1))
    expected = (norm.ppf(0.975) + norm.ppf(0.8)) * se
    assert E.detectable_effect(reps, 4) == pytest.approx(expected)
    assert math.isinf(E.detectable_effect(reps, 1)) and math.isnan(E.detectable_effect(np.array([np.nan, 1.0]), 4))


def test_ranking_orders_points_and_counts_firsts():
    points = {"a": 1.0, "b": 3.0, "c": 2.0}
    reps = {"a": np.array([0.0, 0.0, 5.0, 0.0]), "b": np.array([3.0, 3.0, 3.0, 3.0]), "c": np.array([2.0] * 4)}
    assert E.ranking(points, reps) == [("b", 1, 3.0, 0.75), ("c", 2, 2.0, 0.0), ("a", 3, 1.0, 0.25)]
    assert [r[0] for r in E.ranking(points, reps, higher_first=False)] == ["a", "c", "b"]
    assert E.ranking({}, {}) == []


def test_p10_and_draw_based_replicates():
    by_seed = [np.arange(10.0), np.arange(10.0, 20.0)]
    assert S.point_estimate(by_seed, "p10") == pytest.approx(np.quantile(np.arange(20.0), 0.1))
    draws = np.array([[0, 0], [1, 1], [0, 1]])
    np.testing.assert_allclose(S.replicates_from_draws(by_seed, "median", draws), [4.5, 14.5, 9.5])
    with pytest.raises(ValueError, match="draws pick among 3 seeds but the cell has 2"):
        S.replicates_from_draws(by_seed, "median", np.zeros((2, 3), dtype=int))
