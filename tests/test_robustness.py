"""Robustness evaluation: the availability sweep, the fault-mode matrix, +unannounced, traces and videos,
and the report's curves, AUC table, matrix heatmap and trace figures."""

from __future__ import annotations

import json
import math
import shutil

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest

from sensorppo import cli
from sensorppo.analysis import report, robustness, traces
from sensorppo.analysis import stats as S
from sensorppo.analysis.conditions import (
    check_levels,
    matrix_cell,
    matrix_conditions,
    named_condition,
    sweep_base,
    sweep_conditions,
    sweep_of,
)
from sensorppo.analysis.evaluate import evaluate_run, make_eval_pipeline
from sensorppo.checkpoint import load_run
from sensorppo.config import TrainConfig
from sensorppo.failure import FailureSettings, get_preset
from sensorppo.train import train

LEVELS = (1.0, 0.9, 0.8, 0.7, 0.6, 0.5)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("robust")
    return train(TrainConfig(env="Hopper-v4", encoder="mlp", failure="paper", seed=1, num_seeds=2,
                             total_steps=512, num_steps=256, num_minibatches=4, update_epochs=1,
                             run_dir=str(tmp / "run"), progress=False, tensorboard=False))


def _closed_form_pi_x(p) -> float:
    # pi_x = pi_z * pi_y, written out here rather than read from FailureParams.
    return p.p_recover / (p.p_fail + p.p_recover) * p.p_group_recover / (p.p_group_fail + p.p_group_recover)


# ------------------------------------------------------------------------------------------------ sweep


@pytest.mark.parametrize("preset", ["paper", "mixed", "fast-group", "slow-recovery", "iid-dropout", "flicker"])
def test_rescaled_chains_reach_the_asked_availability(preset):
    base = get_preset(preset)
    for cond in sweep_conditions(FailureSettings(preset=preset), LEVELS):
        p = cond.params
        assert abs(_closed_form_pi_x(p) - cond.availability) < 1e-9, cond.label
        assert cond.label == f"{preset}@{cond.availability!r}" and sweep_of(cond.label) == preset
        # Only the failure probabilities move, and together (one scale for both).
        assert (p.p_recover, p.p_group_recover, p.groups) == (base.p_recover, base.p_group_recover, base.groups)
        scales = [new / old for new, old in ((p.p_fail, base.p_fail), (p.p_group_fail, base.p_group_fail)) if old > 0]
        assert max(scales) - min(scales) < 1e-12


def test_a_run_trained_without_failures_is_swept_with_the_paper_chains():
    trained = FailureSettings(preset="none", fault="hold")
    assert sweep_base(trained) == FailureSettings(preset="paper", fault="hold")
    labels = [c.label for c in sweep_conditions(trained, [1.0, 0.5])]
    assert labels == ["paper+hold@1.0", "paper+hold@0.5"]


@pytest.mark.parametrize(("levels", "message"), [
    ([0.0], "availability level 0.0 is not in (0, 1]"),
    ([1.5], "availability level 1.5 is not in (0, 1]"),
    ([-0.2], "is not in (0, 1]"),
    ([math.nan], "availability level nan is not in (0, 1]"),
    (["often"], "availability level 'often' is not a number"),
    ([0.8, 0.8], "availability level 0.8 is given twice"),
])
def test_levels_are_validated(levels, message):
    with pytest.raises(ValueError) as err:
        check_levels(levels)
    assert message in str(err.value)


def test_unreachable_and_unscalable_chains_are_errors():
    with pytest.raises(ValueError, match="availability 0.1 for the chains of 'paper'.*out of reach"):
        sweep_conditions(FailureSettings(preset="paper"), [0.1])
    with pytest.raises(ValueError, match="never fails"):
        sweep_conditions(FailureSettings(preset="velocity-only", env="Hopper-v4"), [0.9])


