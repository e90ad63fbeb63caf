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
    TITLE_ALL_LOSE,
    TITLE_ANT,
    TITLE_CHEETAH,
    TITLE_MLP_DROP,
    TITLE_MLP_FULL,
    TITLE_TAILS_P10,
    TITLE_TAILS_RATIO,
    TITLE_TRANSFORMER,
    TITLE_UNITS,
    TITLES,
    check_claims,
)
from sensorppo.analysis.report.claims import scale_line
from sensorppo.analysis.verdicts import CONTRADICTED, DESCRIPTIVE, INCONCLUSIVE, NOT_TESTABLE, SUPPORTED, VERDICTS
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
    lines = md.splitlines()
    assert lines[2].startswith("Scale: 0.077% of the paper's training length (768 of 1,000,000 steps), 2 of its 8 "
                               "seeds, 2 of its 4 envs")
    # Each claim with a testable case appears as a heading ending in one verdict of the vocabulary (with its
    # lean if inconclusive); the claims without one are named in one line.
    headings = [line for line in lines if line.startswith("### ")]
    pattern = f": ({'|'.join((*VERDICTS, DESCRIPTIVE))})( \\(leans (toward|against) the claim\\))?$"
    for title in ("Transformer scores the highest median", "MLP frequently achieves", "Every encoder loses return",
                  "heavier low-return tails", "strongest on HalfCheetah"):
        hits = [h for h in headings if title in h]
        assert hits, title
        assert all(re.search(pattern, h) for h in hits), hits
    untestable = next(line for line in lines if line.startswith("Not testable here: "))
    for title in ("UniTS underperforms", "Ant is the hardest"):
        assert title in untestable and not any(title in h for h in headings), title
    # Synthetic returns: transformer > gru > mlp in every cell, partial = 0.6 x full; 2 seeds per cell, so
    # the clear lead is shown leaning toward the claim but judged inconclusive (too few seeds to decide).
    assert any("Transformer scores the highest median" in h and "inconclusive (leans toward" in h for h in headings)
    paper = [h for h in headings if any(t in h for t in TITLES)]
    assert md.count("Paper: \u201c") == len(paper)  # every claim of the paper quotes the paper
    assert not re.search(r": (holds|does not hold|not enough data)$", md, re.M) and "tied for best" not in md
    table = pd.read_csv(tree / "tables" / "claims.csv")
    words = {*VERDICTS, DESCRIPTIVE}  # a descriptive case is shown, not judged
    assert set(table["claim_verdict"]) <= words and set(table["verdict"].dropna()) <= words
    text = html.read_text()
    assert text.count("data:image/png;base64,") == len(FIGURES)
    assert "<table" in text and 'src="figures/' not in text
    assert "stratified bootstrap over seeds" in text and "pooled episodes, percentile bootstrap" in text


def _eval_frame(means, seeds=5, episodes=30, sd=5.0, seed=0, tails=(), seed_sd=0.0):
    """Tidy eval rows from {(env, encoder, condition): mean}; trained and evaluated under condition.

    Each seed's episodes centre on the mean plus a seed offset drawn with ``seed_sd`` (seeds differ as
    trained policies do). In the cells named in ``tails`` every fifth episode collapses to a tenth of the
    mean: a heavy low-return tail (P10 / median about 0.1 instead of about 0.97).
    """
    rng = np.random.default_rng(seed)
    rows = []
    for (env, enc, cond), m in means.items():
        for s in range(seeds):
            centre = m + rng.normal(0, seed_sd)
            rows += [{"env": env, "encoder": enc, "train_failure": cond, "eval_failure": cond, "seed": s,
                      "episode": ep, "return": (0.1 * m if (env, enc, cond) in tails and ep % 5 == 0 else centre)
                      + rng.normal(0, sd), "run": f"{env}/{enc}-{cond}"} for ep in range(episodes)]
    return pd.DataFrame(rows)


def _claims(eval_df):
    return {c.title.split(" (partial")[0]: c for c in check_claims(eval_df, n_resamples=300)}


