"""Cluster interruptions: a submitit job signalled for its time limit requeues itself and resumes; a grid
driver killed with -9 is finished by rerunning the same command, with the same job results."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import torch

from sensorppo.checkpoint import load_checkpoint
from sensorppo.grid import expand_jobs, load_spec, read_record
from sensorppo.grid.backends import SlurmBackend

ROOT = Path(__file__).resolve().parents[1]
SPEC = """
envs = ["Pendulum-v1"]
encoders = ["mlp"]
failures = ["none"]
seeds = 1
total_steps = {steps}

[train]
num_steps = 64
num_minibatches = 2
update_epochs = 1
checkpoint_every = 1
tensorboard = false

[train.arch]
hidden_size = 16

[eval]
episodes = 1
failures = ["none"]
"""


def _spec(tmp_path: Path, steps: int) -> str:
    path = tmp_path / "spec.toml"
    path.write_text(SPEC.format(steps=steps))
    return str(path)


def _iteration(run_dir: Path) -> int:
    try:
        return int(json.loads((run_dir / "status.json").read_text()).get("iteration") or 0)
    except (OSError, ValueError):
        return 0


def test_a_preempted_job_requeues_and_resumes(tmp_path):
    """The scheduler's signal (USR2, which Slurm sends before a time limit or a preemption) reaches the job
    mid-training: submitit requeues it and the new attempt resumes from the run's checkpoint."""
    (job,) = expand_jobs(load_spec(_spec(tmp_path, 64 * 30)), tmp_path / "grid")
    backend = SlurmBackend(tmp_path / "grid" / "_submitit", cluster="local", workers=1, time_min=30)
    backend.submit([job])
    run_dir = Path(job.run_dir)
    deadline = time.time() + 600
    while _iteration(run_dir) < 3 and time.time() < deadline:
        time.sleep(0.05)
    pid = read_record(run_dir)["pid"]
    os.kill(pid, signal.SIGUSR2)
    finished = []
    while not finished and time.time() < deadline:
        finished = backend.wait(1.0)
    backend.close()
    assert finished and finished[0].error is None, finished
    record = read_record(run_dir)
    assert record["state"] == "done" and record["attempts"] == 2, record
    assert record["resumed_from_step"] and record["resumed_from_step"] >= 3 * 64  # resumed, not restarted
    metrics = pd.read_csv(run_dir / "metrics.csv")
    assert metrics.iteration.tolist() == list(range(1, 31))  # every iteration exactly once
    log = next((tmp_path / "grid" / "_submitit").glob("*_0_log.err")).read_text()
    assert "Caught signal SIGUSR2" in log


def test_grid_driver_killed_mid_grid_is_finished_by_rerunning_it(tmp_path):
    spec = _spec(tmp_path, 64 * 30)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "sensorppo.cli", "grid", "--spec", spec, "--failures", "none", "paper",
           "--workers", "2", "--no-report"]
    # An undisturbed grid to compare with.
    subprocess.run([*cmd, "--out", str(tmp_path / "calm")], env=env, check=True, capture_output=True, timeout=600)
    out = tmp_path / "killed"
    driver = subprocess.Popen([*cmd, "--out", str(out)], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 300
    runs = [out / "Pendulum-v1" / "mlp" / f / "seeds-1-1" for f in ("none", "paper")]
    while max(_iteration(r) for r in runs) < 3 and time.time() < deadline:
        time.sleep(0.1)
    # The driver's process group, as a lost login node would; its job processes have groups of their own,
    # notice the driver is gone and stop with a checkpoint.
    os.killpg(driver.pid, signal.SIGKILL)
    driver.wait()
    assert any(_iteration(r) < 30 for r in runs)  # really interrupted
    rerun = subprocess.run([*cmd, "--out", str(out)], env=env, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    for r in runs:
        calm = tmp_path / "calm" / r.relative_to(out)
        a, b = load_checkpoint(r / "model.pt")["agent"], load_checkpoint(calm / "model.pt")["agent"]
        for key in a:
            assert torch.equal(a[key], b[key]), (r, key)
        assert pd.read_csv(r / "eval.csv")["return"].tolist() == pd.read_csv(calm / "eval.csv")["return"].tolist()
