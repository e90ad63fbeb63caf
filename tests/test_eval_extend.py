"""Evaluating a condition eval.csv already holds: more episodes extend it (the first ones unchanged), fewer
or other settings need --replace, a trace never replaces rows; progress on stderr; the summary names only
the conditions asked for."""

from __future__ import annotations

import io
from pathlib import Path

import pandas as pd
import pytest

from sensorppo.analysis.eval_update import EvalProgress
from sensorppo.analysis.evaluate import evaluate_run
from sensorppo.cli import main
from sensorppo.config import TrainConfig
from sensorppo.train import train


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    cfg = TrainConfig(env="Pendulum-v1", failure="paper", seed=1, num_seeds=2, total_steps=128, num_steps=64,
                      num_minibatches=2, update_epochs=1, run_dir=str(tmp_path_factory.mktemp("ev") / "run"),
                      progress=False, tensorboard=False)
    return train(cfg)


@pytest.fixture
def run(trained, tmp_path) -> Path:
    import shutil

    shutil.copytree(trained, tmp_path / "run")
    return tmp_path / "run"


def _rows(run: Path, label: str) -> list[str]:
    lines = (run / "eval.csv").read_text().splitlines()
    return [line for line in lines[1:] if line.split(",")[3] == label]


def test_more_episodes_extend_a_condition_and_keep_its_first_rows(run, capsys):
    evaluate_run(run, ["paper"], episodes=3)
    first = _rows(run, "paper")
    table = evaluate_run(run, ["paper"], episodes=5)
    assert "extending paper from 3 to 5 episodes per seed" in capsys.readouterr().err
    rows = _rows(run, "paper")
    assert len(rows) == 10 and [r for r in rows if int(r.split(",")[5]) < 3] == first  # the same text
    # The extension is what a 5-episode evaluation gives at once (common random numbers hold).
    fresh = run.parent / "fresh"
    import shutil

    shutil.copytree(run, fresh)
    (fresh / "eval.csv").unlink()
    once = evaluate_run(fresh, ["paper"], episodes=5).sort_values(["seed", "episode"])
    pd.testing.assert_series_equal(table.sort_values(["seed", "episode"])["return"].reset_index(drop=True),
                                   once["return"].reset_index(drop=True), rtol=1e-9)


def test_fewer_episodes_are_refused_before_any_episode_and_replace_says_what_it_replaces(run, capsys):
    assert main(["evaluate", str(run), "--failure", "paper", "--episodes", "4"]) == 0
    before = (run / "eval.csv").read_bytes()
    assert main(["evaluate", str(run), "--failure", "paper", "none", "--episodes", "2"]) == 2
    err = capsys.readouterr().err
    assert "paper holds 4 episodes per seed, more than the 2 asked" in err and "--replace" in err
    assert (run / "eval.csv").read_bytes() == before  # not even the new condition was played
    assert main(["evaluate", str(run), "--failure", "paper", "--episodes", "2", "--replace"]) == 0
    assert "replacing paper: its 8 rows (4 episodes per seed) with 2 episodes per seed" in capsys.readouterr().err
    assert len(_rows(run, "paper")) == 4


def test_as_many_episodes_keep_the_condition_and_other_settings_are_caught(run, capsys):
    evaluate_run(run, ["paper"], episodes=2)
    before = (run / "eval.csv").read_bytes()
    evaluate_run(run, ["paper"], episodes=2)
    assert "already holds 2 episodes per seed, kept" in capsys.readouterr().err
    with pytest.raises(ValueError, match=r"played again gives return .* another model, --eval-seed"):
        evaluate_run(run, ["paper"], episodes=3, eval_seed=7)
    assert (run / "eval.csv").read_bytes() == before


def test_a_trace_or_video_alone_never_replaces_a_conditions_rows(run, capsys):
    evaluate_run(run, ["paper"], episodes=4)
    before = (run / "eval.csv").read_bytes()
    assert main(["evaluate", str(run), "--failure", "paper", "--episodes", "1", "--trace"]) == 0
    out = capsys.readouterr()
    assert "its 8 rows (4 episodes per seed) kept; one episode played for the trace" in out.err
    assert (run / "eval.csv").read_bytes() == before and (run / "traces" / "paper.npz").is_file()
    assert "       4" in out.out  # the summary shows the stored condition, 4 episodes per seed


def test_the_summary_names_only_the_conditions_asked_for(run, capsys):
    evaluate_run(run, ["none"], episodes=1)
    capsys.readouterr()
    assert main(["evaluate", str(run), "--failure", "paper", "--episodes", "1"]) == 0
    out = capsys.readouterr().out
    assert "paper" in out and "none" not in out
    assert set(pd.read_csv(run / "eval.csv").eval_failure) == {"none", "paper"}  # the file keeps both


def test_progress_goes_to_stderr_and_is_quiet_off_a_terminal(run, capsys):
    evaluate_run(run, ["paper"], episodes=2, progress=True)
    err = capsys.readouterr().err
    assert "evaluate: paper (1/1) 2/2 episodes per seed" in err and "left" in err
    assert main(["evaluate", str(run), "--failure", "none", "--episodes", "1"]) == 0  # stderr is no terminal
    assert "episodes per seed," not in capsys.readouterr().err
    stream = io.StringIO()
    bar = EvalProgress(total_episodes=20, n_conditions=2, stream=stream, interval=0)
    bar.begin("paper", 5, 2)
    bar.update(4)
    assert "paper (1/2) 2/5 episodes per seed" in stream.getvalue() and "left" in stream.getvalue()