def _verdicts(eval_df):
    return {title: c.verdict for title, c in _claims(eval_df).items()}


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


def test_claims_supported_and_contradicted():
    means = {}
    for env in ENVS:
        # Full: the MLP is clearly worse than the GRU -> "MLP frequently best" is contradicted.
        means.update({(env, "mlp", "none"): 100.0, (env, "gru", "none"): 300.0,
                      (env, "transformer", "none"): 250.0, (env, "units", "none"): 50.0})
        # Partial: the Transformer is best everywhere and every encoder loses.
        means.update({(env, "mlp", "paper"): 40.0, (env, "gru", "paper"): 120.0,
                      (env, "transformer", "paper"): 200.0, (env, "units", "paper"): 10.0})
    verdicts = _verdicts(_eval_frame(means))
    assert verdicts[TITLE_TRANSFORMER] == SUPPORTED
    assert verdicts[TITLE_MLP_FULL] == CONTRADICTED
    assert verdicts[TITLE_ALL_LOSE] == SUPPORTED
    assert verdicts[TITLE_UNITS] == SUPPORTED
    # Retention: MLP 0.4, GRU 0.4, Transformer 0.8, UniTS 0.2 -> UniTS loses more than the MLP.
    assert verdicts[TITLE_MLP_DROP] == CONTRADICTED

    # Flip one env: the GRU beats the Transformer under partial and gains from it; the MLP leads on one env.
    means[("Hopper-v4", "gru", "paper")] = 400.0
    means[("HalfCheetah-v4", "mlp", "none")] = 350.0
    verdicts = _verdicts(_eval_frame(means))
    assert verdicts[TITLE_TRANSFORMER] == CONTRADICTED  # one env against "every env" is enough
    assert verdicts[TITLE_ALL_LOSE] == CONTRADICTED  # the GRU's retention 400 / 300 lies above 1
    assert verdicts[TITLE_MLP_FULL] == SUPPORTED  # ahead on 1 of 2 envs: "frequently" needs 1


def test_clear_positive_negative_and_null_effects():
    # The Transformer's median minus the best other's: +100, -100, and 0 with seeds that differ.
    def claim(transformer, seed_sd=0.0):
        means = {("Hopper-v4", "transformer", "paper"): transformer, ("Hopper-v4", "gru", "paper"): 200.0,
                 ("Hopper-v4", "mlp", "paper"): 150.0}
        return _claims(_eval_frame(means, seed_sd=seed_sd))[TITLE_TRANSFORMER]

    up, down, null = claim(300.0), claim(100.0), claim(200.0, seed_sd=60.0)
    assert (up.verdict, down.verdict, null.verdict) == (SUPPORTED, CONTRADICTED, INCONCLUSIVE)
    (case,) = null.cases
    assert case.effect.low < 0 < case.effect.high and case.effect.detectable > abs(case.effect.estimate)
    assert up.cases[0].effect.estimate == pytest.approx(100.0, abs=5)
    assert down.cases[0].effect.estimate == pytest.approx(-100.0, abs=5)  # against the best other (GRU)
    assert "3 Transformer" in down.cases[0].ranks  # lowest median, last rank


