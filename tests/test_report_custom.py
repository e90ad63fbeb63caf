"""The report on a study of its own: a custom env with negative rewards, a reference policy, one-seed cells."""

import json

import numpy as np
import pandas as pd
import pytest

from sensorppo.analysis import figures, report
from sensorppo.analysis.names import condition_title, is_paper_env, short_condition
from sensorppo.analysis.reference import REFERENCE_FILE, random_actions
from sensorppo.analysis.report.claims import scale_line
from sensorppo.analysis.report.missing import env_flags
from sensorppo.analysis.report.retention import interval_text
from sensorppo.config import TrainConfig

ENV = "my_arm_env:Arm-v0"
IMPORTS = ("my_arm_helpers",)
KWARGS = {"links": 2, "mode": "long"}
LABEL = 'Arm-v0 {"links": 2, "mode": "long"}'
BASE = {"mlp": -300.0, "gru": -200.0}  # negative rewards: every median below 0
EPISODES = 8


def _write_run(run_dir, encoder, failure, seeds=5, with_reference=True, rng=None, evals=("none", "paper")):
    rng = rng or np.random.default_rng(0)
    run_dir.mkdir(parents=True)
    cfg = TrainConfig(env=ENV, env_imports=IMPORTS, env_kwargs=dict(KWARGS), encoder=encoder, failure=failure,
                      seed=1, num_seeds=seeds, total_steps=64 * 4, num_steps=64, num_minibatches=4,
                      run_dir=str(run_dir))
    (run_dir / "config.json").write_text(json.dumps(cfg.to_dict()))
    (run_dir / "status.json").write_text(json.dumps({"state": "done", "global_step": 256, "error": None}))
    rows, ref = [], []
    for ev in evals:
        for s in cfg.seeds:
            for ep in range(EPISODES):
                base = BASE[encoder] * (1.5 if ev == "paper" else 1.0)
                rows.append({"env": ENV, "encoder": encoder, "train_failure": failure, "eval_failure": ev, "seed": s,
                             "episode": ep, "return": base + rng.normal(0, 5), "length": 100})
                ref.append({**rows[-1], "encoder": "random", "return": -900.0 + rng.normal(0, 5)})
    pd.DataFrame(rows).to_csv(run_dir / "eval.csv", index=False)
    if with_reference:
        pd.DataFrame(ref).to_csv(run_dir / REFERENCE_FILE, index=False)


@pytest.fixture
def custom_tree(tmp_path):
    rng = np.random.default_rng(3)
    root = tmp_path / "study"
    for enc in BASE:
        _write_run(root / f"{enc}-none", enc, "none", rng=rng)
        _write_run(root / f"{enc}-paper", enc, "paper", rng=rng, evals=("paper",))
    return root


def test_scale_line_counts_only_the_papers_envs():
    line = scale_line([200_000], [4], {"Hopper-v4"}, {"mlp", "lstm"}, ["Arm-v0 (2 encoders, 5 seeds, 256 steps)"])
    assert line.startswith("Scale: 20% of the paper's training length") and "1 of its 4 envs" in line
    assert "1 of its 6 encoders" in line and line.endswith("Custom envs: Arm-v0 (2 encoders, 5 seeds, 256 steps).")
    only = scale_line([], [], set(), None, ["Arm-v0 (2 encoders)"])
    assert "no evaluated run on the paper's envs" in only and "of its 4 envs" not in only
    assert is_paper_env("Hopper-v4") and not is_paper_env(LABEL) and not is_paper_env("Arm-v0")


def test_one_seed_gives_a_note_not_an_interval():
    assert interval_text(1.0, 1.0, 1.0, 1, 2) == "1.00 (one seed: no interval)"
    assert interval_text(float("nan"), 0, 0, 5) == "undefined"
    assert interval_text(2.0, float("nan"), 3.0, 5) == "2.0 [interval undefined]"
    assert interval_text(2.0, 1.0, 3.0, 5) == "2.0 [1.0, 3.0]"


def test_env_flags_reproduce_the_runs_env_arguments():
    cfg = {"env": ENV, "env_imports": list(IMPORTS), "env_kwargs": KWARGS}
    train = env_flags(cfg, train=True)
    assert train == ("--env my_arm_env:Arm-v0 --env-import my_arm_helpers --env-kwargs "
                     "'{\"links\": 2, \"mode\": \"long\"}'")
    assert env_flags(cfg, train=False) == "--env-import my_arm_helpers --env-import my_arm_env"
    assert env_flags({"env": "Hopper-v4"}, train=True) == "--env Hopper-v4"


