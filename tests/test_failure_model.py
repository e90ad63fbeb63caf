"""Closed forms, validation, presets and the exact mixing time of the failure model."""

from __future__ import annotations

import math
from functools import reduce

import numpy as np
import pytest

from sensorppo.failure import PRESETS, FailureParams, get_preset, resolve_failure

PAPER = FailureParams(p_fail=0.01, p_recover=0.90, p_group_fail=0.55, p_group_recover=0.90, groups=3)


def test_paper_closed_forms() -> None:
    assert PAPER.pi_z == pytest.approx(0.9 / 0.91)
    assert PAPER.pi_y == pytest.approx(0.9 / 1.45)
    assert PAPER.pi_x == pytest.approx(0.9 / 0.91 * 0.9 / 1.45)
    assert PAPER.pi_x == pytest.approx(0.6138, abs=1e-4)
    assert PAPER.p_fail_eff == pytest.approx(0.5545)
    assert PAPER.p_recover_eff == pytest.approx(0.81)
    assert PAPER.gap_sensor == pytest.approx(0.91)
    assert PAPER.gap_group == pytest.approx(1.45)
    assert PAPER.tau_bound == pytest.approx(math.log(4) / 0.91)
    assert PAPER.p_recover_stationary == pytest.approx(PAPER.pi_x * 0.5545 / (1 - PAPER.pi_x))


def test_describe_reports_both_recovery_numbers() -> None:
    info = PAPER.describe(obs_dim=11)
    assert info["p_recover_eff"] == pytest.approx(0.81)
    assert info["pi_x"] == pytest.approx(0.614, abs=1e-3)
    assert "60%" in info["note"]
    assert info["t_mix_1/8"] == PAPER.exact_mixing_time(11)
    assert get_preset("paper") == PAPER


# ----- exact mixing time against brute force -----------------------------------------------------------


def _brute_force_tv(params: FailureParams, d: int, n_groups: int, t: int) -> float:
    """Worst-start TV of the full product chain on 2^(d+G) states, by matrix powers."""

    def kernel(pf: float, pr: float) -> np.ndarray:  # state 0 = down, 1 = up
        return np.array([[1 - pr, pr], [pf, 1 - pf]])

    def stationary(pi: float) -> np.ndarray:
        return np.array([1 - pi, pi])

    kernels = [kernel(params.p_fail, params.p_recover)] * d
    kernels += [kernel(params.p_group_fail, params.p_group_recover)] * n_groups
    full = reduce(np.kron, kernels)
    pi = reduce(np.kron, [stationary(params.pi_z)] * d + [stationary(params.pi_y)] * n_groups)
    assert np.allclose(pi @ full, pi)
    power = np.linalg.matrix_power(full, t)
    return float(0.5 * np.abs(power - pi[None, :]).sum(axis=1).max())


@pytest.mark.parametrize(
    "params",
    [
        FailureParams(0.01, 0.90, 0.55, 0.90, groups=2),  # paper rates
        FailureParams(0.2, 0.3, 0.1, 0.15, groups=2),  # slow, both gaps < 1
        FailureParams(0.7, 0.6, 0.8, 0.9, groups=2),  # gaps > 1: oscillating decay
    ],
)
def test_exact_mixing_matches_brute_force(params: FailureParams) -> None:
    d, n_groups = 3, 2
    for t in range(0, 25):
        assert params.mask_chain_tv(d, t) == pytest.approx(_brute_force_tv(params, d, n_groups, t), abs=1e-10)
    for eps in (0.25, 0.125, 0.01):
        t_mix = params.exact_mixing_time(d, eps)
        assert _brute_force_tv(params, d, n_groups, t_mix) <= eps
        if t_mix > 0:
            assert _brute_force_tv(params, d, n_groups, t_mix - 1) > eps


def test_mixing_degenerate_cases() -> None:
    none = get_preset("none")
    assert none.pi_x == 1.0
    assert none.exact_mixing_time(11) == 0
    assert none.mask_chain_tv(11, 0) == 0.0
    frozen = FailureParams(0.0, 0.0, 0.1, 0.5)
    assert frozen.pi_z == 1.0  # a sensor that cannot fail counts as up
    assert frozen.exact_mixing_time(5) == math.inf
    assert frozen.tau_bound == math.inf
    flip_flop = FailureParams(1.0, 1.0, 0.1, 0.5)  # period 2: never mixes
    assert flip_flop.exact_mixing_time(5) == math.inf
    # Sensors that never fail leave only the group layer to mix: the number of sensors is irrelevant.
    groups_only = FailureParams(0.0, 0.5, 0.2, 0.3, groups=2)
    assert groups_only.exact_mixing_time(4) == groups_only.exact_mixing_time(20) > 0


