"""The report's inference on synthetic studies: family-wise control, the seed rule, leave-one-seed-out,
the analysis plan, and claims along training."""

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from sensorppo.analysis import report
from sensorppo.analysis.claims import KEY_MLP_FULL, KEY_TAILS_P10, KEY_TRANSFORMER, check_claims
from sensorppo.analysis.claims_paired import KEY_HOLD
from sensorppo.analysis.plan import Plan, load_plan, matches
from sensorppo.analysis.report.claims import reading
from sensorppo.analysis.verdicts import CONTRADICTED, DESCRIPTIVE, INCONCLUSIVE, SUPPORTED, combine

sys.path.insert(0, str(Path(__file__).parent))
from test_report import CONDITIONS, _write_run  # noqa: E402

SPREAD = (100.0, 110.0, 120.0, 130.0, 140.0, 150.0, 160.0, 170.0)


def _rows(env, enc, cond, centres, evaluated=None, episodes=10, run=None):
    """Eval rows: seed s centred at ``centres[s]`` (episodes a hair apart), trained under ``cond``."""
    return [{"env": env, "encoder": enc, "train_failure": cond, "eval_failure": evaluated or cond, "seed": s,
             "episode": ep, "return": c + 0.01 * ep, "run": run or f"{env}/{enc}-{cond}"}
            for s, c in enumerate(centres) for ep in range(episodes)]


def _by_key(claims):
    return {c.key: c for c in claims}


def _ten_envs(delta, n_env=10):
    """The MLP ahead of the GRU by ``delta`` on the first env, level with it on the others."""
    rows = []
    for e in range(n_env):
        env = f"Env{e}-v0"
        rows += _rows(env, "mlp", "none", [c + (delta if e == 0 else 0.0) for c in SPREAD])
        rows += _rows(env, "gru", "none", SPREAD)
    return pd.DataFrame(rows)


def test_a_marginal_effect_among_ten_cases_does_not_survive_holm():
    # The family is the claim's ten cases (by default the encoder comparison of these custom envs would join it).
    ten = Plan(family=(KEY_MLP_FULL,))
    claim = _by_key(check_claims(_ten_envs(40.0), n_resamples=2000, plan=ten))[KEY_MLP_FULL]
    first = claim.cases[0].effect
    assert first.low > 0 and 0.005 < first.p < 0.05  # the unadjusted interval excludes 0 ...
    assert first.raw_verdict == SUPPORTED  # ... so before correction it is supported
    assert first.p_adjusted == pytest.approx(min(1.0, 10 * first.p))  # the smallest of 10 p-values, x 10
    assert first.verdict == INCONCLUSIVE  # after Holm over the ten cases it is not
    assert "does not survive the family's correction" in reading(first)
    assert all(c.effect.verdict == INCONCLUSIVE for c in claim.cases)
    # Alone (a family of one) the same effect is supported.
    alone = _by_key(check_claims(_ten_envs(40.0, n_env=1), n_resamples=2000, plan=ten))[KEY_MLP_FULL]
    assert alone.cases[0].effect.verdict == SUPPORTED and alone.verdict == SUPPORTED


def test_one_case_among_k_does_not_contradict_an_every_claim_uncorrected():
    # "Transformer best on every env": level with the MLP on nine envs, trailing it marginally on one. Uncorrected,
    # that one case would contradict the claim; after Holm over the ten cases it decides nothing. (Were the
    # nine others all decisive, Holm would test the last at the full alpha: it is a step-down method.)
    rows = []
    for e in range(10):
        env = f"Env{e}-v0"
        lead = -40.0 if e == 0 else 0.0
        rows += _rows(env, "transformer", "paper", [c + lead for c in SPREAD])
        rows += _rows(env, "mlp", "paper", SPREAD)
    claim = _by_key(check_claims(pd.DataFrame(rows), n_resamples=2000))[KEY_TRANSFORMER]
    trailing = claim.cases[0].effect
    assert trailing.raw_verdict == CONTRADICTED and trailing.verdict == INCONCLUSIVE
    assert combine([c.effect.raw_verdict for c in claim.cases]) == CONTRADICTED  # what the raw verdicts said
    assert claim.verdict == INCONCLUSIVE  # combine() counts the adjusted verdicts