def test_condition_file_paths_are_shortened_in_titles(monkeypatch):
    long = "/home/someone/projects/robot/conditions/very/deep/folder/arm_sensors.toml+hold"
    assert short_condition(long) == "arm_sensors.toml+hold"
    assert condition_title(long, "evaluated under") == "evaluated under partial observability (arm_sensors.toml+hold)"
    seen = {}

    def keep(fig, path):
        seen["titles"] = [ax.get_title() for ax in fig.axes]
        seen["empty"] = [ax for ax in fig.axes if ax.texts and ax.texts[0].get_text() == "no evaluation"]
        return [path]

    monkeypatch.setattr(figures, "save_figure", keep)
    rows = [{"env": env, "encoder": "mlp", "train_failure": long, "eval_failure": cond, "seed": s, "episode": e,
             "return": float(e + s)} for env, cond in (("Arm-v0", long), ("Grid-v0", "none")) for s in (1, 2)
            for e in range(4)]
    figures.violin_figure(pd.DataFrame(rows), "unused", train_failure=long)
    assert any("arm_sensors.toml+hold" in t for t in seen["titles"]) and not any("/home" in t for t in seen["titles"])
    # Arm-v0 was never evaluated under none, Grid-v0 never under the file: two empty panels, no ticks.
    assert len(seen["empty"]) == 2
    for ax in seen["empty"]:
        assert not ax.get_xticks().size and not any(t.get_visible() and t.get_text()
                                                    for t in ax.get_yticklabels())


def test_random_actions_respect_the_space():
    rngs = [np.random.default_rng(i) for i in range(3)]
    box = random_actions(rngs, False, 2, np.array([-1.0, -np.inf]), np.array([1.0, np.inf]))
    assert box.shape == (3, 2) and np.all(np.abs(box[:, 0]) <= 1.0) and np.all(np.isfinite(box))
    disc = random_actions(rngs, True, 4, None, None)
    assert disc.dtype.kind == "i" and set(disc) <= {0, 1, 2, 3}


def test_report_on_a_custom_negative_reward_env(custom_tree):
    report.write_report(custom_tree, n_resamples=200)
    md = (custom_tree / "report.md").read_text()
    scale = next(line for line in md.splitlines() if line.startswith("Scale:"))
    assert "no evaluated run on the paper's envs" in scale and f"Custom envs: {LABEL}" in scale
    assert "of its 4 envs" not in scale
    # The encoder comparison comes before the retention and the paper's claims, and judges in the family.
    assert md.index("## Encoder comparison") < md.index("## Retention") < md.index("## The paper's claims")
    assert f"### {LABEL}, full observability" in md and "| GRU − MLP |" in md
    claims = pd.read_csv(custom_tree / "tables" / "claims.csv", keep_default_na=False)
    comparison = claims[claims["key"] == "encoders"]
    assert len(comparison) == 2 and set(comparison["role"]) == {"family"}
    assert set(comparison["verdict"]) <= {"supported", "inconclusive"}
    # Paper claims without a testable case: one line, no section of their own.
    assert "Not testable here: " in md and "### Transformer scores the highest median" not in md
    assert "### UniTS underperforms" not in md
    # Negative rewards: no nan rows; the loss and the normalized retention stand in, explained.
    assert "nan" not in md.replace("nanosecond", "")
    assert "the ratio partial / full is undefined" in md
    table = pd.read_csv(custom_tree / "tables" / "retention.csv")
    matched = table[table["trained"] == "matched"]
    assert set(matched["measure"]) == {"normalized"} and (matched["loss"] > 0).all()
    assert ((matched["normalized"] > 0) & (matched["normalized"] < 1)).all()
    assert (custom_tree / "figures" / "retention.png").exists()
    assert "![Retention" in md


def test_report_without_reference_draws_the_loss(tmp_path):
    root = tmp_path / "study"
    for enc in BASE:
        _write_run(root / f"{enc}-none", enc, "none", with_reference=False, evals=("none", "paper"))
        _write_run(root / f"{enc}-paper", enc, "paper", with_reference=False, evals=("paper",))
    report.write_report(root, n_resamples=200)
    md = (root / "report.md").read_text()
    table = pd.read_csv(root / "tables" / "retention.csv")
    assert set(table["measure"]) == {"loss"} and "--reference random" in md and "nan" not in md
    assert (root / "figures" / "retention.png").exists()


def test_one_seed_cells_show_no_interval(tmp_path):
    root = tmp_path / "study"
    for enc in BASE:
        _write_run(root / f"{enc}-paper", enc, "paper", seeds=1, evals=("paper",))
    report.write_report(root, n_resamples=200)
    md = (root / "report.md").read_text()
    assert "1.00 [1.00, 1.00]" not in md and "0.00 [0.00, 0.00]" not in md
    assert "one seed in a cell: no interval" in md and "(one seed: no interval)" in md


def test_missing_runs_commands_carry_the_env_arguments(tmp_path):
    root = tmp_path / "study"
    _write_run(root / "gru-paper", "gru", "paper", evals=("paper",))
    report.write_report(root, n_resamples=200)
    missing = [line for line in (root / "report.md").read_text().splitlines() if "sensorppo train" in line]
    assert missing and all("--env my_arm_env:Arm-v0 --env-import my_arm_helpers --env-kwargs" in ln for ln in missing)
    assert all("sensorppo evaluate RUN_DIR --env-import my_arm_helpers --env-import my_arm_env" in ln
               for ln in missing)
