"""The fitter's rules beyond the likelihood: model choice by BIC, optional groups, time columns, progress,
bounded memory and counts, logs without information, a byte-order mark, flags named in errors, and the
subpackage's old import paths."""

from __future__ import annotations

import importlib
import io
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from sensorppo.failure import FailureParams
from sensorppo.failure.fit import data as fit_data
from sensorppo.failure.fit import driver
from sensorppo.failure.fit.cli import FitArgs, Progress, main_fit, run_fit
from sensorppo.failure.fit.data import SensorLog, group_stats, read_log
from sensorppo.failure.fit.driver import prepare
from sensorppo.failure.fit.em import Chains, group_estep, horizon
from sensorppo.failure.plot import simulate_masks
from sensorppo.failure.process import failure_rng

GROUPS = ((0, 1, 2), (3, 4, 5))
SPEC = "a=s0,s1,s2;b=s3,s4,s5"


def _csv(path: Path, params: FailureParams, episodes: int, steps: int, seed: int, time_col: str | None = None) -> str:
    head = ["episode"] + ([time_col] if time_col else []) + [f"s{i}" for i in range(6)]
    rows = [",".join(head)]
    for e in range(episodes):
        for k, r in enumerate(simulate_masks(params, 6, steps, failure_rng(seed, stream=e))):
            rows.append(",".join([str(e)] + ([f"{0.01 * k:.2f}"] if time_col else []) + [str(int(v)) for v in r]))
    path.write_text("\n".join(rows) + "\n")
    return str(path)


MIXED = FailureParams(0.02, 0.4, 0.05, 0.5, groups=GROUPS, sensor_rates=((0, 0.15, 0.3), (4, 0.15, 0.3)),
                      group_rates=((1, 0.02, 0.15),))
SHARED = FailureParams(0.03, 0.4, 0.08, 0.4, groups=GROUPS)
INDEPENDENT = FailureParams(0.06, 0.4, 0.0, 1.0, groups=GROUPS)


@pytest.mark.parametrize(("truth", "expected"), [(MIXED, "two-layer, per-sensor rates"),
                                                 (SHARED, "two-layer, shared rates"),
                                                 (INDEPENDENT, "one-layer, shared rates")])
def test_bic_recommends_the_model_that_made_the_log(tmp_path, truth, expected):
    csv = _csv(tmp_path / "log.csv", truth, 30, 120, seed=11)
    fit = run_fit(FitArgs(fit=csv, groups=SPEC, bootstrap=2), Progress(False))
    assert fit.recommended == expected and fit.name == expected
    assert {m.name for m in fit.models} == {f"{a}-layer, {b} rates" for a in ("one", "two")
                                            for b in ("shared", "per-sensor")}
    best = min(m.bic for m in fit.models if m.refused is None)
    assert next(m for m in fit.models if m.name == expected).bic == best
    assert "below the next" in fit.recommendation


def test_asked_rates_are_fitted_and_the_recommendation_still_printed(tmp_path, capsys):
    csv = _csv(tmp_path / "log.csv", MIXED, 30, 120, seed=11)
    assert main_fit(FitArgs(fit=csv, groups=SPEC, bootstrap=2, rates="shared")) == 0
    out = capsys.readouterr().out
    assert "models compared by BIC" in out and "<- recommended" in out
    assert "fitted with intervals: two-layer, shared rates (as asked by --rates" in out
    assert "note: BIC recommends two-layer, per-sensor rates" in out


def test_groups_are_optional_a_one_layer_fit(tmp_path):
    csv = _csv(tmp_path / "log.csv", SHARED, 20, 100, seed=3)
    out = tmp_path / "fit.toml"
    assert main_fit(FitArgs(fit=csv, out=str(out), bootstrap=2)) == 0
    from sensorppo.failure.condition_file import read_condition_file

    params = read_condition_file(out).params()
    assert "[[groups]]" not in out.read_text() and params.dim == 6
    fit = run_fit(FitArgs(fit=csv, bootstrap=2), Progress(False))
    assert fit.name.startswith("one-layer") and {m.two_layer for m in fit.models} == {False}


def test_a_time_column_is_never_a_sensor(tmp_path):
    for name in ("t", "time", "Time"):
        csv = _csv(tmp_path / f"{name}.csv", SHARED, 3, 30, seed=1, time_col=name)
        log = read_log(csv)
        assert log.names == tuple(f"s{i}" for i in range(6)) and log.time_column == name
    csv = _csv(tmp_path / "stamp.csv", SHARED, 3, 30, seed=1, time_col="stamp")
    with pytest.raises(ValueError, match="column 'stamp': '0.00' is not 0 or 1"):
        read_log(csv)  # not a time column unless named
    assert read_log(csv, time_column="stamp").names == tuple(f"s{i}" for i in range(6))
    with pytest.raises(ValueError, match=r"--time-column: .* has no column 'clock'"):
        read_log(csv, time_column="clock")
    bad = tmp_path / "back.csv"
    bad.write_text("t,a,b\n0.0,1,1\n0.1,1,0\n0.1,0,1\n")
    with pytest.raises(ValueError, match=r"line 4, column 't' \(time\): 0.1 does not increase"):
        read_log(bad)
    bad.write_text("t,a,b\n0.0,1,1\nsoon,1,0\n")
    with pytest.raises(ValueError, match=r"line 3, column 't' \(time\): 'soon' is not a finite number"):
        read_log(bad)