@pytest.fixture
def fresh_run(run_dir, tmp_path):
    """A copy of the trained run without an eval.csv: what a test finds there is its own."""
    copy = shutil.copytree(run_dir, tmp_path / "run", ignore=shutil.ignore_patterns("eval.csv", "traces"))
    return copy


def test_sweep_rows_land_in_eval_csv(fresh_run):
    run_dir = fresh_run
    table = evaluate_run(run_dir, sweep_availability=[1.0, 0.7], episodes=2)
    assert set(table["eval_failure"]) == {"paper@1.0", "paper@0.7"}  # a sweep alone: no default conditions
    stored = pd.read_csv(run_dir / "eval.csv")
    assert dict(stored.groupby("eval_failure")["availability"].first()) == {"paper@0.7": 0.7, "paper@1.0": 1.0}
    run = load_run(run_dir)
    (cond,) = sweep_conditions(run.config.failure_settings, [0.7])
    assert make_eval_pipeline(run, cond, 1_000_000).failure.pi_x == pytest.approx(0.7, abs=1e-9)
    # Named conditions keep an empty availability, and the sweep rows stay.
    evaluate_run(run_dir, ["none"], episodes=2)
    stored = pd.read_csv(run_dir / "eval.csv")
    assert stored.loc[stored["eval_failure"] == "none", "availability"].isna().all()
    # Availability 1: no sensor ever fails, so every episode is that of full observability.
    key = ["seed", "episode"]
    full = stored[stored["eval_failure"] == "none"].sort_values(key)["return"].to_numpy()
    top = stored[stored["eval_failure"] == "paper@1.0"].sort_values(key)["return"].to_numpy()
    np.testing.assert_array_equal(full, top)


# ----------------------------------------------------------------------------------------------- AUC


def test_auc_is_the_normalized_trapezoid():
    assert S.area_under_curve([1.0, 0.5], [15.0, 5.0]) == pytest.approx(10.0)
    assert S.area_under_curve([0.5, 1.0, 0.75], [7.0, 7.0, 7.0]) == pytest.approx(7.0)  # flat: its height
    # Unsorted levels: 0.5 -> 0, 0.75 -> 10, 1.0 -> 10: (5 * 0.25 + 10 * 0.25) / 0.5 = 7.5.
    assert S.area_under_curve([1.0, 0.5, 0.75], [10.0, 0.0, 10.0]) == pytest.approx(7.5)
    with pytest.raises(ValueError, match="at least 2 levels"):
        S.area_under_curve([1.0], [3.0])
    with pytest.raises(ValueError, match="distinct"):
        S.area_under_curve([1.0, 1.0], [3.0, 4.0])


def test_auc_interval_resamples_whole_curves_of_seeds():
    # Seed A: 10 at 1.0, 0 at 0.5; seed B: 20 and 10. Medians 15 and 5 -> AUC 10. Drawing AA gives 5, BB 15.
    est = S.auc_stratified_ci([1.0, 0.5], [[[10.0] * 3, [20.0] * 3], [[0.0] * 3, [10.0] * 3]], n_resamples=4000)
    assert est.estimate == pytest.approx(10.0) and (est.low, est.high) == (5.0, 15.0)
    assert "paired across levels" in est.method and est.n_seeds == 2
    # Curves that cross: every seed pair has AUC 10, so a paired resample never moves; drawing the seeds of
    # each level independently would pair A's 20 with B's 20 and widen it.
    est = S.auc_stratified_ci([1.0, 0.5], [[[20.0] * 3, [0.0] * 3], [[0.0] * 3, [20.0] * 3]], n_resamples=2000)
    assert (est.estimate, est.low, est.high) == (10.0, 10.0, 10.0)
    with pytest.raises(ValueError, match="same seeds"):
        S.auc_stratified_ci([1.0, 0.5], [[[1.0], [2.0]], [[1.0]]], n_resamples=10)


# --------------------------------------------------------------------------------------- fault matrix


