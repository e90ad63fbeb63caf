"""Fitting the failure process to logs: the exact likelihood, EM, bootstrap intervals, checks and the
command (sensorppo failure --fit)."""

from __future__ import annotations

import itertools
import json
from functools import reduce
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import minimize

from sensorppo.failure import FailureParams, FailureSettings
from sensorppo.failure.fit import PARAMS, fit_log, fit_two_layer, prepare
from sensorppo.failure.fit.data import SensorLog, group_stats, parse_group_spec, read_log
from sensorppo.failure.fit.em import Chains, group_estep, m_step
from sensorppo.failure.fit.report import co_failure, co_failure_model, fitted_params
from sensorppo.failure.plot import simulate_masks
from sensorppo.failure.process import failure_rng

GROUPS = ((0, 1, 2), (3, 4, 5))
TRUE = FailureParams(0.05, 0.4, 0.1, 0.5, groups=GROUPS)


def _simulate(params: FailureParams, d: int, episodes: int, steps: int, seed: int) -> SensorLog:
    eps = [simulate_masks(params, d, steps, failure_rng(seed, stream=e)) > 0 for e in range(episodes)]
    return SensorLog(tuple(f"s{i}" for i in range(d)), np.concatenate(eps), np.arange(episodes + 1) * steps)


def _write_csv(path: Path, log: SensorLog) -> str:
    rows = ["episode," + ",".join(log.names)]
    for e, x in enumerate(log.episodes):
        rows += [f"{e}," + ",".join(str(int(v)) for v in r) for r in x]
    path.write_text("\n".join(rows) + "\n")
    return str(path)


def _brute_loglik(x: np.ndarray, pf, pr, gf: float, gr: float) -> float:
    """Forward algorithm over the 2^(n+1) states (y, z_1..z_n) of one group, stationary start."""
    n = x.shape[1]
    states = list(itertools.product([0, 1], repeat=n + 1))

    def kernel(f: float, r: float) -> np.ndarray:
        return np.array([[1 - r, r], [f, 1 - f]])

    full = reduce(np.kron, [kernel(gf, gr)] + [kernel(pf[i], pr[i]) for i in range(n)])
    pis = [gr / (gf + gr)] + [pr[i] / (pf[i] + pr[i]) for i in range(n)]
    alpha = reduce(np.kron, [np.array([1 - p, p]) for p in pis])

    def emit(obs: np.ndarray) -> np.ndarray:
        return np.array([all(s[0] * s[1 + i] == obs[i] for i in range(n)) for s in states], dtype=float)

    ll = 0.0
    for t in range(len(x)):
        alpha = (alpha if t == 0 else alpha @ full) * emit(x[t])
        ll += np.log(alpha.sum())
        alpha = alpha / alpha.sum()
    return ll


def _random_group_log(rng: np.random.Generator, n: int, episodes: int) -> list[np.ndarray]:
    eps = []
    for _ in range(episodes):
        x = rng.random((int(rng.integers(4, 30)), n)) < 0.6
        x[rng.random(len(x)) < 0.4] = False  # blackouts of every length, at the edges too
        eps.append(x)
    return eps


def test_likelihood_is_exact_against_the_product_chain():
    rng = np.random.default_rng(0)
    for _ in range(4):
        n = 3
        pf, pr = rng.uniform(0.05, 0.5, n), rng.uniform(0.2, 0.9, n)
        gf, gr = rng.uniform(0.1, 0.6), rng.uniform(0.2, 0.9)
        eps = _random_group_log(rng, n, 3)
        log = SensorLog(("a", "b", "c"), np.concatenate(eps), np.cumsum([0] + [len(e) for e in eps]))
        got = group_estep(group_stats(log, (0, 1, 2)), np.ones(3), Chains(pf, pr),
                          Chains(np.array([gf]), np.array([gr]))).loglik
        assert got == pytest.approx(sum(_brute_loglik(x, pf, pr, gf, gr) for x in eps), abs=1e-9)