def test_progress_on_a_terminal_only_and_not_with_quiet(tmp_path, capsys, monkeypatch):
    stream = io.StringIO()
    p = Progress(True, stream)
    p.stage("two-layer, shared rates")
    p.resample(1, 4)
    p.resample(4, 4)
    p.close()
    assert "bootstrap 4/4 resamples, about 0 s left" in stream.getvalue() and stream.getvalue().endswith("\n")
    csv = _csv(tmp_path / "log.csv", SHARED, 20, 100, seed=3)
    main_fit(FitArgs(fit=csv, groups=SPEC, bootstrap=3))
    assert capsys.readouterr().err == ""  # not a terminal
    monkeypatch.setattr("sys.stderr.isatty", lambda: True, raising=False)
    main_fit(FitArgs(fit=csv, groups=SPEC, bootstrap=3))
    assert "bootstrap 3/3 resamples" in capsys.readouterr().err
    main_fit(FitArgs(fit=csv, groups=SPEC, bootstrap=3, quiet=True))
    assert capsys.readouterr().err == ""


def test_a_log_without_information_is_refused_at_once(tmp_path):
    for name, cell in (("down", "0"), ("up", "1")):
        path = tmp_path / f"{name}.csv"
        path.write_text("episode,a,b,c\n" + "".join(f"{t // 500},{cell},{cell},{cell}\n" for t in range(30_000)))
        t0 = time.perf_counter()
        with pytest.raises(ValueError, match=f"nothing to fit: every sensor is {name} on every row"):
            main_fit(FitArgs(fit=str(path), groups="a,b,c"))
        assert time.perf_counter() - t0 < 10
    path = tmp_path / "constant.csv"
    path.write_text("episode,a,b\n0,1,0\n0,1,0\n1,0,1\n")
    with pytest.raises(ValueError, match="no sensor changes state within an episode"):
        prepare(read_log(path))


def _blackout_log(length: int, n: int = 4, seed: int = 0) -> SensorLog:
    x = np.random.default_rng(seed).random((length + 400, n)) < 0.8
    x[200:200 + length] = False
    return SensorLog(tuple(f"s{i}" for i in range(n)), x, np.array([0, len(x)]))


def test_a_long_blackout_is_fitted_in_memory_linear_in_its_length():
    """A blackout of L steps: O(L n) memory (the [L, L] table of pin pairs needed L^2 floats)."""
    length = 3000  # the [L, L] table alone: 72 MB
    st = group_stats(_blackout_log(length), (0, 1, 2, 3))
    z, y = Chains(np.full(4, 0.05), np.full(4, 0.4)), Chains(np.array([0.1]), np.array([0.5]))
    tracemalloc.start()
    es = group_estep(st, np.ones(1), z, y)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert np.isfinite(es.loglik) and peak < 8e6, f"peak {peak / 1e6:.1f} MB"


def test_gaps_past_the_horizon_are_summed_exactly():
    rng = np.random.default_rng(3)
    eps = []
    for _ in range(5):
        x = rng.random((400, 4)) < 0.7
        s = int(rng.integers(0, 150))
        x[s:s + int(rng.integers(60, 250))] = False
        eps.append(x)
    eps[0][:120] = False  # a blackout at the start and one at the end
    eps[1][-130:] = False
    st = group_stats(SensorLog(tuple("abcd"), np.concatenate(eps), np.arange(6) * 400), (0, 1, 2, 3))
    z, y = Chains(rng.uniform(0.05, 0.4, 4), rng.uniform(0.2, 0.7, 4)), Chains(np.array([0.2]), np.array([0.5]))
    assert horizon(z) < 60 < st.runs.length.max()
    w = np.array([1.0, 2.0, 0.0, 1.0, 3.0])
    fast, exact = group_estep(st, w, z, y), group_estep(st, w, z, y, max_gap=10**9)
    assert fast.loglik == pytest.approx(exact.loglik, abs=1e-9)
    np.testing.assert_allclose(fast.y, exact.y, atol=1e-9)
    np.testing.assert_allclose(fast.z, exact.z, atol=1e-9)


