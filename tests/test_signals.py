"""SIGTERM/SIGINT: finish the iteration, checkpoint, exit 128 + signal; resuming gives identical results."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from run_status import wait_for_iteration

from sensorppo.checkpoint import load_checkpoint
from sensorppo.config import TrainConfig
from sensorppo.train import train

ARGS = ["--env", "Hopper-v4", "--encoder", "gru", "--hidden-size", "16", "--num-layers", "1", "--seed", "3",
        "--num-seeds", "2", "--total-steps", "2560", "--num-steps", "256", "--num-minibatches", "4",
        "--update-epochs", "2", "--checkpoint-every", "1", "--no-progress", "--no-tensorboard"]


def _start(run_dir: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    return subprocess.Popen([sys.executable, "-m", "sensorppo.cli", "train", *ARGS, "--run-dir", str(run_dir)],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_iteration(run_dir: Path, iteration: int, proc: subprocess.Popen, timeout: float = 120) -> None:
    wait_for_iteration(run_dir, iteration, proc, timeout, "training")


def _cfg_from(run_dir: Path, **kw) -> TrainConfig:
    return TrainConfig.from_dict({**json.loads((run_dir / "config.json").read_text()), **kw})


@pytest.fixture(scope="module")
def straight(tmp_path_factory) -> dict:
    run_dir = tmp_path_factory.mktemp("sig") / "straight"
    proc = _start(run_dir)
    assert proc.wait(timeout=300) == 0, proc.communicate()
    return load_checkpoint(run_dir / "model.pt")["agent"]


@pytest.mark.parametrize(("sig", "after"), [(signal.SIGTERM, 2), (signal.SIGINT, 5)])
def test_signal_checkpoints_and_resume_is_identical(tmp_path, straight, sig, after):
    run_dir = tmp_path / "run"
    proc = _start(run_dir)
    _wait_for_iteration(run_dir, after, proc)
    time.sleep(0.1 * after % 0.3)  # somewhere inside the next iteration
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + sig, (out, err)
    status = json.loads((run_dir / "status.json").read_text())
    assert status["state"] == "stopped" and status["signal"] == signal.Signals(sig).name
    ckpt = load_checkpoint(run_dir / "checkpoints" / "last.pt")
    assert ckpt["iteration"] == status["iteration"] and status["iteration"] < 10  # stopped early, checkpointed
    assert "--resume continues it" in err
    train(_cfg_from(run_dir, resume=True, progress=False))
    resumed = load_checkpoint(run_dir / "model.pt")["agent"]
    for key in straight:
        torch.testing.assert_close(resumed[key], straight[key], rtol=0, atol=0)


def test_second_signal_stops_at_once_and_the_checkpoint_stays_whole(tmp_path, straight):
    run_dir = tmp_path / "run"
    proc = _start(run_dir)
    _wait_for_iteration(run_dir, 2, proc)
    proc.send_signal(signal.SIGTERM)
    time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    status = json.loads((run_dir / "status.json").read_text())
    assert status["state"] == "stopped"
    load_checkpoint(run_dir / "checkpoints" / "last.pt")  # loads: never torn
    train(_cfg_from(run_dir, resume=True, progress=False))
    resumed = load_checkpoint(run_dir / "model.pt")["agent"]
    for key in straight:
        torch.testing.assert_close(resumed[key], straight[key], rtol=0, atol=0)