def test_matrix_conditions_follow_the_mask_the_policy_was_trained_with():
    shown = matrix_conditions(FailureSettings(preset="mixed"))
    assert shown == ["mixed", "mixed+hold", "mixed+noise", "mixed+drift", "mixed+sample", "mixed+unannounced",
                     "mixed+hold+unannounced", "mixed+noise+unannounced", "mixed+drift+unannounced",
                     "mixed+sample+unannounced"]
    assert matrix_conditions(FailureSettings(preset="paper", mask_visible=False)) == [
        "paper+hidden", "paper+hold+hidden", "paper+noise+hidden", "paper+drift+hidden", "paper+sample+hidden"]
    assert matrix_conditions(FailureSettings(preset="none"))[0] == "paper"  # nothing fails under none
    assert matrix_cell("paper+hold+unannounced") == ("paper", "hold", "unannounced")
    assert matrix_cell("paper", train_failure="paper+hidden") == ("paper", "zero", "hidden")
    assert matrix_cell("paper@0.8") is None and matrix_cell("paper+often") is None


def test_unannounced_is_evaluation_only_and_needs_the_mask_bits():
    with pytest.raises(ValueError, match="evaluation-side modifier"):
        TrainConfig(failure="paper+unannounced")
    with pytest.raises(ValueError, match="trained with the mask hidden"):
        named_condition(FailureSettings(preset="paper+hidden"), "paper+unannounced")
    with pytest.raises(ValueError, match="repeats a modifier"):
        named_condition(FailureSettings(), "paper+unannounced+unannounced")
    assert named_condition(FailureSettings(), "paper+hold+unannounced").unannounced


def test_unannounced_feeds_ones_and_leaves_the_features_failing(run_dir):
    run = load_run(run_dir)
    told, untold = make_eval_pipeline(run, "paper", 5), make_eval_pipeline(run, "paper+unannounced", 5)
    d = told.obs_dim
    a, b = told.reset(), untold.reset()
    zeros = np.zeros((told.k, told.act_dim))
    for _ in range(30):
        np.testing.assert_array_equal(a[:, :d], b[:, :d])  # the same failed (zeroed) features
        np.testing.assert_array_equal(a[:, d:], told.last_mask)
        assert (b[:, d:] == 1.0).all()  # ... but the policy is told every sensor is up
        a, b = told.step(zeros).obs, untold.step(zeros).obs
    assert (told.last_mask == 0).any()  # there were failures to hide
    told.close()
    untold.close()


def test_fault_matrix_rows_land_in_eval_csv(fresh_run):
    table = evaluate_run(fresh_run, fault_matrix=True, episodes=1)
    assert list(dict.fromkeys(table["eval_failure"])) == matrix_conditions(FailureSettings(preset="paper"))
    assert table["availability"].isna().all()


# ------------------------------------------------------------------------------------------ traces


def test_trace_holds_the_first_episode_of_the_first_seed(run_dir):
    evaluate_run(run_dir, ["paper+hold", "paper+unannounced"], episodes=2, trace=True)
    stored = pd.read_csv(run_dir / "eval.csv")
    for cond in ("paper+hold", "paper+unannounced"):
        t = traces.load_trace(traces.trace_path(run_dir, cond))
        row = stored[(stored["eval_failure"] == cond) & (stored["seed"] == 1) & (stored["episode"] == 0)].iloc[0]
        T, d = int(row["length"]), t["mask"].shape[1]
        assert (t["condition"], t["seed"], t["length"]) == (cond, 1, T)
        assert [t[k].shape[0] for k in ("mask", "raw", "features", "seen", "actions", "rewards")] == [T] * 6
        assert t["rewards"].sum() == pytest.approx(row["return"], rel=1e-12)
        up = t["mask"] > 0
        np.testing.assert_array_equal(t["seen"][:, :d][up], t["features"][up])  # healthy features pass
        assert (~up).any()
        if cond == "paper+unannounced":
            assert t["unannounced"] and (t["seen"][:, d:] == 1.0).all()
        else:
            np.testing.assert_array_equal(t["seen"][:, d:], t["mask"])
    env = gym.make("Hopper-v4")
    first, _ = env.reset(seed=1_000_000 + 1)  # the first episode's env seed: eval_seed + training seed
    np.testing.assert_array_equal(t["raw"][0], first)