def _grad(c: np.ndarray, f: float, r: float) -> np.ndarray:
    n11, n10, n01, n00, m1, m0 = c
    s = f + r
    return np.array([-n11 / (1 - f) + (n10 + m0) / f - (m1 + m0) / s, (n01 + m1) / r - n00 / (1 - r) - (m1 + m0) / s])


def test_expected_counts_give_the_likelihoods_gradient():
    """Fisher's identity: the E-step's expected counts are exact iff they give the likelihood's gradient."""
    rng = np.random.default_rng(1)
    n = 3
    pf, pr, gf, gr = rng.uniform(0.05, 0.5, n), rng.uniform(0.2, 0.9, n), 0.3, 0.6
    eps = _random_group_log(rng, n, 4)
    st = group_stats(SensorLog(("a", "b", "c"), np.concatenate(eps), np.cumsum([0] + [len(e) for e in eps])),
                     (0, 1, 2))
    w = np.ones(4)

    def ll(pf, pr, gf, gr):
        return group_estep(st, w, Chains(pf, pr), Chains(np.array([gf]), np.array([gr]))).loglik

    es = group_estep(st, w, Chains(pf, pr), Chains(np.array([gf]), np.array([gr])))
    h = 1e-6
    numeric = [(ll(pf, pr, gf + h, gr) - ll(pf, pr, gf - h, gr)) / (2 * h),
               (ll(pf, pr, gf, gr + h) - ll(pf, pr, gf, gr - h)) / (2 * h)]
    np.testing.assert_allclose(_grad(es.y, gf, gr), numeric, rtol=1e-5)
    for i in range(n):
        e = np.eye(n)[i] * h
        numeric = [(ll(pf + e, pr, gf, gr) - ll(pf - e, pr, gf, gr)) / (2 * h),
                   (ll(pf, pr + e, gf, gr) - ll(pf, pr - e, gf, gr)) / (2 * h)]
        np.testing.assert_allclose(_grad(es.z[i], pf[i], pr[i]), numeric, rtol=1e-5, atol=1e-6)


def test_m_step_maximises_the_expected_complete_log_likelihood():
    rng = np.random.default_rng(2)
    for _ in range(5):
        c = np.concatenate([rng.uniform(0, 60, 4), rng.uniform(0, 6, 2)])
        got = m_step(c[None])

        def neg(x: np.ndarray, c: np.ndarray = c) -> float:
            return -float(c @ Chains(x[:1], x[1:]).log_terms()[0])

        best = minimize(neg, [0.3, 0.3], bounds=[(1e-6, 1 - 1e-6)] * 2, method="L-BFGS-B",
                        options={"ftol": 1e-15, "gtol": 1e-12})
        assert neg(np.array([got.fail[0], got.recover[0]])) <= best.fun + 1e-9


def test_known_parameters_are_recovered_and_intervals_cover_them():
    truth = {"p_fail": TRUE.p_fail, "p_recover": TRUE.p_recover, "p_group_fail": TRUE.p_group_fail,
             "p_group_recover": TRUE.p_group_recover}
    covered, total = 0, 0
    for rep in range(4):
        fit = fit_log(prepare(_simulate(TRUE, 6, 30, 60, seed=rep), GROUPS, ("a", "b")), n_boot=25, seed=rep)
        for name in PARAMS:
            est, low, high = (float(getattr(e, name)[0]) for e in (fit.estimate, fit.low, fit.high))
            assert est == pytest.approx(truth[name], rel=0.3), (rep, name, est)
            assert low <= est <= high
            covered += low <= truth[name] <= high
            total += 1
        c = fit.comparison()
        assert c["loglik_two_layer"] > c["loglik_one_layer"] and c["aic_two_layer"] < c["aic_one_layer"]
    assert covered >= 0.75 * total, f"{covered} of {total} intervals cover the truth"