def test_episode_weights_weigh_every_count():
    """Weight 2 on an episode is that episode twice (the bootstrap's resamples rely on it)."""
    rng = np.random.default_rng(5)
    eps = [rng.random((40, 3)) < 0.55 for _ in range(3)]
    for x in eps:
        x[10:16] = False
    log = SensorLog(tuple("abc"), np.concatenate(eps), np.arange(4) * 40)
    twice = SensorLog(tuple("abc"), np.concatenate([eps[0], eps[0], eps[2]]), np.arange(4) * 40)
    z, y = Chains(np.full(3, 0.2), np.full(3, 0.5)), Chains(np.array([0.2]), np.array([0.5]))
    a = group_estep(group_stats(log, (0, 1, 2)), np.array([2.0, 0.0, 1.0]), z, y)
    b = group_estep(group_stats(twice, (0, 1, 2)), np.ones(3), z, y)
    assert a.loglik == pytest.approx(b.loglik)
    np.testing.assert_allclose(a.y, b.y, atol=1e-9)
    np.testing.assert_allclose(a.z, b.z, atol=1e-9)


def test_a_blackout_past_the_bound_is_refused_naming_its_length(monkeypatch):
    monkeypatch.setattr(driver, "MAX_BLACKOUT", 100)
    with pytest.raises(ValueError, match=r"group 'g' is down as a whole for 150 steps from line 202; the fitter "
                                         r"takes blackouts of at most 100 steps"):
        prepare(_blackout_log(150), ((0, 1, 2, 3),), ("g",))


def test_counts_a_file_sets_are_bounded_before_allocation(tmp_path, monkeypatch):
    path = tmp_path / "log.csv"
    path.write_text("a,b,c\n" + "1,0,1\n0,1,1\n" * 50)
    monkeypatch.setattr(fit_data, "MAX_SENSORS", 2)
    with pytest.raises(ValueError, match="3 sensor columns; the fitter takes at most 2"):
        read_log(path)
    monkeypatch.setattr(fit_data, "MAX_SENSORS", 1024)
    monkeypatch.setattr(fit_data, "MAX_ROWS", 60)
    with pytest.raises(ValueError, match="more than 60 rows"):
        read_log(path)
    monkeypatch.setattr(fit_data, "MAX_ROWS", 10**6)
    monkeypatch.setattr(fit_data, "MAX_CELLS", 150)
    with pytest.raises(ValueError, match=r"more than 50 rows; .* 150 cells"):
        read_log(path)
    monkeypatch.setattr(fit_data, "MAX_CELLS", 10**6)
    monkeypatch.setattr(fit_data, "MAX_EPISODE_CELLS", 20)
    with pytest.raises(ValueError, match=r"10 episodes of 3 sensors; .* at most 20"):
        read_log(path, blocks=10)


def test_a_byte_order_mark_is_not_part_of_the_first_name(tmp_path):
    path = tmp_path / "bom.csv"
    path.write_bytes("\ufeffepisode,a,b\n0,1,0\n0,0,1\n".encode())
    log = read_log(path)
    assert log.names == ("a", "b") and log.starts.tolist() == [0, 2]
    path.write_bytes(b"a,b\n1,0\n\xff\xfe,1\n")
    with pytest.raises(ValueError, match=r"bom.csv: not UTF-8 text .*save the log as UTF-8"):
        read_log(path)


@pytest.mark.parametrize(("flags", "message"), [(["--seed", "-1"], "--seed must be in 0.."),
                                                (["--bootstrap", "1"], "--bootstrap must be in 2.."),
                                                (["--level", "1.5"], r"--level must be in \(0, 1\)"),
                                                (["--blocks", "0"], "--blocks must be >= 1"),
                                                (["--blocks", "999"], r"--blocks must be in 1..4"),
                                                (["--per-sensor", "--rates", "shared"], "contradict")])
def test_bad_numbers_name_their_flag(tmp_path, capsys, flags, message):
    from sensorppo.cli import main

    path = tmp_path / "log.csv"
    path.write_text("a,b\n1,0\n0,1\n1,1\n0,0\n")
    code = main(["failure", "--fit", str(path), *flags])
    err = capsys.readouterr().err
    assert code != 0 and len(err.strip().splitlines()) == 1, err
    assert pytest.importorskip("re").search(message, err), err


def test_the_fit_modules_stay_small_and_the_package_re_exports_the_driver():
    # The former module names (sensorppo.failure.fit_em, ...) are checked with every move in
    # tests/test_moved_modules.py.
    fit = importlib.import_module("sensorppo.failure.fit")
    assert all(getattr(fit, name) is getattr(driver, name) for name in fit.__all__)
    folder = Path(fit.__file__).parent
    for path in folder.glob("*.py"):
        assert len(path.read_text().splitlines()) <= 450, path
