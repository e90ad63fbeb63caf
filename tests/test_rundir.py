"""The run directory: nothing deletes what sensorppo did not write, --resume and retries do what they say,
record files are written atomically and read with errors naming file and key, export never overwrites a run."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
from pathlib import Path

import pytest

import sensorppo.train as train_module
from sensorppo import rundir
from sensorppo.cli import main
from sensorppo.config import TrainConfig
from sensorppo.train import train

FLAGS = ["--env", "Pendulum-v1", "--seed", "1", "--num-seeds", "1", "--total-steps", "128", "--num-steps", "64",
         "--num-minibatches", "2", "--update-epochs", "1", "--checkpoint-every", "1", "--no-progress",
         "--no-tensorboard"]


def _cfg(run_dir: Path, **kw) -> TrainConfig:
    base = dict(env="Pendulum-v1", encoder="mlp", failure="paper", seed=1, num_seeds=1, total_steps=128,
                num_steps=64, num_minibatches=2, update_epochs=1, checkpoint_every=1, run_dir=str(run_dir),
                progress=False, tensorboard=False)
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def done(tmp_path_factory) -> Path:
    """A finished, evaluated run."""
    run = train(_cfg(tmp_path_factory.mktemp("rundir") / "done"))
    assert main(["evaluate", str(run), "--failure", "none", "--episodes", "1"]) == 0
    return run


def _copy(run: Path, tmp_path: Path, name: str = "run") -> Path:
    shutil.copytree(run, tmp_path / name)
    return tmp_path / name


def _snapshot(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
            and p.name != rundir.LOCK}


# ---------------------------------------------------------------- --force and the marker


def test_force_next_to_a_foreign_config_keeps_every_file(tmp_path, capsys):
    thesis = tmp_path / "thesis"
    (thesis / "src").mkdir(parents=True)
    (thesis / "src" / "thesis.tex").write_text("\\chapter{Results}")
    (thesis / "NOTES.md").write_text("notes")
    (thesis / "config.json").write_text(json.dumps({"latexmk": True}))
    before = _snapshot(thesis)
    assert main(["train", "--run-dir", str(thesis), "--force", *FLAGS]) == 2
    err = capsys.readouterr().err
    assert "is not a sensorppo run directory" in err and "NOTES.md" in err and "src" in err
    assert _snapshot(thesis) == before


def test_force_removes_only_sensorppo_files_and_says_which(tmp_path, done, capsys):
    run = _copy(done, tmp_path)
    (run / "NOTES.md").write_text("my notes")
    (run / "traces").mkdir()
    (run / "traces" / "keep.txt").write_text("mine too")
    capsys.readouterr()
    train(_cfg(run, gamma=0.9, force=True))
    err = capsys.readouterr().err
    assert "--force: removed sensorppo's" in err
    assert all(name in err for name in ("config.json", "eval.csv", "metrics.csv", "model.pt", "checkpoints/"))
    assert (run / "NOTES.md").read_text() == "my notes" and (run / "traces" / "keep.txt").exists()
    assert TrainConfig.load(run / "config.json").gamma == 0.9 and not (run / "eval.csv").exists()


def test_run_dirs_from_before_the_marker_are_known_by_their_exact_file_set(tmp_path, done):
    run = _copy(done, tmp_path)
    (run / rundir.MARKER).unlink()
    (run / rundir.LEGACY_LOCK).write_text("")  # the earlier grid's lock file is one of sensorppo's
    assert rundir.inspect(run).recognized
    train(_cfg(run, force=True))
    assert not (run / "eval.csv").exists() and (run / "model.pt").exists()
    (run / "draft.txt").write_text("x")
    (run / rundir.MARKER).unlink(missing_ok=True)
    with pytest.raises(rundir.RunDirError, match=r"not a sensorppo run directory.*draft.txt"):
        train(_cfg(run, force=True))
    assert (run / "model.pt").exists()


def test_results_without_a_config_are_not_overwritten(tmp_path, done, capsys):
    run = tmp_path / "orphan"
    run.mkdir()
    for name in ("eval.csv", "model.pt"):
        shutil.copy(done / name, run / name)
    before = _snapshot(run)
    assert main(["train", "--run-dir", str(run), *FLAGS]) == 2
    err = capsys.readouterr().err
    assert "holds eval.csv and model.pt but no config.json" in err
    assert _snapshot(run) == before


# ---------------------------------------------------------------- --resume and retries


def test_resume_with_nothing_to_resume_is_an_error(tmp_path, done, capsys):
    assert main(["train", "--run-dir", str(tmp_path / "new"), "--resume", *FLAGS]) == 2
    assert "holds no run to resume" in capsys.readouterr().err
    assert not (tmp_path / "new").exists()  # a refused command leaves nothing behind
    run = _copy(done, tmp_path)
    status = json.loads((run / "status.json").read_text())
    (run / "status.json").write_text(json.dumps({**status, "state": "stopped"}))
    shutil.rmtree(run / "checkpoints")
    before = _snapshot(run)
    assert main(["train", "--run-dir", str(run), "--resume", *FLAGS]) == 2
    assert "has no checkpoint to resume from" in capsys.readouterr().err
    assert _snapshot(run) == before


def test_resume_on_a_finished_run_keeps_everything(tmp_path, done, capsys):
    run = _copy(done, tmp_path)
    shutil.rmtree(run / "checkpoints")  # pruned, as results committed to a repository are
    before = _snapshot(run)
    assert main(["train", "--run-dir", str(run), "--resume", *FLAGS]) == 0
    assert "is finished (iteration 2/2); --resume has nothing to do" in capsys.readouterr().err
    assert _snapshot(run) == before


def test_a_run_that_never_started_does_not_block_the_retry(tmp_path, monkeypatch):
    def no_device(name):
        raise ValueError(f"device {name!r} requested but CUDA is not available")

    monkeypatch.setattr(train_module, "resolve_device", no_device)
    cfg = _cfg(tmp_path / "run", device="cuda")
    with pytest.raises(ValueError, match="CUDA is not available"):
        train(cfg)
    monkeypatch.undo()
    train(dataclasses.replace(cfg, device="cpu"))  # the corrected command, no --force or --resume
    assert json.loads((tmp_path / "run" / "status.json").read_text())["state"] == "done"
    with pytest.raises(ValueError, match="unknown encoder"):
        train(_cfg(tmp_path / "never", encoder="nope"))
    assert not (tmp_path / "never").exists()


# ---------------------------------------------------------------- record files


def test_a_failed_config_write_leaves_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "config.json"
    _cfg(tmp_path).save(path)
    before = path.read_text()

    def fail(*args):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError):
        _cfg(tmp_path, gamma=0.5).save(path)
    monkeypatch.undo()
    assert path.read_text() == before and TrainConfig.load(path).gamma == 0.99


@pytest.mark.parametrize(("file", "text", "message"), [
    ("config.json", '{"env": "Pendulum-v1", "num_st', r"config.json is not valid JSON"),
    ("config.json", '{"num_steps": "64"}', r"config.json: key 'num_steps' must be int, got \"64\""),
    ("status.json", '{"state": "done", "failed_seeds": [1]}', r"status.json: key 'failed_seeds' must be an object"),
    ("status.json", '{"state": "done", "iteration": "two"}', r"status.json: key 'iteration' must be an integer"),
    ("status.json", '{"state": "don', r"status.json is not valid JSON"),
])
def test_torn_or_wrong_typed_records_are_one_line_naming_file_and_key(tmp_path, done, capsys, file, text, message):
    run = _copy(done, tmp_path)
    (run / file).write_text(text)
    commands = [["info", str(run)], ["train", "--run-dir", str(run), "--resume", *FLAGS]]
    if file == "status.json":  # evaluate reads the run's config from its model file, its failed seeds from here
        commands.append(["evaluate", str(run), "--failure", "none", "--episodes", "1"])
    for argv in commands:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and str(run / file) in err, err
        assert re.search(message, err), err


# ---------------------------------------------------------------- export


def test_export_never_writes_over_a_run_or_an_existing_file(tmp_path, done, capsys):
    run = _copy(done, tmp_path)
    before = _snapshot(run)
    for out in (run / "model.pt", run / "checkpoints" / "last.pt", run / "config.json"):
        assert main(["export", str(run), "--format", "torchscript", "--out", str(out), "--force"]) == 2
        assert "is a file of the run directory" in capsys.readouterr().err
    assert _snapshot(run) == before
    out = tmp_path / "policy.pt"
    out.write_text("someone's file")
    assert main(["export", str(run), "--format", "torchscript", "--out", str(out), "--no-verify"]) == 2
    assert "exists; pass --force to replace it" in capsys.readouterr().err and out.read_text() == "someone's file"
    assert main(["export", str(run), "--format", "torchscript", "--out", str(out), "--no-verify", "--force"]) == 0
    assert out.stat().st_size > 1000 and not list(tmp_path.glob(".policy.pt.*.tmp"))
    assert main(["export", str(run), "--format", "torchscript", "--out", str(run / "policy.pt"), "--no-verify"]) == 0
    assert (run / "policy.pt").exists()
