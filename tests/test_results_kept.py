"""Results are never thrown away: a damaged eval.csv is left as it is (never rewritten: a torn row is damage,
not a number) and the new episodes go beside it, a bad
cell leaves its run out of the report with a note naming file, row and column, and a report is written
whole or not at all."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pandas as pd
import pytest

import sensorppo.analysis.report as report
from sensorppo.analysis.evaluate import evaluate_run
from sensorppo.analysis.report import collect_runs, write_report
from sensorppo.config import TrainConfig
from sensorppo.train import train


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    """Two finished runs (mlp, seeds 1 and 2), evaluated under none."""
    root = tmp_path_factory.mktemp("kept")
    for seed in (1, 2):
        run = train(TrainConfig(env="Pendulum-v1", encoder="mlp", failure="paper", seed=seed, num_seeds=1,
                                total_steps=128, num_steps=64, num_minibatches=2, update_epochs=1,
                                run_dir=str(root / f"mlp-{seed}"), progress=False, tensorboard=False))
        evaluate_run(run, ["none"], episodes=2)
    return root


def _copy(runs: Path, tmp_path: Path) -> Path:
    shutil.copytree(runs, tmp_path / "runs")
    return tmp_path / "runs"


@pytest.mark.parametrize(("damage", "problem"), [
    (b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe", "cannot be read as CSV"),
    (b"", "is empty"),
    (b"a,b\n1,2\n", "lacks the columns"),
    (None, "row 2 (line 3), column 'return': 'oops' is not a number"),
    ("torn", "does not end with a newline"),
    ("empty-return", "row 2 (line 3), column 'return': the cell is empty"),
    ("half-seed", "row 1 (line 2), column 'seed': '1.5' is not an integer"),
    ("nan-return", "row 1 (line 2), column 'return': 'nan' is not a finite number"),
])
def test_a_damaged_eval_csv_loses_no_episode(tmp_path, runs, damage, problem):
    run = _copy(runs, tmp_path) / "mlp-1"
    path = run / "eval.csv"
    if not isinstance(damage, bytes):
        lines = path.read_text().splitlines()
        row = 2 if damage in (None, "empty-return") else 1
        cells = lines[row].split(",")
        if damage == "torn":  # a write cut short: the last return loses its tail and the newline
            damage = ("\n".join(lines)[: -len(cells[6]) + 1]).encode()
        else:
            if damage == "half-seed":
                cells[4] = "1.5"
            else:
                cells[6] = {None: "oops", "empty-return": "", "nan-return": "nan"}[damage]
            lines[row] = ",".join(cells)
            damage = ("\n".join(lines) + "\n").encode()
    path.write_bytes(damage)
    expected = rf"{re.escape(str(path))}.*{re.escape(problem)}.*left it as it is.*eval.csv.new-"
    with pytest.warns(RuntimeWarning, match=expected) as caught:
        table = evaluate_run(run, ["paper"], episodes=2)
    assert len(caught) == 1
    assert path.read_bytes() == damage  # the damaged file, byte for byte: never rewritten in place
    beside = list(run.glob("eval.csv.new-*"))
    assert len(beside) == 1
    saved = pd.read_csv(beside[0])
    assert len(saved) == len(table) == 2 and set(saved.eval_failure) == {"paper"}  # every new episode


def test_a_healthy_eval_csv_is_merged(tmp_path, runs):
    run = _copy(runs, tmp_path) / "mlp-1"
    evaluate_run(run, ["paper"], episodes=2)
    saved = pd.read_csv(run / "eval.csv")
    assert sorted(set(saved.eval_failure)) == ["none", "paper"] and not list(run.glob("eval.csv.damaged-*"))


@pytest.mark.parametrize(("file", "column", "row"), [("eval.csv", "return", 2), ("metrics.csv", "episodic_return", 1)])
def test_a_bad_cell_leaves_its_run_out_of_the_report(tmp_path, runs, file, column, row):
    root = _copy(runs, tmp_path)
    path = root / "mlp-2" / file
    df = pd.read_csv(path)
    df[column] = df[column].astype(object)
    df.loc[row - 1, column] = "n/a?"
    df.to_csv(path, index=False)
    html = write_report(root, n_resamples=20)
    assert html == root / "report.html" and html.exists()
    records = {r.name: r for r in collect_runs(root)}
    bad = records["mlp-2"]
    assert bad.state == "bad-data" and bad.eval is None and bad.metrics is None
    assert f"row {row} (line {row + 1}), column '{column}': 'n/a?' is not a number" in bad.error
    assert str(path) in bad.error
    assert records["mlp-1"].eval is not None
    assert f"{file} row {row}" in (root / "report.md").read_text()


def test_a_report_that_fails_leaves_the_previous_one(tmp_path, runs, monkeypatch):
    root = _copy(runs, tmp_path)
    write_report(root, n_resamples=20)
    before = {p: p.read_bytes() for p in root.rglob("*") if p.is_file() and "mlp-" not in str(p)}
    (root / "mlp-2" / "eval.csv").unlink()  # the next report would differ (one run not evaluated)

    def broken(*args, **kwargs):
        raise RuntimeError("disk full while rendering")

    monkeypatch.setattr(report.build, "render_html", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        write_report(root, n_resamples=20)
    after = {p: p.read_bytes() for p in root.rglob("*") if p.is_file() and "mlp-" not in str(p)}
    assert after == before and not list(root.glob(".staging-*"))


def test_publish_cleanup_removes_only_its_own_staging_directory(tmp_path):
    """publish() deletes its staging directory (made by mkdtemp inside the target) with whatever the build
    left there, and nothing else: a symlink the build left pointing outside is removed as a link, the
    directory it points at and its files stay, and so do the target's other files."""
    from sensorppo.rundir import publish

    outside = tmp_path / "user-data"
    outside.mkdir()
    (outside / "keep.txt").write_text("mine")
    target = tmp_path / "report"
    target.mkdir()
    (target / "notes.txt").write_text("also mine")

    def build(staging: Path) -> None:
        (staging / "out.md").write_text("new")
        (staging / "link").symlink_to(outside, target_is_directory=True)

    publish(target, ["out.md"], build)
    assert (outside / "keep.txt").read_text() == "mine" and (target / "notes.txt").read_text() == "also mine"
    assert (target / "out.md").read_text() == "new" and not list(target.glob(".staging-*"))
