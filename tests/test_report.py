"""The report over a synthetic tree of run directories, and the claims checker on known answers."""

import json
import re

import numpy as np
import pandas as pd
import pytest

from sensorppo import cli
from sensorppo.analysis import report
from sensorppo.analysis import stats as S
from sensorppo.analysis.claims import (
    BELOW_BEST,
    BEST,
    FAILS,
    HOLDS,
    NO_DATA,
    TIED_BEST,
    TITLE_ANT,
    TITLE_CHEETAH,
    TITLE_MLP_FULL,
    TITLE_TAILS,
    TITLE_TRANSFORMER,
    VERDICTS,
    beats,
    check_claims,
    compare,
    place,
)
from sensorppo.config import TrainConfig

ENVS = ("Hopper-v4", "HalfCheetah-v4")
ENCODERS = ("mlp", "gru", "transformer")
CONDITIONS = ("none", "paper")
NUM_STEPS, ITERATIONS, EPISODES = 64, 12, 15
FIGURES = ("training_curves", "eval_violins", "eval_violins_trained_full", "retention")


def _write_run(run_dir, env, encoder, failure, rng, state="done", iterations=ITERATIONS, with_eval=True,
               with_metrics=True, failed_seeds=None, **overrides):
    run_dir.mkdir(parents=True)
    cfg = TrainConfig(env=env, encoder=encoder, failure=failure, seed=1, num_seeds=2, **overrides,
                      total_steps=NUM_STEPS * ITERATIONS, num_steps=NUM_STEPS, num_minibatches=4,
                      run_dir=str(run_dir))
    (run_dir / "config.json").write_text(json.dumps(cfg.to_dict()))
    status = {"state": state, "global_step": NUM_STEPS * iterations, "iteration": iterations,
              "num_iterations": ITERATIONS, "error": None, "traceback": None, "updated": "2024-01-01T00:00"}
    if state == "failed":
        status.update(error="RuntimeError: boom", traceback="Traceback ...\nRuntimeError: boom")
    if failed_seeds is not None:
        status["failed_seeds"] = failed_seeds
    (run_dir / "status.json").write_text(json.dumps(status))
    if with_metrics:
        rows = [{"iteration": it, "seed": s, "global_step": NUM_STEPS * (it + 1),
                 "episodic_return": np.nan if it == 0 else 10.0 * it + rng.normal(0, 3), "episodes": 1}
                for it in range(iterations) for s in cfg.seeds]
        pd.DataFrame(rows).to_csv(run_dir / "metrics.csv", index=False)
    if with_eval:
        rows = []
        for ev in CONDITIONS:
            base = 100.0 * (1.0 + 0.3 * ENCODERS.index(encoder)) * (0.6 if ev == "paper" else 1.0)
            for s in cfg.seeds:
                for ep in range(EPISODES):
                    rows.append({"env": env, "encoder": encoder, "train_failure": failure,
                                 "eval_failure": ev, "seed": s, "episode": ep,
                                 "return": base + rng.normal(0, 10), "length": 1000})
        pd.DataFrame(rows).to_csv(run_dir / "eval.csv", index=False)


@pytest.fixture
def tree(tmp_path):
    rng = np.random.default_rng(0)
    root = tmp_path / "runs"
    for env in ENVS:
        for enc in ENCODERS:
            for cond in CONDITIONS:
                _write_run(root / env / f"{enc}-{cond}", env, enc, cond, rng)
    _write_run(root / "Hopper-v4" / "lstm-paper", "Hopper-v4", "lstm", "paper", rng, state="failed",
               iterations=3, with_eval=False)
    _write_run(root / "Hopper-v4" / "lru-paper", "Hopper-v4", "lru", "paper", rng, state="running",
               iterations=0, with_eval=False, with_metrics=False)
    (root / "notes").mkdir()
    (root / "notes" / "readme.txt").write_text("not a run")
    return root


def test_collect_runs_records_every_state(tree):
    records = {r.name: r for r in report.collect_runs(tree)}
    assert len(records) == len(ENVS) * len(ENCODERS) * len(CONDITIONS) + 2
    failed = records["Hopper-v4/lstm-paper"]
    assert failed.state == "failed" and "boom" in failed.error and failed.eval is None
    empty = records["Hopper-v4/lru-paper"]
    assert empty.state == "running" and empty.metrics is None and "no metrics.csv" in empty.notes
    assert records["Hopper-v4/mlp-none"].seeds == [1, 2]
    assert all(not name.startswith("notes") for name in records)