def _no_display(monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("DISPLAY", raising=False)
    traces.render_unavailable.cache_clear()


def test_video_is_skipped_with_the_reason_where_mujoco_cannot_render(run_dir, monkeypatch, capsys):
    _no_display(monkeypatch)
    reason = traces.render_unavailable("Hopper-v4")
    assert reason is not None and "MUJOCO_GL=egl" in reason
    with pytest.warns(RuntimeWarning, match="video skipped: MuJoCo cannot render offscreen"):
        evaluate_run(run_dir, ["flicker"], episodes=1, video=True)
    folder = run_dir / traces.TRACE_DIR
    assert (folder / "flicker.npz").exists()  # the trace is still written
    assert not list(folder.glob("flicker.gif")) and not list(folder.glob("flicker.mp4"))
    assert cli.main(["evaluate", str(run_dir), "--failure", "flicker", "--episodes", "1", "--video"]) == 0
    assert "video skipped: MuJoCo cannot render offscreen" in capsys.readouterr().err
    # A backend that is named but fails is a reason too, not a crash.
    monkeypatch.setenv("MUJOCO_GL", "egl")
    traces.render_unavailable.cache_clear()

    def broken(*_args, **_kwargs):
        raise RuntimeError("no EGL device")

    monkeypatch.setattr(traces, "_render_env", broken)
    assert "could not render Hopper-v4 with MUJOCO_GL=egl: RuntimeError: no EGL device" in traces.render_unavailable()
    traces.render_unavailable.cache_clear()


def test_a_non_mujoco_env_is_not_refused_for_mujoco_reasons(monkeypatch):
    # CartPole renders with pygame, not MuJoCo: no display and no MUJOCO_GL must not stop it, and where it
    # cannot render the reason is its own (pygame missing), not MuJoCo's.
    _no_display(monkeypatch)
    assert traces.is_mujoco_env("Hopper-v4") and not traces.is_mujoco_env("CartPole-v1")
    reason = traces.render_unavailable("CartPole-v1")
    try:
        import pygame  # noqa: F401
    except ImportError:
        assert reason is not None and "pygame" in reason and "MUJOCO_GL" not in reason, reason
    else:
        assert reason is None, reason
    traces.render_unavailable.cache_clear()


class _BlankRenderer(gym.Wrapper):
    """Hopper that 'renders' grey frames: the video path without an OpenGL context."""

    def render(self):
        return np.full((64, 96, 3), 128, dtype=np.uint8)


def test_video_replays_the_trace_and_lists_the_failed_sensors(run_dir, monkeypatch, tmp_path):
    evaluate_run(run_dir, ["paper"], episodes=1, trace=True)
    trace = traces.load_trace(traces.trace_path(run_dir, "paper"))
    monkeypatch.setattr(traces, "_render_env", lambda env_id, size=320: _BlankRenderer(gym.make(env_id)))
    path = traces.write_video(trace, tmp_path / "paper.gif", eval_env_seed=1_000_001)
    import imageio.v3 as iio

    frames = iio.imread(path, index=None)
    assert frames.shape[0] == trace["length"] and frames.shape[1:] == (64, 96, 3)
    assert (frames[0, :8] != 128).any()  # the caption band is drawn
    assert traces.failed_caption(np.array([1, 0, 1, 0]), 3, "paper") == "paper  t=3  failed: 1 3 (2/4)"
    with pytest.raises(RuntimeError, match="left the recorded trajectory at step 0"):
        traces.write_video(trace, tmp_path / "other.gif", eval_env_seed=7)  # another episode


# ------------------------------------------------------------------------------------------ report


def _write_run(run_dir, encoder, failure, rows, seeds=(1, 2)):
    run_dir.mkdir(parents=True)
    cfg = TrainConfig(env="Hopper-v4", encoder=encoder, failure=failure, seed=seeds[0], num_seeds=len(seeds),
                      total_steps=128, num_steps=64, num_minibatches=4, run_dir=str(run_dir))
    (run_dir / "config.json").write_text(json.dumps(cfg.to_dict()))
    (run_dir / "status.json").write_text(json.dumps({"state": "done", "global_step": 128}))
    pd.DataFrame(rows).to_csv(run_dir / "eval.csv", index=False)


def _rows(encoder, failure, cond, mean, seeds=(1, 2), episodes=6, availability=None, rng=None):
    rng = rng or np.random.default_rng(0)
    out = [{"env": "Hopper-v4", "encoder": encoder, "train_failure": failure, "eval_failure": cond, "seed": s,
            "episode": e, "return": mean + 5.0 * s + rng.normal(0, 1), "length": 100}
           for s in seeds for e in range(episodes)]
    if availability is not None:
        for r in out:
            r["availability"] = availability
    return out


@pytest.fixture
def tree(tmp_path):
    """Two encoders trained under paper: MLP with the old eval.csv columns (no availability), GRU with a
    sweep and a fault matrix; a saved trace for the GRU."""
    root = tmp_path / "runs"
    rng = np.random.default_rng(1)
    _write_run(root / "mlp-paper", "mlp", "paper",
               _rows("mlp", "paper", "none", 300, rng=rng) + _rows("mlp", "paper", "paper", 200, rng=rng))
    gru = []
    for level in LEVELS:
        gru += _rows("gru", "paper", f"paper@{level!r}", 400 * level, availability=level, rng=rng)
    for cond in matrix_conditions(FailureSettings(preset="paper")):
        gru += _rows("gru", "paper", cond, 100 if "unannounced" in cond else 250, rng=rng)
    _write_run(root / "gru-paper", "gru", "paper", gru)
    T, d = 50, 11
    mask = (np.random.default_rng(2).random((T, d)) > 0.3).astype(np.float32)
    features = np.sin(np.arange(T)[:, None] / 5.0 + np.arange(d)).astype(np.float32)
    arrays = {"mask": mask, "raw": features.astype(np.float64), "features": features,
              "seen": np.concatenate([np.where(mask > 0, features, 0), mask], 1), "actions": np.zeros((T, 3)),
              "rewards": np.ones(T), "groups": np.repeat([0, 1, 2], [4, 4, 3])}
    meta = {"condition": "paper", "env": "Hopper-v4", "encoder": "gru", "train_failure": "paper", "seed": 1,
            "episode": 0, "eval_seed": 1_000_000, "return": 50.0, "length": T, "availability": math.nan,
            "unannounced": False, "mask_visible": True}
    traces.save_trace(traces.trace_path(root / "gru-paper", "paper"), arrays, meta)
    return root


def test_report_draws_the_curves_the_auc_table_the_matrix_and_the_traces(tree):
    report.write_report(tree, n_resamples=200)
    for name in ("robustness_curves", "fault_matrix", "trace_gru-paper"):
        assert (tree / "figures" / f"{name}.png").stat().st_size > 0, name
    auc = pd.read_csv(tree / "tables" / "auc.csv")
    (row,) = auc.itertuples()
    # Medians 400 * level + 7.5 (seeds at +5 and +10): the trapezoid over 0.5..1 / 0.5 = 300 + 7.5.
    assert (row.encoder, row.train_failure, row.swept) == ("gru", "paper", "paper")
    assert row.auc == pytest.approx(307.5, abs=1.0) and row.low <= row.auc <= row.high and row.n_seeds == 2
    curves = pd.read_csv(tree / "tables" / "curves.csv")
    assert sorted(curves["availability"]) == sorted(LEVELS)
    # Sweep rows stay out of the evaluation summary; old eval.csv files without availability still load.
    summary = pd.read_csv(tree / "tables" / "evaluation.csv")
    assert not summary["eval_failure"].str.contains("@").any() and "mlp" in set(summary["encoder"])
    matrix = pd.read_csv(tree / "tables" / "fault_matrix.csv")
    assert (matrix["encoder"] == "gru").sum() == 10 and set(matrix["visibility"]) == {"mask shown", "unannounced"}
    assert list(matrix.loc[matrix["encoder"] == "mlp", "column"]) == ["zero"]  # a row of one cell in its panel
    md = (tree / "report.md").read_text()
    assert "### Area under the curve" in md and "paired across levels" in md
    header = next(line for line in md.splitlines() if line.startswith("| env | trained | encoder | zero |"))
    assert "| hold unannounced |" in header
    assert "figures/trace_gru-paper.png" in md


def test_report_without_robustness_data_says_how_to_get_it(tmp_path):
    _write_run(tmp_path / "mlp-paper", "mlp", "paper", _rows("mlp", "paper", "paper", 200))
    report.write_report(tmp_path, n_resamples=50)
    md = (tmp_path / "report.md").read_text()
    for hint in ("--sweep-availability", "--fault-matrix", "--trace"):
        assert hint in md
    assert not list((tmp_path / "figures").glob("robustness_curves*"))


def test_split_sweep_reads_files_with_and_without_availability():
    old = pd.DataFrame(_rows("mlp", "paper", "paper", 1.0))
    named, swept = robustness.split_sweep(old)
    assert len(named) == len(old) and swept.empty
    mixed = pd.concat([old, pd.DataFrame(_rows("mlp", "paper", "paper@0.5", 1.0, availability=0.5))])
    named, swept = robustness.split_sweep(mixed)
    assert set(named["eval_failure"]) == {"paper"} and set(swept["eval_failure"]) == {"paper@0.5"}


def test_curve_retention_is_paired_with_the_same_agents_full_observability_return(tmp_path):
    """A GRU trained under none whose two seeds differ twofold: seed s returns 400 s L at level L and 400 s
    under none. Retention at L is L for either seed, so the paired bootstrap (the sweep cells and the full
    cell hold the same agents, drawn alike) gives an interval of width ~0, where independent draws would
    reach L / 2 … 2 L. The paper-trained MLP has no full cell of its own and gets no retention."""
    rng = np.random.default_rng(3)

    def rows(cond, level):
        return [{"env": "Hopper-v4", "encoder": "gru", "train_failure": "none", "eval_failure": cond, "seed": s,
                 "episode": e, "return": 400.0 * s * level * (1 + 1e-4 * rng.normal()), "length": 100,
                 "availability": level if "@" in cond else np.nan} for s in (1, 2) for e in range(6)]

    gru = rows("none", 1.0) + [r for lv in LEVELS for r in rows(f"paper@{lv!r}", lv)]
    _write_run(tmp_path / "gru-none", "gru", "none", gru)
    _write_run(tmp_path / "mlp-paper", "mlp", "paper",
               [r for lv in LEVELS for r in _rows("mlp", "paper", f"paper@{lv!r}", 300 * lv, availability=lv)])
    report.write_report(tmp_path, n_resamples=300)
    curves = pd.read_csv(tmp_path / "tables" / "curves.csv")
    gru = curves[curves["encoder"] == "gru"].set_index("availability")
    for level in LEVELS:
        r = gru.loc[level]
        assert r.retention == pytest.approx(level, abs=0.01)
        assert r.retention_low <= r.retention <= r.retention_high and r.retention_high - r.retention_low < 0.01
    assert curves.loc[curves["encoder"] == "mlp", "retention"].isna().all()
    md = (tmp_path / "report.md").read_text()
    section = md.split("### Retention along the sweep", 1)[1].split("\n### ", 1)[0]
    (row,) = [line for line in section.splitlines() if line.startswith("| Hopper-v4 |")]
    assert row.startswith("| Hopper-v4 | none | paper | gru | 1.00 [1.00, 1.00] | 0.90 [0.90, 0.90] |")