def test_mixing_time_vs_paper_bound_and_monotone_in_eps() -> None:
    for params in PRESETS.values():
        t8, t4 = params.exact_mixing_time(11, 1 / 8), params.exact_mixing_time(11, 1 / 4)
        assert t8 >= t4
    slow = get_preset("slow-recovery")
    assert slow.exact_mixing_time(11) > get_preset("paper").exact_mixing_time(11)


# ----- validation and groups ---------------------------------------------------------------------------


@pytest.mark.parametrize("field", ["p_fail", "p_recover", "p_group_fail", "p_group_recover"])
def test_probability_out_of_range_names_field(field: str) -> None:
    kwargs = {"p_fail": 0.1, "p_recover": 0.5, "p_group_fail": 0.1, "p_group_recover": 0.5}
    kwargs[field] = 1.5
    with pytest.raises(ValueError, match=rf"{field} must be in \[0, 1\], got 1.5"):
        FailureParams(**kwargs)
    kwargs[field] = float("nan")
    with pytest.raises(ValueError, match=field):
        FailureParams(**kwargs)


def test_group_validation() -> None:
    with pytest.raises(ValueError, match="groups must be >= 1"):
        FailureParams(0.1, 0.5, 0.1, 0.5, groups=0)
    with pytest.raises(ValueError, match="3 groups but the observation has 2 features"):
        FailureParams(0.1, 0.5, 0.1, 0.5, groups=3).group_index(2)
    with pytest.raises(ValueError, match="disjoint"):
        FailureParams(0.1, 0.5, 0.1, 0.5, groups=((0, 1), (1, 2)))
    with pytest.raises(ValueError, match="empty"):
        FailureParams(0.1, 0.5, 0.1, 0.5, groups=((0, 1), ()))
    explicit = FailureParams(0.1, 0.5, 0.1, 0.5, groups=((0, 2), (1,)))
    with pytest.raises(ValueError, match="partition"):
        explicit.group_index(4)  # feature 3 has no group


def test_group_index() -> None:
    contiguous = FailureParams(0.1, 0.5, 0.1, 0.5, groups=3).group_index(11)
    expected = np.concatenate([np.full(len(b), j) for j, b in enumerate(np.array_split(np.arange(11), 3))])
    np.testing.assert_array_equal(contiguous, expected)
    explicit = FailureParams(0.1, 0.5, 0.1, 0.5, groups=[[3, 0], [1, 2]])
    assert explicit.groups == ((3, 0), (1, 2))  # lists are normalised to hashable tuples
    np.testing.assert_array_equal(explicit.group_index(4), [0, 1, 1, 0])
    assert explicit.n_groups == 2


# ----- presets -----------------------------------------------------------------------------------------


def test_presets() -> None:
    assert set(PRESETS) == {"none", "paper", "fast-individual", "fast-group", "mixed", "slow-recovery"}
    for name, params in PRESETS.items():
        if name != "none":
            assert 0.55 <= params.pi_x <= 0.7, name
    fast_ind, fast_grp = get_preset("fast-individual"), get_preset("fast-group")
    assert fast_ind.p_fail > fast_ind.p_group_fail and fast_grp.p_group_fail > fast_grp.p_fail
    assert get_preset("slow-recovery").mean_outage > 10
    with pytest.raises(ValueError, match="known presets: none, paper"):
        get_preset("nope")


def test_resolve_failure_overrides() -> None:
    assert resolve_failure("paper") == PAPER
    params = resolve_failure("mixed", p_fail=0.2, groups=2)
    mixed = get_preset("mixed")
    assert (params.p_fail, params.groups) == (0.2, 2)
    assert (params.p_recover, params.p_group_fail, params.p_group_recover) == (
        mixed.p_recover, mixed.p_group_fail, mixed.p_group_recover)
    assert resolve_failure(PAPER, p_recover=0.5).p_recover == 0.5
    with pytest.raises(ValueError, match="p_group_recover must be in"):
        resolve_failure("paper", p_group_recover=2.0)