def test_retention_excluding_one_supports_the_loss_though_the_intervals_overlap():
    # The MLP's per-seed medians of the Hopper study at 4 seeds: full 1560, 820, 1630, 758; paper 777, 421,
    # 685, 786. The one-sample intervals overlap (the old rule called it a tie), the ratio's lies below 1.
    rows = []
    for cond, centres in (("none", (1560.0, 820.0, 1630.0, 758.0)), ("paper", (777.0, 421.0, 685.0, 786.0))):
        for s, c in enumerate(centres):
            rows += [{"env": "Hopper-v4", "encoder": "mlp", "train_failure": cond, "eval_failure": cond,
                      "seed": s, "episode": ep, "return": c + 5.0 * np.sin(ep), "run": f"mlp-{cond}"}
                     for ep in range(100)]
    eval_df = pd.DataFrame(rows)
    groups = {c: [g["return"].to_numpy() for _, g in eval_df[eval_df["train_failure"] == c].groupby("seed")]
              for c in ("none", "paper")}
    full, part = (S.stratified_bootstrap_ci(groups[c], n_resamples=2000) for c in ("none", "paper"))
    assert part.high >= full.low  # overlapping one-sample intervals
    claim = {c.title.split(" (partial")[0]: c for c in check_claims(eval_df, n_resamples=2000)}[TITLE_ALL_LOSE]
    (case,) = claim.cases
    assert case.name == "Hopper-v4 MLP" and case.effect.estimate == pytest.approx(0.606, abs=0.01)
    assert 0.3 < case.effect.low < case.effect.high < 1.0  # the ratio's own interval lies below 1
    # ... but 4 seeds per cell are too few for a decisive word: shown, judged inconclusive, and said why.
    assert case.effect.verdict == INCONCLUSIVE and claim.verdict == INCONCLUSIVE and case.effect.min_seeds == 4


def test_a_best_claim_needs_a_lead_not_only_no_defeat():
    # Three encoders of one level, seeds differing: nobody is ahead, so no "best" claim is supported for
    # anyone (the old rule called each of them "tied for best" and the MLP claim held).
    means = {("Hopper-v4", enc, cond): 500.0 for enc in ("mlp", "gru", "transformer") for cond in ("none", "paper")}
    claims = _claims(_eval_frame(means, seed_sd=100.0))
    assert claims[TITLE_MLP_FULL].verdict == INCONCLUSIVE
    assert claims[TITLE_TRANSFORMER].verdict == INCONCLUSIVE
    ranks = claims[TITLE_MLP_FULL].cases[0].ranks
    medians = [float(part.split()[2]) for part in ranks.split("; ")]
    assert medians == sorted(medians, reverse=True)  # ranks follow the medians


def test_one_seed_cells_are_not_testable():
    means = {("Hopper-v4", "mlp", "none"): 300.0, ("Hopper-v4", "gru", "none"): 100.0}
    claim = _claims(_eval_frame(means, seeds=1))[TITLE_MLP_FULL]
    assert claim.verdict == NOT_TESTABLE and claim.cases[0].effect.thin_cells == ["MLP", "GRU"]
    assert claim.missing == "a second seed of GRU, MLP"
    assert claim.cases[0].effect.pooled_verdict == SUPPORTED  # episodes as independent would say otherwise


def test_report_of_an_empty_tree_says_not_testable(tmp_path, capsys):
    run = tmp_path / "broken"
    run.mkdir()
    (run / "config.json").write_text("{not json")
    html = report.main([str(tmp_path), "--n-resamples", "50"])
    assert str(html) in capsys.readouterr().out
    md = (tmp_path / "report.md").read_text()
    assert html.exists() and "bad-config" in md
    assert all(h.endswith(NOT_TESTABLE) for h in md.splitlines() if h.startswith("### ") and "Learning curves" not in h)
    assert "Scale: no evaluated run on the paper's envs" in md and "Not testable here: " in md
    with pytest.raises(ValueError, match="not a directory"):
        report.collect_runs(tmp_path / "missing")


def test_mlp_frequently_best_means_at_least_half_the_envs():
    means = {("Hopper-v4", "mlp", "none"): 300.0, ("Hopper-v4", "gru", "none"): 100.0,
             ("HalfCheetah-v4", "mlp", "none"): 100.0, ("HalfCheetah-v4", "gru", "none"): 300.0}
    assert _verdicts(_eval_frame(means))[TITLE_MLP_FULL] == SUPPORTED  # ahead on 1 of 2 envs
    means[("Hopper-v4", "mlp", "none")] = 50.0
    assert _verdicts(_eval_frame(means))[TITLE_MLP_FULL] == CONTRADICTED  # behind on both


