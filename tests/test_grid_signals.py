"""The grid on Ctrl-C / SIGINT / SIGTERM: no new job starts, the running job checkpoints and is recorded
``stopped`` (not failed), the grid exits 128 + signal, and a plain rerun resumes it from its checkpoint.
Also: the progress line's rate counts only steps trained since the grid started (never negative)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
from run_status import wait_for_iteration

from sensorppo.checkpoint import load_checkpoint
from sensorppo.grid import runner
from sensorppo.grid.jobs import Job
from sensorppo.grid.runner import Progress

ROOT = Path(__file__).resolve().parents[1]
SPEC = """
envs = ["Pendulum-v1"]
encoders = ["mlp"]
failures = ["none", "paper"]
seeds = 1
total_steps = 6400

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
FIRST, SECOND = "Pendulum-v1/mlp/none/seeds-1-1", "Pendulum-v1/mlp/paper/seeds-1-1"


def _grid(tmp_path: Path, num_steps: int = 64, iterations: int = 40) -> tuple[list[str], Path]:
    spec = tmp_path / "tiny.toml"
    spec.write_text(SPEC.replace("num_steps = 64", f"num_steps = {num_steps}")
                    .replace("total_steps = 6400", f"total_steps = {iterations * num_steps}"))
    out = tmp_path / "out"
    return [sys.executable, "-m", "sensorppo.cli", "grid", "--spec", str(spec), "--out", str(out), "--workers", "1",
            "--no-report", "--poll", "0.2"], out


def _start(cmd: list[str], sigint_ignored: bool = False) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    def ignore_sigint() -> None:  # as a non-interactive shell starts `cmd &`
        signal.signal(signal.SIGINT, signal.SIG_IGN)

    # A session of its own, as a shell gives a foreground job: killpg then reaches what Ctrl-C reaches.
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=ignore_sigint if sigint_ignored else None)


def _wait_for_iteration(run_dir: Path, iteration: int, proc: subprocess.Popen, timeout: float = 240) -> None:
    wait_for_iteration(run_dir, iteration, proc, timeout, "grid")


def _record(out: Path, name: str) -> dict:
    return json.loads((out / name / "job.json").read_text())


def _assert_stopped_first_job_only(out: Path, sig: signal.Signals, stdout: str) -> int:
    first = _record(out, FIRST)
    assert first["state"] == "stopped" and first["signal"] == sig.name and first["error"] is None, first
    status = json.loads((out / FIRST / "status.json").read_text())
    assert status["state"] == "stopped", status
    step = int(load_checkpoint(out / FIRST / "checkpoints" / "last.pt")["global_step"])
    assert 0 < step < int(json.loads((out / FIRST / "config.json").read_text())["total_steps"])
    second = _record(out, SECOND)
    assert second["state"] == "pending" and second["attempts"] == 0, second  # never started
    assert not (out / SECOND / "status.json").exists()
    assert f"start   {SECOND}" not in (out / "grid.log").read_text()
    hint = [line for line in stdout.splitlines() if "to continue" in line]
    assert len(hint) == 1 and "rerun the same sensorppo grid command" in hint[0], stdout
    return step


def test_ctrl_c_stops_the_grid_and_a_plain_rerun_resumes_from_the_checkpoint(tmp_path):
    cmd, out = _grid(tmp_path)
    proc = _start(cmd)
    _wait_for_iteration(out / FIRST, 2, proc)
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C does: the whole foreground process group
    stdout, stderr = proc.communicate(timeout=240)
    assert proc.returncode == 130, (stdout, stderr)
    assert "Traceback" not in stderr, stderr
    step = _assert_stopped_first_job_only(out, signal.SIGINT, stdout)
    log = (out / FIRST / "job.log").read_text()  # the job had the stop once (not the terminal's and the grid's)
    assert "after checkpointing its last iteration" in log and "second signal" not in log, log[-2000:]

    again = subprocess.run(cmd, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True,
                           timeout=600)
    assert again.returncode == 0, (again.stdout, again.stderr)
    first, second = _record(out, FIRST), _record(out, SECOND)
    assert first["state"] == "done" and first["attempts"] == 2 and first["resumed_from_step"] == step, first
    assert second["state"] == "done" and second["attempts"] == 1, second
    assert "failed earlier" not in again.stdout.replace("0 failed earlier", "")