def test_cleanrl_preset_and_overrides_are_kept_apart(tmp_path):
    rng = np.random.default_rng(1)
    _write_run(tmp_path / "a", "Hopper-v4", "mlp", "paper", rng, preset="cleanrl", p_fail=0.2)
    (rec,) = report.collect_runs(tmp_path)
    assert rec.encoder == "mlp-cleanrl"
    assert set(rec.eval["encoder"]) == {"mlp-cleanrl"} and set(rec.metrics["encoder"]) == {"mlp-cleanrl"}
    assert any("overridden" in note and "p_fail" in note for note in rec.notes)


def test_write_report_writes_everything(tree):
    html = report.write_report(tree, n_resamples=200)
    assert html == tree / "report.html" and html.exists()
    for name in FIGURES:
        for suffix in (".png", ".pdf"):
            assert (tree / "figures" / f"{name}{suffix}").stat().st_size > 0, name
    for name in ("runs", "evaluation", "retention", "poi"):
        assert (tree / "tables" / f"{name}.csv").exists()
    md = (tree / "report.md").read_text()
    failed_row = next(line for line in md.splitlines() if line.startswith("| Hopper-v4/lstm-paper"))
    assert "| failed |" in failed_row and "boom" in failed_row
    # Each claim appears as a heading with one of the three verdicts.
    headings = [line for line in md.splitlines() if line.startswith("### ")]
    for title in ("Transformer scores the highest median", "MLP frequently achieves", "Every encoder loses return",
                  "UniTS underperforms", "heavier low-return tails", "Ant is the hardest", "strongest on HalfCheetah"):
        hits = [h for h in headings if title in h]
        assert hits, title
        assert all(re.search(f": ({'|'.join(VERDICTS)})$", h) for h in hits), hits
    # Synthetic returns: transformer > gru > mlp in every cell, partial = 0.6 x full.
    assert any("Transformer scores the highest median" in h and h.endswith(HOLDS) for h in headings)
    assert any("UniTS underperforms" in h and h.endswith(NO_DATA) for h in headings)
    assert md.count("Paper: \u201c") == len(headings)  # every claim quotes the paper
    text = html.read_text()
    assert text.count("data:image/png;base64,") == len(FIGURES)
    assert "<table" in text and 'src="figures/' not in text
    assert "stratified bootstrap over seeds" in text and "pooled episodes, percentile bootstrap" in text


def _eval_frame(means, seeds=4, episodes=30, sd=5.0, seed=0, tails=()):
    """Tidy eval rows from {(env, encoder, condition): mean}; trained and evaluated under condition.

    In the cells named in ``tails`` every fifth episode collapses to a tenth of the mean: a heavy
    low-return tail (P10 / median about 0.1 instead of about 0.97).
    """
    rng = np.random.default_rng(seed)
    rows = [{"env": env, "encoder": enc, "train_failure": cond, "eval_failure": cond, "seed": s,
             "episode": ep, "return": (0.1 * m if (env, enc, cond) in tails and ep % 5 == 0 else m)
             + rng.normal(0, sd), "run": f"{env}/{enc}-{cond}"}
            for (env, enc, cond), m in means.items() for s in range(seeds) for ep in range(episodes)]
    return pd.DataFrame(rows)


def _verdicts(eval_df):
    summary = report.evaluation_summary(eval_df, n_resamples=300)
    claims = check_claims(summary, report.retention_table(eval_df, n_resamples=300), eval_df, n_resamples=300)
    return {c.title.split(" (partial")[0]: c.verdict for c in claims}


def test_runs_table_sums_each_iteration_once(tmp_path):
    rng = np.random.default_rng(0)
    run = tmp_path / "runs" / "mlp-none"
    _write_run(run, "Hopper-v4", "mlp", "none", rng, iterations=3)
    # Two seeds share an iteration's time; iteration 2 logged again by a resumed attempt counts once (its
    # last time, 30 s): 60 + 90 + 30 = 180 s.
    rows = [{"iteration": it, "seed": s, "global_step": 64 * it, "episodic_return": 1.0, "wall_time": t}
            for it, t in ((0, 60.0), (1, 90.0), (2, 45.0), (2, 30.0)) for s in (1, 2)]
    pd.DataFrame(rows).to_csv(run / "metrics.csv", index=False)
    records = report.collect_runs(tmp_path / "runs")
    assert report.training_seconds(records[0].metrics) == pytest.approx(180.0)
    assert report.runs_table(records).loc[0, "training time"] == "3m00s"
    # A metrics.csv without times (older runs) leaves the cell empty instead of guessing.
    pd.DataFrame(rows).drop(columns="wall_time").to_csv(run / "metrics.csv", index=False)
    assert report.runs_table(report.collect_runs(tmp_path / "runs")).loc[0, "training time"] == ""