def test_transformer_strongest_on_halfcheetah():
    means = {("HalfCheetah-v4", "transformer", "none"): 300.0, ("HalfCheetah-v4", "mlp", "none"): 200.0,
             ("Hopper-v4", "transformer", "none"): 100.0, ("Hopper-v4", "mlp", "none"): 200.0}
    assert _verdicts(_eval_frame(means))[TITLE_CHEETAH] == SUPPORTED  # Hopper does not count
    means[("HalfCheetah-v4", "mlp", "none")] = 400.0
    assert _verdicts(_eval_frame(means))[TITLE_CHEETAH] == CONTRADICTED
    claim = _claims(_eval_frame({("Hopper-v4", "mlp", "none"): 1.0}))[TITLE_CHEETAH]
    assert claim.verdict == NOT_TESTABLE and "HalfCheetah" in claim.needs


def test_latent_memory_models_have_heavier_tails_absolute_and_relative_apart():
    means = {(env, enc, "paper"): 200.0 for env in ENVS for enc in ("gru", "lru", "mlp", "transformer")}
    heavy = {key for key in means if key[1] in ("gru", "lru")}
    verdicts = _verdicts(_eval_frame(means, tails=heavy))
    assert verdicts[TITLE_TAILS_P10] == SUPPORTED and verdicts[TITLE_TAILS_RATIO] == SUPPORTED
    light = {key for key in means if key[1] in ("mlp", "transformer")}
    verdicts = _verdicts(_eval_frame(means, tails=light))
    assert verdicts[TITLE_TAILS_P10] == CONTRADICTED and verdicts[TITLE_TAILS_RATIO] == CONTRADICTED
    # Same shape, lower level: the latent models' P10 is lower (heavier in return units), their P10 / median
    # the same. The two readings are judged separately.
    lower = {key: (100.0 if key[1] in ("gru", "lru") else m) for key, m in means.items()}
    verdicts = _verdicts(_eval_frame(lower, tails=set(lower)))
    assert verdicts[TITLE_TAILS_P10] == SUPPORTED and verdicts[TITLE_TAILS_RATIO] != SUPPORTED
    no_latent = {key: m for key, m in means.items() if key[1] in ("mlp", "transformer")}
    assert _verdicts(_eval_frame(no_latent))[TITLE_TAILS_P10] == NOT_TESTABLE


def test_ant_is_the_hardest_env():
    means = {}
    for enc in ("mlp", "gru"):
        means.update({("Ant-v4", enc, "none"): 1000.0, ("Ant-v4", enc, "paper"): 300.0,  # retention 0.3
                      ("Hopper-v4", enc, "none"): 1000.0, ("Hopper-v4", enc, "paper"): 800.0})  # 0.8
    assert _verdicts(_eval_frame(means))[TITLE_ANT] == SUPPORTED
    for enc in ("mlp", "gru"):
        means[("Ant-v4", enc, "paper")], means[("Hopper-v4", enc, "paper")] = 800.0, 300.0
    assert _verdicts(_eval_frame(means))[TITLE_ANT] == CONTRADICTED
    only_ant = {key: m for key, m in means.items() if key[0] == "Ant-v4"}
    assert _verdicts(_eval_frame(only_ant))[TITLE_ANT] == NOT_TESTABLE


def test_report_command_honours_n_resamples_and_prints_the_verdicts(tmp_path, monkeypatch, capsys):
    rng = np.random.default_rng(2)
    for enc in ("mlp", "gru"):
        for cond in CONDITIONS:
            _write_run(tmp_path / f"{enc}-{cond}", "Hopper-v4", enc, cond, rng)
    seen = []
    from sensorppo.analysis.stats import comparisons, estimates

    check = estimates._check_common  # every bootstrap in sensorppo.analysis.stats passes its count through here

    def spy(confidence, n_resamples):
        seen.append(n_resamples)
        check(confidence, n_resamples)

    monkeypatch.setattr(estimates, "_check_common", spy)
    monkeypatch.setattr(comparisons, "_check_common", spy)
    assert cli._report([str(tmp_path), "--n-resamples", "37"]) == 0
    assert seen and set(seen) == {37}
    printed = capsys.readouterr().out.splitlines()
    assert printed[0].startswith("Scale: ") and printed[-1].startswith("report: ")
    assert any(line.strip().startswith(tuple(VERDICTS)) and TITLE_MLP_FULL in line for line in printed)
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


