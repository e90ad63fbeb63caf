"""The report over a synthetic tree of run directories, and the claims checker on known answers."""

import json
import re

import numpy as np
import pandas as pd
import pytest

from sensorppo import report
from sensorppo.config import TrainConfig
from sensorppo.report_claims import FAILS, HOLDS, NO_DATA, VERDICTS, check_claims

ENVS = ("Hopper-v4", "HalfCheetah-v4")
ENCODERS = ("mlp", "gru", "transformer")
CONDITIONS = ("none", "paper")
NUM_STEPS, ITERATIONS, EPISODES = 64, 12, 15
FIGURES = ("training_curves", "eval_violins", "eval_violins_trained_full", "retention")


def _write_run(run_dir, env, encoder, failure, rng, state="done", iterations=ITERATIONS, with_eval=True,
               with_metrics=True, **overrides):
    run_dir.mkdir(parents=True)
    cfg = TrainConfig(env=env, encoder=encoder, failure=failure, seed=1, num_seeds=2, **overrides,
                      total_steps=NUM_STEPS * ITERATIONS, num_steps=NUM_STEPS, num_minibatches=4,
                      run_dir=str(run_dir))
    (run_dir / "config.json").write_text(json.dumps(cfg.to_dict()))
    status = {"state": state, "global_step": NUM_STEPS * iterations, "iteration": iterations,
              "num_iterations": ITERATIONS, "error": None, "traceback": None, "updated": "2024-01-01T00:00"}
    if state == "failed":
        status.update(error="RuntimeError: boom", traceback="Traceback ...\nRuntimeError: boom")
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
    for title in ("Transformer has the highest median", "MLP is best or tied", "Every encoder loses return",
                  "UniTS underperforms"):
        hits = [h for h in headings if title in h]
        assert hits, title
        assert all(re.search(f": ({'|'.join(VERDICTS)})$", h) for h in hits), hits
    # Synthetic returns: transformer > gru > mlp in every cell, partial = 0.6 x full.
    assert any("Transformer has the highest median" in h and h.endswith(HOLDS) for h in headings)
    assert any("UniTS underperforms" in h and h.endswith(NO_DATA) for h in headings)
    text = html.read_text()
    assert text.count("data:image/png;base64,") == len(FIGURES)
    assert "<table" in text and 'src="figures/' not in text
    assert "stratified bootstrap over seeds" in text and "pooled episodes, percentile bootstrap" in text


def _eval_frame(means, seeds=4, episodes=30, sd=5.0, seed=0):
    """Tidy eval rows from {(env, encoder, condition): mean}; trained and evaluated under condition."""
    rng = np.random.default_rng(seed)
    rows = [{"env": env, "encoder": enc, "train_failure": cond, "eval_failure": cond, "seed": s,
             "episode": ep, "return": m + rng.normal(0, sd), "run": f"{env}/{enc}-{cond}"}
            for (env, enc, cond), m in means.items() for s in range(seeds) for ep in range(episodes)]
    return pd.DataFrame(rows)


def _verdicts(eval_df):
    summary = report.evaluation_summary(eval_df, n_resamples=300)
    claims = check_claims(summary, report.retention_table(eval_df, n_resamples=300))
    return {c.title.split(" (partial")[0]: c.verdict for c in claims}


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
    assert verdicts["Transformer has the highest median under partial observability on each env"] == HOLDS
    assert verdicts["MLP is best or tied under full observability"] == FAILS
    assert verdicts["Every encoder loses return under partial observability"] == HOLDS
    assert verdicts["UniTS underperforms"] == HOLDS
    # Retention: MLP 0.4, GRU 0.4, Transformer 0.8, UniTS 0.2 -> UniTS loses more than the MLP.
    assert verdicts["MLP loses the most under partial observability"] == FAILS

    # Flip one env: the GRU beats the Transformer under partial and gains from it; the MLP ties the best.
    means[("Hopper-v4", "gru", "paper")] = 400.0
    means[("Hopper-v4", "mlp", "none")] = 299.0
    means[("HalfCheetah-v4", "mlp", "none")] = 301.0
    verdicts = _verdicts(_eval_frame(means))
    assert verdicts["Transformer has the highest median under partial observability on each env"] == FAILS
    assert verdicts["Every encoder loses return under partial observability"] == FAILS
    assert verdicts["MLP is best or tied under full observability"] == HOLDS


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