def test_per_sensor_rates_are_recovered():
    truth = FailureParams(0.05, 0.4, 0.1, 0.5, groups=GROUPS, sensor_rates=((0, 0.15, 0.3),),
                          group_rates=((1, 0.02, 0.2),))
    problem = prepare(_simulate(truth, 6, 40, 100, seed=9), GROUPS, ("a", "b"))
    est = fit_two_layer(problem, per_sensor=True)
    pf, pr = truth.sensor_arrays(6)
    gf, gr = truth.group_arrays()
    np.testing.assert_allclose(est.p_fail, pf, rtol=0.35)
    np.testing.assert_allclose(est.p_recover, pr, rtol=0.25)
    np.testing.assert_allclose(est.p_group_fail, gf, rtol=0.35)
    np.testing.assert_allclose(est.p_group_recover, gr, rtol=0.35)


def test_one_layer_is_preferred_when_groups_never_fail():
    independent = FailureParams(0.1, 0.4, 0.0, 1.0, groups=GROUPS)
    problem = prepare(_simulate(independent, 6, 30, 100, seed=4), GROUPS, ("a", "b"))
    fit = fit_log(problem, n_boot=5)
    c = fit.comparison()
    assert c["bic_one_layer"] < c["bic_two_layer"]  # the group layer buys (almost) nothing
    assert fit.estimate.p_group_fail[0] < 0.01


def test_a_sensor_that_never_fails_gets_a_message_not_a_nan():
    log = _simulate(TRUE, 6, 30, 60, seed=5)
    masks = log.masks.copy()
    masks[:, 6 - 1] = True  # s5 never down: its group b never blacks out
    log = SensorLog(log.names, masks, log.starts)
    fit = fit_log(prepare(log, GROUPS, ("a", "b")), per_sensor=True, n_boot=5)
    assert any("'s5' is never down" in n for n in fit.notes)
    assert any("group 'b' is never down" in n for n in fit.notes)
    assert fit.estimate.p_fail[5] == 0.0 and fit.estimate.p_recover[5] == 1.0
    assert fit.estimate.p_group_fail[1] == 0.0
    for e in (fit.estimate, fit.low, fit.high):
        assert all(np.isfinite(getattr(e, name)).all() for name in PARAMS)
    # Shared rates: the sensor is just data.
    shared = fit_log(prepare(log, GROUPS, ("a", "b")), n_boot=5)
    assert np.isfinite(shared.estimate.p_fail).all() and not shared.notes


def test_too_few_events_are_refused_with_a_clear_message():
    quiet = FailureParams(0.002, 0.5, 0.002, 0.5, groups=GROUPS)
    with pytest.raises(ValueError, match="too few events to fit: .* sensor outages"):
        fit_log(prepare(_simulate(quiet, 6, 3, 40, seed=1), GROUPS, ("a", "b")), n_boot=5)
    independent = FailureParams(0.1, 0.6, 0.0, 1.0, groups=((0, 1, 2, 3, 4, 5),))
    with pytest.raises(ValueError, match="too few events to fit the group layer"):
        fit_log(prepare(_simulate(independent, 6, 5, 60, seed=2), ((0, 1, 2, 3, 4, 5),), ("all",)), n_boot=5)
    with pytest.raises(ValueError, match="one episode"):
        fit_log(prepare(_simulate(TRUE, 6, 1, 600, seed=3), GROUPS, ("a", "b")), n_boot=5)