def test_one_seed_in_two_run_directories_is_an_error_naming_both(tmp_path):
    rng = np.random.default_rng(4)
    _write_run(tmp_path / "a" / "mlp-none", "Hopper-v4", "mlp", "none", rng)
    _write_run(tmp_path / "b" / "mlp-none", "Hopper-v4", "mlp", "none", rng)  # seeds 1, 2 again
    with pytest.raises(ValueError, match=r"seed 1: in a/mlp-none and b/mlp-none"):
        report.write_report(tmp_path, n_resamples=20)


def test_one_seed_per_run_directory_pools_as_distinct_seeds(tmp_path):
    # As grids run the Transformer: seeds-1-1, seeds-2-2, ... each hold one seed of the same agent.
    rng = np.random.default_rng(5)
    for seed in (1, 2, 3):
        run = tmp_path / f"seeds-{seed}-{seed}"
        _write_run(run, "Hopper-v4", "transformer", "none", rng)
        cfg = json.loads((run / "config.json").read_text())
        (run / "config.json").write_text(json.dumps({**cfg, "seed": seed, "num_seeds": 1}))
        df = pd.read_csv(run / "eval.csv")
        df[df["seed"] == 1].assign(seed=seed).to_csv(run / "eval.csv", index=False)
    report.write_report(tmp_path, n_resamples=20)
    summary = pd.read_csv(tmp_path / "tables" / "evaluation.csv")
    assert set(summary["n_seeds"]) == {3}
    assert "3 of its 8 seeds, 1 of its 4 envs" in (tmp_path / "report.md").read_text()


def test_scale_line_against_the_papers_design():
    assert scale_line([10_240] * 4, [2, 2, 2, 2], {"Hopper-v4"}) == (
        "Scale: 1% of the paper's training length (10,240 of 1,000,000 steps), 2 of its 8 seeds, 1 of its 4 "
        "envs — verdicts describe these runs.")
    assert scale_line([100_000, 200_000], [1, 4], {"Hopper-v4", "Ant-v4"}).startswith(
        "Scale: 10%–20% of the paper's training length (100,000–200,000 of 1,000,000 steps), 1–4 of its 8 seeds, "
        "2 of its 4 envs")


def test_retention_of_full_trained_agents_under_every_condition_they_were_evaluated_under():
    """Agents trained under none, evaluated under paper and paper+unannounced (no agent trained under either):
    both retentions are in the table, paired with the same agents' full returns."""
    from sensorppo.analysis.tables import retention_table

    full = _eval_frame({("Hopper-v4", "mlp", "none"): 1000.0}, seed_sd=20.0)
    rows = []
    for cond, factor in (("paper", 0.5), ("paper+unannounced", 0.3)):
        part = full.copy()
        part["eval_failure"], part["return"] = cond, part["return"] * factor
        rows.append(part)
    table = retention_table(pd.concat([full, *rows]), n_resamples=300)
    got = {r.condition: r for r in table.itertuples() if r.trained == "full"}
    assert set(got) == {"paper", "paper+unannounced"}
    assert abs(got["paper"].estimate - 0.5) < 0.01 and abs(got["paper+unannounced"].estimate - 0.3) < 0.01
    assert got["paper"].high - got["paper"].low < 0.02  # paired: the same seeds' draws in both cells