@pytest.mark.parametrize(("seeds", "verdict"), [(4, INCONCLUSIVE), (5, SUPPORTED)])
def test_a_huge_effect_needs_five_seeds_per_cell(seeds, verdict):
    rows = _rows("Hopper-v4", "transformer", "paper", [1000.0 + 10 * s for s in range(seeds)])
    rows += _rows("Hopper-v4", "mlp", "paper", [100.0 + 10 * s for s in range(8)])
    claim = _by_key(check_claims(pd.DataFrame(rows), n_resamples=500))[KEY_TRANSFORMER]
    e = claim.cases[0].effect
    assert e.estimate > 800 and e.low > 800 and e.p == 0.0  # no resample comes near the null
    assert e.verdict == verdict and claim.verdict == verdict
    if seeds < 5:
        assert e.too_few_seeds and "fewer than 5 seeds in Transformer 4" in reading(e)


def _hold_frame(differences, full=1000.0, zero=500.0):
    """Agents trained under none: each seed's retention under paper+hold minus under paper = ``differences``."""
    rows = []
    for cond, centres in (("none", [full] * len(differences)), ("paper", [zero] * len(differences)),
                          ("paper+hold", [zero + full * d for d in differences])):
        rows += _rows("Hopper-v4", "gru", "none", centres, evaluated=cond, run="gru-none")
    return pd.DataFrame(rows)


def test_leave_one_seed_out_flips_a_verdict_that_hangs_on_one_seed():
    # Seven seeds: holding helps six by 0.1 of their return and hurts one. The median over a resample of 7
    # seeds falls to 0 only when 4 draws hit the hurting seed (p ~ 0.02); without one helping seed, 3 of 6
    # draws suffice (p ~ 0.12): the verdict stands on each helping seed.
    claim = _by_key(check_claims(_hold_frame([0.1] * 6 + [-0.1]), n_resamples=2000))[KEY_HOLD]
    (case,) = claim.cases
    e = case.effect
    assert e.verdict == SUPPORTED and e.p < 0.05
    assert e.stability.drops == 7 and not e.stability.survives
    changed = {label for label, _, _ in e.stability.changed}
    assert changed == {f"gru-none seed {s}" for s in range(6)}  # the hurting seed's drop leaves it standing
    assert all(v == INCONCLUSIVE and p >= 0.05 for _, v, p in e.stability.changed)
    assert "changes without 6 of 7 seeds" in e.stability.format()
    steady = _by_key(check_claims(_hold_frame([0.1] * 7), n_resamples=2000))[KEY_HOLD].cases[0].effect
    assert steady.verdict == SUPPORTED and steady.stability.survives and steady.stability.format() == (
        "survives every drop (7)")


def test_best_other_cases_carry_the_exact_permutation_test_and_tails_use_bca():
    rows = []
    for enc, shift in (("transformer", -50.0), ("mlp", 0.0), ("gru", 10.0)):
        rows += _rows("Hopper-v4", enc, "paper", [c + shift for c in SPREAD])
    claims = _by_key(check_claims(pd.DataFrame(rows), n_resamples=500))
    best = claims[KEY_TRANSFORMER].cases[0].effect
    assert best.permutation.exact and best.permutation.n == 12_870  # all splits of 8 + 8 seeds
    assert "(GRU on the points)" in best.what
    against = _by_key(check_claims(pd.DataFrame(rows), n_resamples=500))["transformer-vs-each"]
    assert [c.name for c in against.cases] == ["Hopper-v4: Transformer − MLP", "Hopper-v4: Transformer − GRU"]
    assert all(c.effect.role == DESCRIPTIVE and c.effect.verdict == DESCRIPTIVE for c in against.cases)
    tail = claims[KEY_TAILS_P10].cases[0].effect
    assert tail.interval == "BCa" and np.isfinite(tail.percentile_low) and np.isfinite(tail.low)


