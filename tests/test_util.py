"""Shared helpers: atomic writes, timestamps, durations, and thread setup at the entry points only."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest
import torch

from sensorppo import util
from sensorppo.cli import main

PACKAGE = Path(util.__file__).resolve().parent


def test_atomic_write_text_replaces_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "status.json"
    util.atomic_write_text(path, "old")
    util.atomic_write_text(path, "new")
    assert path.read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["status.json"]


def test_atomic_write_uses_the_temporary_names_readers_expect(tmp_path):
    seen = []

    def write(tmp: Path) -> None:
        seen.append(tmp.name)
        tmp.write_text("x")

    util.atomic_write(tmp_path / "eval.csv", write)
    util.atomic_write(tmp_path / "job.json", write, per_process=True)
    util.atomic_write(tmp_path / "eval.csv", write)
    # <name>.<unpredictable>.tmp, a new name each time (a planted <name>.tmp link is never opened)
    assert all(s.startswith(n + ".") and s.endswith(".tmp") for s, n in zip(seen, ["eval.csv", "job.json", "eval.csv"],
                                                                            strict=True))
    assert len(set(seen)) == 3 and "eval.csv.tmp" not in seen
    from sensorppo.rundir.layout import _own_file

    assert all(_own_file(s) for s in seen)  # --force still knows them as sensorppo's


def test_a_failed_write_keeps_the_old_file(tmp_path):
    path = tmp_path / "last.pt"
    path.write_text("whole")

    def torn(tmp: Path) -> None:
        tmp.write_text("half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        util.atomic_write(path, torn)
    assert path.read_text() == "whole"


def test_utc_timestamp_format():
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\+00:00", util.utc_timestamp())


@pytest.mark.parametrize("seconds, text", [(0, "0m00s"), (59.9, "0m59s"), (-5, "0m00s"), (3599, "59m59s"),
                                           (3600, "1h00m"), (3725, "1h02m"), (100 * 3600, "100h00m")])
def test_fmt_duration(seconds, text):
    assert util.fmt_duration(seconds) == text


def test_thread_count_from_the_environment():
    assert util.thread_count({}) == 1
    assert util.thread_count({util.THREADS_ENV: " 3 "}) == 3
    for bad in ("0", "-2", "two", "1.5"):
        with pytest.raises(ValueError, match=util.THREADS_ENV):
            util.thread_count({util.THREADS_ENV: bad})


def test_configure_threads_sets_torch_and_the_pool_variables(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    monkeypatch.setenv("MKL_NUM_THREADS", "7")
    monkeypatch.setenv(util.THREADS_ENV, "2")
    try:
        assert util.configure_threads() == 2
        assert torch.get_num_threads() == 2
        assert os.environ["OMP_NUM_THREADS"] == os.environ["MKL_NUM_THREADS"] == "2"
        assert util.configure_threads(1) == 1 and torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(1)


def test_tests_run_single_threaded():
    assert torch.get_num_threads() == 1  # tests/conftest.py


def test_the_command_rejects_a_bad_thread_count(monkeypatch, capsys):
    monkeypatch.setenv(util.THREADS_ENV, "many")
    assert main(["failure"]) == 2
    assert "SENSORPPO_THREADS must be a whole number >= 1, got 'many'" in capsys.readouterr().err
    monkeypatch.setenv(util.THREADS_ENV, "1")
    assert main(["failure"]) == 0 and torch.get_num_threads() == 1


def test_library_code_leaves_the_thread_count_alone(tmp_path):
    """Only util.configure_threads sets threads; train, evaluate and the Trainer use whatever is set."""
    callers = sorted(str(p.relative_to(PACKAGE)) for p in PACKAGE.rglob("*.py")
                     if "set_num_threads" in p.read_text())
    assert callers == ["util.py"]

    from sensorppo.config import TrainConfig
    from sensorppo.train import Trainer, check_config

    cfg = TrainConfig(env="Pendulum-v1", encoder="mlp", failure="paper", seed=1, num_seeds=1, total_steps=64,
                      num_steps=64, num_minibatches=1, run_dir=str(tmp_path / "run"), progress=False,
                      tensorboard=False)
    torch.set_num_threads(2)
    try:
        params, _ = check_config(cfg)
        Trainer(cfg, tmp_path, params).pipeline.close()
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(1)