def test_claims_known_to_hold_and_to_fail():
    means = {}
    for env in ENVS:
        # Full: the MLP is clearly worse than the GRU (CIs far apart) -> "best or tied" fails.
        means.update({(env, "mlp", "none"): 100.0, (env, "gru", "none"): 300.0,
                      (env, "transformer", "none"): 250.0, (env, "units", "none"): 50.0})
        # Partial: the Transformer is best everywhere and every encoder loses.
        means.update({(env, "mlp", "paper"): 40.0, (env, "gru", "paper"): 120.0,
                      (env, "transformer", "paper"): 200.0, (env, "units", "paper"): 10.0})
    verdicts = _verdicts(_eval_frame(means))
    assert verdicts[TITLE_TRANSFORMER] == HOLDS
    assert verdicts[TITLE_MLP_FULL] == FAILS
    assert verdicts["Every encoder loses return under partial observability"] == HOLDS
    assert verdicts["UniTS underperforms across all settings"] == HOLDS
    # Retention: MLP 0.4, GRU 0.4, Transformer 0.8, UniTS 0.2 -> UniTS loses more than the MLP.
    assert verdicts["MLP has the largest drop under partial observability on average"] == FAILS

    # Flip one env: the GRU beats the Transformer under partial and gains from it; the MLP ties the best.
    means[("Hopper-v4", "gru", "paper")] = 400.0
    means[("Hopper-v4", "mlp", "none")] = 299.0
    means[("HalfCheetah-v4", "mlp", "none")] = 301.0
    verdicts = _verdicts(_eval_frame(means))
    assert verdicts[TITLE_TRANSFORMER] == FAILS
    assert verdicts["Every encoder loses return under partial observability"] == FAILS
    assert verdicts[TITLE_MLP_FULL] == HOLDS


def test_report_of_an_empty_tree_says_not_enough_data(tmp_path, capsys):
    run = tmp_path / "broken"
    run.mkdir()
    (run / "config.json").write_text("{not json")
    html = report.main([str(tmp_path), "--n-resamples", "50"])
    assert str(html) in capsys.readouterr().out
    md = (tmp_path / "report.md").read_text()
    assert html.exists() and "bad-config" in md
    assert all(h.endswith(NO_DATA) for h in md.splitlines() if h.startswith("### "))
    with pytest.raises(ValueError, match="not a directory"):
        report.collect_runs(tmp_path / "missing")


def test_one_tie_rule_for_every_claim():
    # The rule: A beats B only when A's CI lies entirely above B's; touching or overlapping is a tie.
    assert beats((2.01, 3.0), (1.0, 2.0)) and not beats((2.0, 3.0), (1.0, 2.0))
    assert not beats((float("nan"), 3.0), (1.0, 2.0))
    assert [compare((5, 6), (1, 2)), compare((1, 3), (2, 4)), compare((1, 2), (5, 6))] == ["above", "tied", "below"]
    assert place({"a": (5, 6), "b": (1, 2), "c": (3, 4)}, "a") == BEST
    assert place({"a": (5, 6), "b": (5.5, 7), "c": (3, 4)}, "a") == TIED_BEST
    assert place({"a": (1, 2), "b": (5, 6)}, "a") == BELOW_BEST
    # The same pair of overlapping cells, applied by two claims: a higher median with overlapping CIs is a
    # tie everywhere, so it is not "the highest" (Transformer, partial) yet "tied for best" (HalfCheetah).
    means = {}
    for cond in ("none", "paper"):
        means.update({("HalfCheetah-v4", "transformer", cond): 202.0, ("HalfCheetah-v4", "gru", cond): 200.0})
    verdicts = _verdicts(_eval_frame(means))
    assert verdicts[TITLE_TRANSFORMER] == FAILS
    assert verdicts[TITLE_CHEETAH] == HOLDS


def test_mlp_frequently_best_means_at_least_half_the_envs():
    means = {("Hopper-v4", "mlp", "none"): 300.0, ("Hopper-v4", "gru", "none"): 100.0,
             ("HalfCheetah-v4", "mlp", "none"): 100.0, ("HalfCheetah-v4", "gru", "none"): 300.0}
    assert _verdicts(_eval_frame(means))[TITLE_MLP_FULL] == HOLDS  # best on 1 of 2 envs
    means[("Hopper-v4", "mlp", "none")] = 50.0
    assert _verdicts(_eval_frame(means))[TITLE_MLP_FULL] == FAILS  # beaten on both


