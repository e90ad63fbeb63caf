"""One writer per run directory: a second writer fails at once naming the holder; readers need no lock;
the grid's job lock is the same lock, and the lock file of earlier grids is still honoured."""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

import sensorppo
from sensorppo import rundir
from sensorppo.cli import main
from sensorppo.config import TrainConfig
from sensorppo.grid.jobs import Job, classify, is_live, run_job
from sensorppo.train import train

FLAGS = ["--env", "Pendulum-v1", "--seed", "1", "--num-seeds", "1", "--total-steps", "128", "--num-steps", "64",
         "--num-minibatches", "2", "--update-epochs", "1", "--checkpoint-every", "1", "--no-progress",
         "--no-tensorboard"]

HOLD = """
import sys, time
from sensorppo.rundir import locked
with locked(sys.argv[1], "train"):
    print("held", flush=True)
    time.sleep(120)
"""
HOLD_LEGACY = """
import fcntl, os, sys, time
fd = os.open(os.path.join(sys.argv[1], ".job.lock"), os.O_RDWR | os.O_CREAT)
fcntl.flock(fd, fcntl.LOCK_EX)
print("held", flush=True)
time.sleep(120)
"""


def _cfg(run_dir: Path) -> TrainConfig:
    return TrainConfig(env="Pendulum-v1", encoder="mlp", failure="paper", seed=1, num_seeds=1, total_steps=128,
                       num_steps=64, num_minibatches=2, update_epochs=1, checkpoint_every=1, run_dir=str(run_dir),
                       progress=False, tensorboard=False)


def _snapshot(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
            and p.name != rundir.LOCK}


@pytest.fixture(scope="module")
def done(tmp_path_factory) -> Path:
    run = train(_cfg(tmp_path_factory.mktemp("writers") / "done"))
    assert main(["evaluate", str(run), "--failure", "none", "--episodes", "1"]) == 0
    return run


def _hold(script: str, run: Path) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", script, str(run)], stdout=subprocess.PIPE, text=True,
                            cwd=Path(__file__).resolve().parents[1])
    assert proc.stdout.readline().strip() == "held"
    return proc


def _stop(proc: subprocess.Popen) -> None:
    proc.kill()  # the holder this test started
    proc.wait()


def test_a_second_writer_fails_at_once_naming_the_holder(tmp_path, done, capsys):
    run = tmp_path / "run"
    shutil.copytree(done, run)
    holder = _hold(HOLD, run)
    try:
        before = _snapshot(run)
        for argv in (["train", "--run-dir", str(run), "--resume", *FLAGS],
                     ["train", "--run-dir", str(run), "--force", *FLAGS],
                     ["evaluate", str(run), "--failure", "none", "--episodes", "1"],
                     ["export", str(run), "--format", "torchscript", "--out", str(run / "p.pt"), "--no-verify"]):
            t0 = time.monotonic()
            assert main(argv) == 2, argv
            err = capsys.readouterr().err
            assert time.monotonic() - t0 < 10
            assert len(err.strip().splitlines()) == 1, err
            assert f"pid {holder.pid} on {socket.gethostname()}, train, since 20" in err, err
        assert _snapshot(run) == before  # the second --force deleted nothing
        # Readers take no lock.
        assert main(["info", str(run)]) == 0
        assert sensorppo.load(run).seed == 1
    finally:
        _stop(holder)
    assert main(["evaluate", str(run), "--failure", "none", "--episodes", "1"]) == 0  # freed when it died


def test_two_trainings_of_one_run(tmp_path):
    """A live training holds its directory: a second --resume of it is refused, the first goes on."""
    run = tmp_path / "live"
    cmd = [sys.executable, "-m", "sensorppo.cli", "train", "--run-dir", str(run), "--env", "Pendulum-v1",
           "--total-steps", "1000000", "--num-steps", "64", "--num-minibatches", "2", "--update-epochs", "1",
           "--checkpoint-every", "1", "--no-progress", "--no-tensorboard"]
    first = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (run / "checkpoints" / "last.pt").exists():
            assert time.monotonic() < deadline and first.poll() is None
            time.sleep(0.2)
        second = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, timeout=120)
        assert second.returncode == 2
        assert f"is in use by another sensorppo process (pid {first.pid}" in second.stderr, second.stderr
        assert first.poll() is None  # the first writer is untouched
        metrics = (run / "metrics.csv").stat().st_ino
        time.sleep(1)
        assert (run / "metrics.csv").stat().st_ino == metrics  # never replaced under the live writer
    finally:
        first.kill()
        first.wait()


def test_the_grid_job_lock_is_the_run_lock(tmp_path, done):
    run = tmp_path / "job"
    shutil.copytree(done, run)
    job = Job(name="Pendulum-v1/mlp/paper/seeds-1-1", run_dir=str(run), config=_cfg(run).to_dict(),
              eval_failures=("none",), eval_episodes=1)
    holder = _hold(HOLD, run)
    try:
        assert is_live(run) and classify(job) == "busy"
        assert run_job(job)["state"] == "busy"
    finally:
        _stop(holder)
    assert not is_live(run)
    assert not (run / rundir.LEGACY_LOCK).exists()


def test_the_lock_file_of_earlier_grids_is_honoured(tmp_path, done, capsys):
    run = tmp_path / "old-job"
    shutil.copytree(done, run)
    (run / rundir.MARKER).unlink()
    holder = _hold(HOLD_LEGACY, run)
    try:
        (run / "job.json").write_text(json.dumps({"state": "running", "pid": holder.pid, "host": "node7",
                                                  "started": "2024-01-01T00:00:00+00:00"}))
        assert is_live(run)
        assert main(["evaluate", str(run), "--failure", "none", "--episodes", "1"]) == 2
        err = capsys.readouterr().err
        assert f"pid {holder.pid} on node7, grid job (.job.lock), since 2024-01-01" in err
    finally:
        _stop(holder)
    assert not is_live(run)


def test_a_lock_is_reentrant_in_one_process_and_gone_after(tmp_path):
    run = tmp_path / "r"
    with rundir.writing(run, "grid job") as made:
        assert made and (run / rundir.MARKER).exists()
        with rundir.locked(run, "train"), rundir.locked(run, "evaluate"):
            assert rundir.holder(run)["command"] == "grid job"
        fd = os.open(run / rundir.LOCK, os.O_RDONLY)
        with pytest.raises(BlockingIOError):
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        os.close(fd)
    assert not run.exists()  # created here and nothing written: removed again