def test_a_plan_declares_a_primary_effect_at_full_alpha_and_holm_over_the_rest(tmp_path):
    df = _ten_envs(40.0)
    primary = Plan(primary="mlp-best-full/none/Env0-v0", family=["mlp-best-full"], source="test")
    first = _by_key(check_claims(df, n_resamples=2000, plan=primary))[KEY_MLP_FULL].cases[0].effect
    assert first.role == "primary" and first.p_adjusted == first.p and first.verdict == SUPPORTED
    descriptive = Plan(descriptive=("mlp-best-full/*/Env0-v0",))
    claim = _by_key(check_claims(df, n_resamples=2000, plan=descriptive))[KEY_MLP_FULL]
    assert claim.cases[0].effect.verdict == DESCRIPTIVE and all(c.effect.role == "family" for c in claim.cases[1:])
    assert matches("transformer-best/paper", "transformer-best", "paper", "Hopper-v4")
    assert not matches("transformer-best/none", "transformer-best", "paper", "Hopper-v4")
    # analysis.toml beside the runs; a setting the plan does not know is an error naming the file.
    assert load_plan(tmp_path) == Plan()
    (tmp_path / "analysis.toml").write_text('[analysis]\nprimary = "transformer-best/paper/Hopper-v4"\n'
                                            'alpha = 0.01\ndescriptive = ["tails-*"]\nn_resamples = 10000\n')
    plan = load_plan(tmp_path)
    assert (plan.primary, plan.alpha, plan.descriptive, plan.n_resamples, plan.source) == (
        "transformer-best/paper/Hopper-v4", 0.01, ("tails-*",), 10000, "analysis.toml")
    (tmp_path / "analysis.toml").write_text("[analysis]\nalpah = 0.05\n")
    with pytest.raises(ValueError, match=r"analysis.toml: unknown analysis setting\(s\) \['alpah'\]"):
        load_plan(tmp_path)
    (tmp_path / "analysis.toml").write_text("[analysis]\ndecisive_seeds = 1\n")
    with pytest.raises(ValueError, match="decisive_seeds must be an integer in"):
        load_plan(tmp_path)


def _snapshot_tree(root, rng):
    """MLP and GRU under none and paper, each run with its final eval.csv and an eval-at-300.csv."""
    for enc in ("mlp", "gru"):
        for cond in CONDITIONS:
            run = root / f"{enc}-{cond}"
            _write_run(run, "Hopper-v4", enc, cond, rng)
            early = pd.read_csv(run / "eval.csv")
            early["return"] = early["return"] * 0.5
            early.to_csv(run / "eval-at-300.csv", index=False)


def test_report_judges_every_claim_at_each_training_length(tmp_path):
    rng = np.random.default_rng(7)
    _snapshot_tree(tmp_path, rng)
    (tmp_path / "analysis.toml").write_text('preregistration = "PREREGISTRATION.md"\ndecisive_seeds = 2\n')
    report.write_report(tmp_path, n_resamples=100)
    table = pd.read_csv(tmp_path / "tables" / "claims_by_length.csv")
    assert set(table["steps"]) == {300, 768}  # eval-at-300.csv and eval.csv (the run's global_step)
    for column in ("claim", "case", "steps", "verdict", "effect", "low", "high", "p", "p_adjusted"):
        assert column in table.columns
    mlp = table[(table["key"] == "all-lose") & (table["case"] == "Hopper-v4 MLP")].set_index("steps")
    assert mlp.loc[768, "estimate"] == pytest.approx(0.6, abs=0.05)  # paper = 0.6 x none at both lengths
    assert mlp.loc[300, "estimate"] == pytest.approx(0.6, abs=0.05)
    assert (tmp_path / "figures" / "claims_by_length.png").stat().st_size > 0
    curves = pd.read_csv(tmp_path / "tables" / "learning_curves.csv")
    assert len(curves) == 4 and set(curves["reading"].str.split(" ").str[0]) <= {"still", "falling", "flat",
                                                                                 "undecided"}
    md = (tmp_path / "report.md").read_text()
    assert "## Claims along training" in md and "### Learning curves: has training flattened?" in md
    assert "plan: analysis.toml, following PREREGISTRATION.md" in md
    assert "2 bootstrap resamples" not in md and "100 bootstrap resamples" in md


def test_a_damaged_snapshot_evaluation_leaves_its_run_out(tmp_path):
    rng = np.random.default_rng(8)
    _snapshot_tree(tmp_path, rng)
    (tmp_path / "mlp-none" / "eval-at-300.csv").write_text("env,encoder\nbroken")
    (tmp_path / "mlp-none" / "eval-at-x.csv").write_text("not a snapshot name: ignored")
    (rec,) = [r for r in report.collect_runs(tmp_path) if r.name == "mlp-none"]
    assert rec.state == "bad-data" and rec.eval is None and rec.evals_at == {}
    (good,) = [r for r in report.collect_runs(tmp_path) if r.name == "gru-none"]
    assert set(good.evals_at) == {300} and good.final_step == 768
    assert json.loads((tmp_path / "gru-none" / "status.json").read_text())["global_step"] == 768