def test_sigterm_to_the_grid_process_alone_stops_it(tmp_path):
    cmd, out = _grid(tmp_path)
    proc = _start(cmd)
    _wait_for_iteration(out / FIRST, 2, proc)
    proc.send_signal(signal.SIGTERM)  # the grid only: it passes the stop on to its job
    stdout, stderr = proc.communicate(timeout=240)
    assert proc.returncode == 143, (stdout, stderr)
    _assert_stopped_first_job_only(out, signal.SIGTERM, stdout)


def test_a_second_signal_stops_at_once_and_the_checkpoint_stays_whole(tmp_path):
    # Iterations of over a second: the second signal lands in one.
    cmd, out = _grid(tmp_path, num_steps=8192, iterations=100)
    proc = _start(cmd, sigint_ignored=True)  # SIGINT to the grid alone, even started in the background
    _wait_for_iteration(out / FIRST, 2, proc)
    proc.send_signal(signal.SIGINT)
    time.sleep(0.3)  # the grid has passed the first one on
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, (stdout, stderr)
    assert _record(out, FIRST)["state"] == "stopped"
    assert "at once (second signal)" in (out / FIRST / "job.log").read_text()
    assert _record(out, SECOND)["attempts"] == 0
    load_checkpoint(out / FIRST / "checkpoints" / "last.pt")  # loads: never torn


# ---------------------------------------------------------------- the progress rate


def _job(tmp_path: Path, steps: int) -> Job:
    run_dir = tmp_path / "job"
    run_dir.mkdir(exist_ok=True)
    (run_dir / "status.json").write_text(json.dumps({"global_step": steps}))
    return Job("j", str(run_dir), {"total_steps": 10_000, "num_seeds": 1})


def _set_steps(job: Job, steps: int) -> None:
    (Path(job.run_dir) / "status.json").write_text(json.dumps({"global_step": steps}))


def test_progress_rate_counts_only_steps_trained_since_the_grid_started(tmp_path, monkeypatch):
    clock = [100.0]
    monkeypatch.setattr(runner, "time", SimpleNamespace(monotonic=lambda: clock[0]))
    job = _job(tmp_path, 5_000)  # a stopped job: its status says 5,000, its checkpoint holds 3,000
    progress = Progress([job], total_jobs=1, already_done=0)
    assert "n/a steps/s" in progress.line(0, 0, 0) and "time left n/a" in progress.line(0, 0, 0)
    clock[0] += 10
    _set_steps(job, 3_000)  # resumed: back to the checkpoint's step
    line = progress.line(0, 0, 1)
    assert "n/a steps/s" in line and "-" not in line.split("|")[1], line
    clock[0] += 10
    _set_steps(job, 3_400)
    line = progress.line(0, 0, 1)
    assert " 20 steps/s" in line, line  # 400 steps in the 20 s since the grid started
    assert "3,400/10,000 steps" in line


@pytest.mark.parametrize("steps", [0, 1_000])
def test_progress_rate_is_never_negative(tmp_path, monkeypatch, steps):
    clock = [0.0]
    monkeypatch.setattr(runner, "time", SimpleNamespace(monotonic=lambda: clock[0]))
    job = _job(tmp_path, 2_000)
    progress = Progress([job], total_jobs=1, already_done=0)
    clock[0] += 5
    _set_steps(job, steps)
    assert "n/a steps/s" in progress.line(0, 0, 1) and progress.rate() is None
    clock[0] += 5
    _set_steps(job, steps + 100)
    progress.sample()
    assert progress.rate() == pytest.approx(100 / 10)  # the 100 steps after the drop, over the 10 s