def test_reading_logs_and_group_specs(tmp_path):
    path = tmp_path / "log.csv"
    path.write_text("a,b,episode\n1,1,0\n1,0,0\n0,1,1\n")
    log = read_log(path)
    assert log.names == ("a", "b") and log.starts.tolist() == [0, 2, 3]
    path.write_text("a,b\n1,1\n1,2\n")
    with pytest.raises(ValueError, match=r"line 3, column 'b': '2' is not 0 or 1"):
        read_log(path)
    path.write_text("a,episode\n1,0\n1,1\n1,0\n")
    with pytest.raises(ValueError, match="episode '0' appears again at line 4"):
        read_log(path)
    names = ("ax", "ay", "v1", "v2", "cam")
    assert parse_group_spec("imu=ax,ay;2,3", names) == (((0, 1), (2, 3)), ("imu", "group1"))
    with pytest.raises(ValueError, match="unknown sensor 'gz'"):
        parse_group_spec("ax,gz", names)
    with pytest.raises(ValueError, match="is in group 0 and group 1"):
        parse_group_spec("ax,ay;ay,v1", names)
    with pytest.raises(ValueError, match="has one sensor"):
        parse_group_spec("ax,ay;cam", names)


def test_co_failure_closed_form_matches_a_long_simulation():
    params = FailureParams(0.05, 0.4, 0.1, 0.5, groups=GROUPS, sensor_rates=((2, 0.2, 0.3),))
    masks = simulate_masks(params, 6, 80_000, failure_rng(3)) > 0
    np.testing.assert_allclose(co_failure(masks), co_failure_model(params, 6), atol=0.01)


def test_failure_fit_command_writes_a_condition_file_that_trains(tmp_path, capsys):
    from sensorppo.cli import main
    from sensorppo.config import TrainConfig
    from sensorppo.train import check_config

    hopper = FailureParams(0.03, 0.4, 0.08, 0.4, groups=((0, 2, 4, 6, 8), (1, 3, 5, 7, 9, 10)))
    csv = _write_csv(tmp_path / "log.csv", _simulate(hopper, 11, 20, 80, seed=6))
    out, png = tmp_path / "fit.toml", tmp_path / "fit.png"
    assert main(["failure", "--fit", csv, "--groups", "odd=s1,s3,s5,s7,s9,s10;even=0,2,4,6,8", "--out", str(out),
                 "--plot", str(png), "--json", "--bootstrap", "10"]) == 0
    info = json.loads(capsys.readouterr().out)
    for name in PARAMS:
        assert set(info[name]) == {"estimate", "low", "high"}
        assert info[name]["low"] <= info[name]["estimate"] <= info[name]["high"]
    assert info["comparison"]["loglik_two_layer"] > info["comparison"]["loglik_one_layer"]
    assert png.stat().st_size > 10_000 and Path(info["figure"]) == png.resolve()
    settings = FailureSettings(preset=str(out))
    params = settings.resolve()
    assert params.names == tuple(f"s{i}" for i in range(11)) and params.group_names == ("odd", "even")
    assert params.p_fail == info["p_fail"]["estimate"]
    cfg = TrainConfig(env="Hopper-v4", failure=str(out), total_steps=256, num_steps=128, progress=False,
                      tensorboard=False, run_dir=str(tmp_path / "run"))
    resolved, obs_dim = check_config(cfg)
    assert obs_dim == 11 and resolved == params
    from sensorppo.failure.fit.cli import FitArgs, main_fit

    with pytest.raises(ValueError, match="exists; give --force"):
        main_fit(FitArgs(fit=csv, groups="s0,s1", out=str(out)))


def test_fitted_params_equal_the_written_file(tmp_path):
    from sensorppo.failure.condition_file import read_condition_file
    from sensorppo.failure.fit.report import condition_text

    seven = FailureParams(0.05, 0.4, 0.1, 0.5, groups=(*GROUPS, (6,)), group_rates=((2, 0.0, 1.0),))
    fit = fit_log(prepare(_simulate(seven, 7, 20, 80, seed=8), GROUPS, ("a", "b")), per_sensor=True, n_boot=3)
    path = tmp_path / "fit.toml"
    path.write_text(condition_text(fit, header="a header\nover two lines"))
    params = read_condition_file(path).params()
    assert params == fitted_params(fit)
    np.testing.assert_array_equal(params.sensor_arrays(7)[0], fit.estimate.p_fail)
    assert params.group_names == ("a", "b", "ungrouped")  # sensor 6: no group layer
