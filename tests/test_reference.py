"""``evaluate --reference random``: a uniform random policy's return beside the run's, in reference.csv."""

from __future__ import annotations

import pandas as pd
import pytest

from sensorppo.analysis.evaluate import EVAL_COLUMNS, evaluate_run
from sensorppo.analysis.reference import REFERENCE_FILE, check_reference, read_reference
from sensorppo.config import TrainConfig
from sensorppo.train import train


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("reference")
    return train(TrainConfig(env="CartPole-v1", encoder="mlp", failure="paper", seed=1, num_seeds=2,
                             total_steps=256, num_steps=128, num_minibatches=4, update_epochs=1,
                             run_dir=str(tmp / "run"), progress=False, tensorboard=False))


def test_reference_rows_are_written_and_repeatable(run_dir):
    evaluate_run(run_dir, ["none", "paper"], episodes=3, reference="random")
    first = pd.read_csv(run_dir / REFERENCE_FILE)
    assert list(first.columns) == EVAL_COLUMNS and set(first["encoder"]) == {"random"}
    assert set(first["eval_failure"]) == {"none", "paper"} and len(first) == 2 * 2 * 3
    assert set(first["train_failure"]) == {"paper"}
    # A random policy reads no observation: the same episodes give the same returns under any condition.
    by = first.set_index(["eval_failure", "seed", "episode"])["return"]
    assert (by["none"].to_numpy() == by["paper"].to_numpy()).all()
    evaluate_run(run_dir, ["paper"], episodes=3, reference="random")  # one condition again: replaced, others kept
    again = pd.read_csv(run_dir / REFERENCE_FILE)
    assert len(again) == len(first)
    pd.testing.assert_frame_equal(again.sort_values(list(again.columns)).reset_index(drop=True),
                                  first.sort_values(list(first.columns)).reset_index(drop=True))
    rows, problem = read_reference(run_dir)
    assert problem is None and len(rows) == len(first)


def test_unknown_reference_is_refused(run_dir):
    with pytest.raises(ValueError, match="reference policies are random"):
        evaluate_run(run_dir, ["none"], episodes=1, reference="expert")
    check_reference(None)