@pytest.mark.parametrize(("unannounced", "verdict"), [(0.3, CONTRADICTED), (0.7, SUPPORTED)])
def test_mask_input_difference_is_paired_and_judged_against_zero(unannounced, verdict):
    """Agents trained under none lose half their return under paper; fed the mask as all ones they keep 0.3
    (they use the bits: contradicted) or 0.7 (the 0 bits hurt them: supported). The difference is paired,
    so seeds that differ a lot from each other still give a narrow interval."""
    from sensorppo.analysis.claims_paired import KEY_MASK, paired_table
    from sensorppo.analysis.tables import cell_resampler

    full = _eval_frame({("Hopper-v4", "gru", "none"): 1000.0}, seed_sd=200.0)
    rows = [full]
    for cond, factor in (("paper", 0.5), ("paper+unannounced", unannounced)):
        part = full.copy()
        part["eval_failure"], part["return"] = cond, part["return"] * factor
        rows.append(part)
    df = pd.concat(rows)
    rs = cell_resampler(df, 300)
    table = paired_table({c.key: c for c in check_claims(df, resampler=rs)}[KEY_MASK], rs)
    assert len(table) == 1
    row = table.iloc[0]
    assert (row.trained, row.condition, row.baseline) == ("none", "paper+unannounced", "paper")
    assert abs(row.retention_baseline - 0.5) < 0.01 and abs(row.retention_condition - unannounced) < 0.01
    assert abs(row.estimate - (unannounced - 0.5)) < 0.01 and row.high - row.low < 0.05  # per seed: paired
    assert abs(row.pooled_difference - (unannounced - 0.5)) < 0.01  # the pooled-median ratios, beside
    assert row.verdict == verdict
    assert (row.seeds_higher, row.n_seeds) == ((5, 5) if unannounced > 0.5 else (0, 5))


def test_report_has_the_mask_input_section_only_when_agents_were_evaluated_both_ways(tree):
    report.write_report(tree, n_resamples=100)
    assert "## Mask input" not in (tree / "report.md").read_text()
    run = tree / "Hopper-v4" / "gru-none"  # evaluated under none and paper (0.6 of none) by the fixture
    df = pd.read_csv(run / "eval.csv")
    hidden = df[df.eval_failure == "none"].assign(eval_failure="paper+unannounced")
    hidden["return"] *= 0.8
    pd.concat([df, hidden]).to_csv(run / "eval.csv", index=False)
    report.write_report(tree, n_resamples=100)
    md = (tree / "report.md").read_text()
    section = md.split("## Mask input: failures announced or unannounced", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| Hopper-v4 |")]
    assert len(rows) == 1 and rows[0].startswith("| Hopper-v4 | gru | none | paper+unannounced |")
    table = pd.read_csv(tree / "tables" / "mask_input.csv")
    assert abs(table["retention_condition"].iloc[0] - 0.8) < 0.02
    assert abs(table["retention_baseline"].iloc[0] - 0.6) < 0.05
    assert md.index("## Retention") < md.index("## Mask input") < md.index("## Probability of improvement")


def test_training_curves_leave_out_runs_still_training_beside_finished_ones(tmp_path):
    """A cell with a finished run draws only finished runs (a running one's seeds would end early and
    step the median where they stop); a cell with no finished run still draws what it has."""
    rng = np.random.default_rng(5)
    root = tmp_path / "runs"
    _write_run(root / "mlp-a", "Hopper-v4", "mlp", "paper", rng)
    _write_run(root / "mlp-b", "Hopper-v4", "mlp", "paper", rng, state="running", iterations=4, with_eval=False)
    _write_run(root / "gru-a", "Hopper-v4", "gru", "paper", rng, state="running", iterations=6, with_eval=False)
    records = report.collect_runs(root)
    kept = report.build.curve_metrics(records)
    names = {r.name for r in records if any(r.metrics is m for m in kept)}
    assert names == {"mlp-a", "gru-a"}
    report.write_report(root, n_resamples=20)
    curves = pd.read_csv(root / "tables" / "learning_curves.csv").set_index("encoder")
    assert curves.loc["mlp", "seeds"] == 2  # mlp-a's two seeds, not mlp-b's
    text = (root / "report.md").read_text()
    assert "leave out 1 run still training beside finished runs of their cell: mlp-b" in text
