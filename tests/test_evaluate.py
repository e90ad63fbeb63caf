"""Evaluation: frozen training statistics, deterministic and repeatable, tidy eval.csv."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from sensorppo.checkpoint import load_run
from sensorppo.config import TrainConfig
from sensorppo.evaluate import EVAL_COLUMNS, evaluate_run, make_eval_pipeline, run_episodes
from sensorppo.train import train


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("eval")
    return train(TrainConfig(env="Hopper-v4", encoder="mlp", failure="paper", seed=1, num_seeds=2,
                             total_steps=512, num_steps=256, num_minibatches=4, update_epochs=1,
                             run_dir=str(tmp / "run"), progress=False, tensorboard=False))


def test_uses_frozen_training_statistics(run_dir):
    run = load_run(run_dir)
    pipe = make_eval_pipeline(run, "paper", eval_seed=1_000_000)
    before = {k: v.copy() for k, v in pipe.obs_rms.state_dict().items()}
    np.testing.assert_array_equal(before["mean"], run.obs_rms["mean"])  # loaded, not fresh zeros
    run_episodes(run, pipe, episodes=2)
    after = pipe.obs_rms.state_dict()
    for key in before:
        np.testing.assert_array_equal(before[key], after[key])  # never re-estimated


def test_statistics_change_the_outcome(run_dir):
    run = load_run(run_dir)
    base = run_episodes(run, make_eval_pipeline(run, "none", 7), episodes=1)
    run.obs_rms = {**run.obs_rms, "mean": run.obs_rms["mean"] + 3.0}
    shifted = run_episodes(run, make_eval_pipeline(run, "none", 7), episodes=1)
    assert base != shifted


def test_deterministic_and_repeatable(run_dir):
    a = evaluate_run(run_dir, ["none", "paper"], episodes=2)
    b = evaluate_run(run_dir, ["none", "paper"], episodes=2)
    pd.testing.assert_frame_equal(a.reset_index(drop=True), b.reset_index(drop=True))
    assert list(a.columns) == EVAL_COLUMNS
    assert set(a.eval_failure) == {"none", "paper"} and set(a.seed) == {1, 2}
    assert (a.groupby(["eval_failure", "seed"]).size() == 2).all()
    stored = pd.read_csv(run_dir / "eval.csv")
    assert len(stored) == 8  # re-evaluating a condition replaces its rows


def test_unknown_condition_rejected(run_dir):
    with pytest.raises(ValueError, match="sometimes"):
        evaluate_run(run_dir, ["sometimes"], episodes=1)
