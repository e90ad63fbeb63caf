"""Grid jobs are run directories like any other: marked when the grid creates them, locked by the run lock,
and job directories left by earlier versions (format-2 checkpoints, ``.job.lock``, no marker) resume."""

from __future__ import annotations

import hashlib
import io
import json
import shutil
import struct
from pathlib import Path

import pandas as pd
import torch

from sensorppo import rundir
from sensorppo.checkpoint import load_checkpoint
from sensorppo.config import TrainConfig
from sensorppo.devices import to_cpu
from sensorppo.grid import GridArgs, run_grid
from sensorppo.grid.jobs import Job, classify, run_job
from sensorppo.train import train

SPEC = """
envs = ["Pendulum-v1"]
encoders = ["mlp"]
failures = ["none"]
seeds = 1
total_steps = 128

[train]
num_steps = 64
num_minibatches = 2
update_epochs = 1
checkpoint_every = 1
tensorboard = false

[eval]
episodes = 1
failures = ["none"]
"""


def _format2(path: Path) -> None:
    """Rewrite a checkpoint as sensorppo wrote it before format 3."""
    buffer = io.BytesIO()
    torch.save({**to_cpu(load_checkpoint(path)), "format_version": 2}, buffer)
    body = buffer.getvalue()
    path.write_bytes(b"SENSORPPO-CKPT\n" + struct.pack("<IQ32s", 2, len(body), hashlib.sha256(body).digest()) + body)


def test_grid_job_directories_are_marked_and_hold_the_run_lock(tmp_path):
    (tmp_path / "tiny.toml").write_text(SPEC)
    out = tmp_path / "grid"
    assert run_grid(GridArgs(spec=str(tmp_path / "tiny.toml"), out=str(out), report=False, poll=0.2)) == 0
    job = out / "Pendulum-v1/mlp/none/seeds-1-1"
    names = set(p.name for p in job.iterdir())
    assert {rundir.MARKER, rundir.LOCK, "job.json", "model.pt", "eval.csv"} <= names
    assert rundir.LEGACY_LOCK not in names and rundir.inspect(job).recognized
    assert json.loads((out / "grid.json").read_text())["jobs"] == ["Pendulum-v1/mlp/none/seeds-1-1"]


def test_a_job_directory_of_an_earlier_grid_resumes(tmp_path):
    """As an earlier version leaves an interrupted job: format-2 checkpoints, .job.lock, no marker."""
    run = tmp_path / "grid" / "Pendulum-v1/mlp/none/seeds-1-1"
    cfg = TrainConfig(env="Pendulum-v1", encoder="mlp", failure="none", seed=1, num_seeds=1, total_steps=256,
                      num_steps=64, num_minibatches=2, update_epochs=1, checkpoint_every=1, run_dir=str(run),
                      progress=False, tensorboard=False)
    train(cfg, max_iterations=2)
    for name in ("last.pt", "prev.pt"):
        _format2(run / "checkpoints" / name)
    for name in (rundir.MARKER, rundir.LOCK):
        (run / name).unlink()
    (run / rundir.LEGACY_LOCK).write_text("")
    (run / "job.json").write_text(json.dumps({"name": "Pendulum-v1/mlp/none/seeds-1-1", "state": "running",
                                              "attempts": 1, "pid": 1, "host": "old"}))
    job = Job(name="Pendulum-v1/mlp/none/seeds-1-1", run_dir=str(run), config=cfg.to_dict(),
              eval_failures=("none",), eval_episodes=1)
    assert classify(job) == "interrupted"
    record = run_job(job)
    assert record["state"] == "done", record.get("traceback")
    assert record["resumed_from_step"] == 128 and record["attempts"] == 2
    assert pd.read_csv(run / "metrics.csv").iteration.tolist() == [1, 2, 3, 4]
    assert (run / "model.pt").exists() and (run / "eval.csv").exists()
    assert classify(job) == "done"


def test_a_pruned_job_without_evaluation_trains_again_keeping_its_record(tmp_path):
    (tmp_path / "tiny.toml").write_text(SPEC)
    args = GridArgs(spec=str(tmp_path / "tiny.toml"), out=str(tmp_path / "grid"), report=False, poll=0.2)
    assert run_grid(args) == 0
    job = tmp_path / "grid" / "Pendulum-v1/mlp/none/seeds-1-1"
    (job / "model.pt").unlink()
    shutil.rmtree(job / "checkpoints")
    (job / "eval.csv").unlink()
    (job / "NOTES.md").write_text("kept")
    assert run_grid(args) == 0
    assert (job / "model.pt").exists() and (job / "NOTES.md").read_text() == "kept"
    assert json.loads((job / "job.json").read_text())["attempts"] == 2
