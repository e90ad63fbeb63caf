"""A study committed under docs/results keeps each run's model.pt and leaves checkpoints and TensorBoard out."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
JOB = "docs/results/study-hopper-200k/Hopper-v4/transformer/none/seeds-9-9"


def _ignored(path: str) -> bool:
    """Whether git's ignore rules (every .gitignore on the way) exclude ``path``; it need not exist."""
    done = subprocess.run(["git", "check-ignore", "--no-index", "-q", path], cwd=ROOT)
    if done.returncode not in (0, 1):
        pytest.skip("git check-ignore failed: not a git checkout")
    return done.returncode == 0


@pytest.mark.skipif(shutil.which("git") is None or not (ROOT / ".git").exists(), reason="needs a git checkout")
def test_a_study_run_keeps_its_model_and_drops_checkpoints_and_event_files():
    for kept in ("model.pt", "config.json", "metrics.csv", "episodes.csv", "eval.csv", "status.json", "job.json"):
        assert not _ignored(f"{JOB}/{kept}"), kept
    for dropped in ("checkpoints/last.pt", "tb/events.out.tfevents.1.host", ".sensorppo.lock", ".job.lock"):
        assert _ignored(f"{JOB}/{dropped}"), dropped