def test_transformer_strongest_on_halfcheetah():
    means = {("HalfCheetah-v4", "transformer", "none"): 300.0, ("HalfCheetah-v4", "mlp", "none"): 200.0,
             ("Hopper-v4", "transformer", "none"): 100.0, ("Hopper-v4", "mlp", "none"): 200.0}
    assert _verdicts(_eval_frame(means))[TITLE_CHEETAH] == HOLDS  # Hopper does not count
    means[("HalfCheetah-v4", "mlp", "none")] = 400.0
    assert _verdicts(_eval_frame(means))[TITLE_CHEETAH] == FAILS
    assert _verdicts(_eval_frame({("Hopper-v4", "mlp", "none"): 1.0}))[TITLE_CHEETAH] == NO_DATA


def test_latent_memory_models_have_heavier_tails():
    means = {(env, enc, "paper"): 200.0 for env in ENVS for enc in ("gru", "lru", "mlp", "transformer")}
    heavy = {key for key in means if key[1] in ("gru", "lru")}
    assert _verdicts(_eval_frame(means, tails=heavy))[TITLE_TAILS] == HOLDS
    light = {key for key in means if key[1] in ("mlp", "transformer")}
    assert _verdicts(_eval_frame(means, tails=light))[TITLE_TAILS] == FAILS
    no_latent = {key: m for key, m in means.items() if key[1] in ("mlp", "transformer")}
    assert _verdicts(_eval_frame(no_latent))[TITLE_TAILS] == NO_DATA


def test_ant_is_the_hardest_env():
    means = {}
    for enc in ("mlp", "gru"):
        means.update({("Ant-v4", enc, "none"): 1000.0, ("Ant-v4", enc, "paper"): 300.0,  # retention 0.3
                      ("Hopper-v4", enc, "none"): 1000.0, ("Hopper-v4", enc, "paper"): 800.0})  # 0.8
    assert _verdicts(_eval_frame(means))[TITLE_ANT] == HOLDS
    for enc in ("mlp", "gru"):
        means[("Ant-v4", enc, "paper")], means[("Hopper-v4", enc, "paper")] = 800.0, 300.0
    assert _verdicts(_eval_frame(means))[TITLE_ANT] == FAILS
    only_ant = {key: m for key, m in means.items() if key[0] == "Ant-v4"}
    assert _verdicts(_eval_frame(only_ant))[TITLE_ANT] == NO_DATA


def test_report_command_honours_n_resamples(tmp_path, monkeypatch):
    rng = np.random.default_rng(2)
    for enc in ("mlp", "gru"):
        for cond in CONDITIONS:
            _write_run(tmp_path / f"{enc}-{cond}", "Hopper-v4", enc, cond, rng)
    seen = []
    check = S._check_common  # every bootstrap in sensorppo.analysis.stats passes its resample count through here

    def spy(confidence, n_resamples):
        seen.append(n_resamples)
        check(confidence, n_resamples)

    monkeypatch.setattr(S, "_check_common", spy)
    assert cli._report([str(tmp_path), "--n-resamples", "37"]) == 0
    assert seen and set(seen) == {37}
    with pytest.raises(ValueError, match="n_resamples must be >= 1, got 0"):
        cli._report([str(tmp_path), "--n-resamples", "0"])


def test_failed_seeds_are_listed_and_left_out(tmp_path):
    rng = np.random.default_rng(3)
    run = tmp_path / "mlp-paper"
    _write_run(run, "Hopper-v4", "mlp", "paper", rng,
               failed_seeds={"2": "Traceback ...\nFloatingPointError: NaN in the policy loss"})
    # The failed seed's rows are absurd: if they leaked into a statistic the medians would show it.
    for name, column in (("eval.csv", "return"), ("metrics.csv", "episodic_return")):
        df = pd.read_csv(run / name)
        df.loc[df["seed"] == 2, column] = 1e9
        df.to_csv(run / name, index=False)
    (rec,) = report.collect_runs(tmp_path)
    assert rec.state == "done" and rec.failed_seeds == {2: "FloatingPointError: NaN in the policy loss"}
    assert set(rec.eval["seed"]) == {1} and set(rec.metrics["seed"]) == {1}
    report.write_report(tmp_path, n_resamples=50)
    failed = pd.read_csv(tmp_path / "tables" / "failed.csv")
    row = failed[failed["what"] == "seed failed"].iloc[0]
    assert (row["run"], str(row["seeds"]), row["reason"]) == ("mlp-paper", "2",
                                                              "FloatingPointError: NaN in the policy loss")
    summary = pd.read_csv(tmp_path / "tables" / "evaluation.csv")
    assert set(summary["n_seeds"]) == {1} and summary["median"].max() < 1e3
    md = (tmp_path / "report.md").read_text()
    assert "| seed failed | FloatingPointError: NaN in the policy loss |" in md
    assert "failed: 2" in next(line for line in md.splitlines() if line.startswith("| mlp-paper"))
