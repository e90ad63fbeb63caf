"""Waiting on a run's ``status.json`` from a test that drives the CLI in a subprocess."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path


def wait_for_iteration(run_dir: Path, iteration: int, proc: subprocess.Popen, timeout: float,
                       what: str = "training") -> None:
    """Return once ``run_dir``'s status reports ``iteration``; fail if ``proc`` ends first or time runs out."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            if json.loads((run_dir / "status.json").read_text()).get("iteration", 0) >= iteration:
                return
        except (FileNotFoundError, json.JSONDecodeError):
            pass
        if proc.poll() is not None:
            raise AssertionError(f"{what} ended early: {proc.communicate()}")
        time.sleep(0.05)
    raise AssertionError(f"{what} did not reach iteration {iteration} in time")
