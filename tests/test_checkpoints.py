"""Checkpoints you can trust: checksum, a kept previous one, fallback on resume, failed writes harmless."""

from __future__ import annotations

import dataclasses
import errno
import json

import pandas as pd
import pytest
import torch

from sensorppo.checkpoint import (
    FORMAT_VERSION,
    CheckpointError,
    load_checkpoint,
    load_resume_checkpoint,
    save_checkpoint,
)
from sensorppo.config import TrainConfig
from sensorppo.rundir.logs import CsvAppender
from sensorppo.train import train


def _cfg(tmp_path, name, **kw):
    base = dict(env="Hopper-v4", encoder="mlp", failure="paper", seed=3, num_seeds=2, total_steps=1536,
                num_steps=256, num_minibatches=4, update_epochs=2, checkpoint_every=1,
                run_dir=str(tmp_path / name), progress=False, tensorboard=False)
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    run = train(_cfg(tmp_path_factory.mktemp("ck"), "straight"))
    return load_checkpoint(run / "model.pt")["agent"]


def _assert_same(run_dir, straight):
    got = load_checkpoint(run_dir / "model.pt")["agent"]
    for key in straight:
        assert torch.equal(got[key], straight[key]), key


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _flip_a_bit(path):
    data = bytearray(path.read_bytes())
    data[len(data) * 2 // 3] ^= 0x10
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("damage", [_truncate, _flip_a_bit])
def test_a_damaged_last_checkpoint_falls_back_to_the_previous_one(tmp_path, straight, capsys, damage):
    cfg = _cfg(tmp_path, "run")
    train(cfg, max_iterations=3)
    ckpt = tmp_path / "run" / "checkpoints"
    assert load_checkpoint(ckpt / "prev.pt")["iteration"] == 2 and load_checkpoint(ckpt / "last.pt")["iteration"] == 3
    damage(ckpt / "last.pt")
    with pytest.raises(CheckpointError, match="last.pt is (truncated|corrupt)"):
        load_checkpoint(ckpt / "last.pt")
    capsys.readouterr()
    train(dataclasses.replace(cfg, resume=True))
    err = capsys.readouterr().err
    assert "last.pt is" in err and "falling back to" in err and "prev.pt (iteration 2, redoing 1 iteration(s))" in err
    _assert_same(tmp_path / "run", straight)
    metrics = pd.read_csv(tmp_path / "run" / "metrics.csv")
    assert metrics.groupby("seed").iteration.apply(list).tolist() == [list(range(1, 7))] * 2  # no duplicates


def test_no_usable_checkpoint_is_one_clear_error(tmp_path):
    from sensorppo.cli import main

    cfg = _cfg(tmp_path, "run")
    train(cfg, max_iterations=2)
    ckpt = tmp_path / "run" / "checkpoints"
    _truncate(ckpt / "last.pt")
    _flip_a_bit(ckpt / "prev.pt")
    expected = r"no usable checkpoint.*last.pt is truncated.*prev.pt is corrupt.*--force"
    with pytest.raises(CheckpointError, match=expected):
        train(dataclasses.replace(cfg, resume=True))
    args = ["train", "--run-dir", str(tmp_path / "run"), "--resume", "--seed", "3", "--num-seeds", "2",
            "--total-steps", "1536", "--num-steps", "256", "--num-minibatches", "4", "--update-epochs", "2",
            "--checkpoint-every", "1", "--no-progress", "--no-tensorboard"]
    assert main(args) == 2  # a one-line error, not a traceback


def test_format_versions(tmp_path):
    path = tmp_path / "x.pt"
    save_checkpoint(path, {"iteration": 1})
    assert load_checkpoint(path)["format_version"] == FORMAT_VERSION
    torch.save({"format_version": 1, "iteration": 7}, tmp_path / "old.pt")  # what earlier versions wrote
    assert load_checkpoint(tmp_path / "old.pt")["iteration"] == 7
    torch.save({"format_version": 99}, tmp_path / "future.pt")
    with pytest.raises(CheckpointError, match="format 99 is not one this version reads"):
        load_checkpoint(tmp_path / "future.pt")
    raw = bytearray(path.read_bytes())
    raw[len(b"SENSORPPO-CKPT\n")] = 7  # header says format 7
    (tmp_path / "seven.pt").write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="format 7"):
        load_checkpoint(tmp_path / "seven.pt")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_resume_checkpoint(tmp_path / "nothing")


def test_a_failed_checkpoint_write_leaves_the_earlier_ones_and_the_logs_intact(tmp_path, straight, monkeypatch):
    import sensorppo.checkpoint as checkpoint

    cfg = _cfg(tmp_path, "run")
    train(cfg, max_iterations=2)
    ckpt = tmp_path / "run" / "checkpoints"
    before = {n: (ckpt / n).read_bytes() for n in ("last.pt", "prev.pt")}

    def no_space(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(checkpoint.os, "fsync", no_space)
    with pytest.raises(OSError, match="No space left"):
        train(dataclasses.replace(cfg, resume=True))
    monkeypatch.undo()
    assert {n: (ckpt / n).read_bytes() for n in before} == before and not list(ckpt.glob("*.tmp"))
    assert json.loads((tmp_path / "run" / "status.json").read_text())["state"] == "failed"
    pd.read_csv(tmp_path / "run" / "metrics.csv")  # whole rows only
    train(dataclasses.replace(cfg, resume=True))
    _assert_same(tmp_path / "run", straight)


def test_a_failed_log_append_is_cut_back_to_whole_rows(tmp_path):
    path = tmp_path / "m.csv"
    log = CsvAppender(path, ["a", "b"])
    log.write([{"a": 1, "b": 2}])

    class HalfWriter:
        def __init__(self, f):
            self.f = f

        def write(self, data):
            self.f.write(data[: len(data) // 2])
            raise OSError(errno.ENOSPC, "No space left on device")

        def __getattr__(self, name):
            return getattr(self.f, name)

    real = log.file
    log.file = HalfWriter(real)
    with pytest.raises(OSError, match="could not append.*rows written before are intact"):
        log.write([{"a": 333333, "b": 444444}])
    log.file = real
    log.write([{"a": 5, "b": 6}])
    log.close()
    assert pd.read_csv(path).values.tolist() == [[1, 2], [5, 6]]
