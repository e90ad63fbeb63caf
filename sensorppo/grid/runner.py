"""Orchestration: decide what each job needs, run the rest on a backend, report progress and a summary.

Rerunning a grid skips jobs that are done, resumes interrupted ones from their checkpoint, leaves failed
ones alone unless ``retry_failed``, and never starts a job a live process holds. Each job line goes to
``OUT/grid.log``; progress (jobs done, aggregate steps/s, time left) goes to stdout.
"""

from __future__ import annotations

import contextlib
import csv
import signal
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from sensorppo.grid.backends import Backend, Finished
from sensorppo.grid.gpus import MeasureDevice, measure_device
from sensorppo.grid.jobs import Job, classify, read_json, read_record, update_record
from sensorppo.rundir import METRICS, STATUS
from sensorppo.signals import RunStopped, StopSignals
from sensorppo.util import counted, fmt_duration, open_append, utc_timestamp

# ---------------------------------------------------------------- planning


@dataclass
class Plan:
    """Jobs grouped by what the grid will do with them."""

    run: list[Job] = field(default_factory=list)
    done: list[Job] = field(default_factory=list)
    busy: list[Job] = field(default_factory=list)
    failed_kept: list[Job] = field(default_factory=list)
    damaged: dict[str, str] = field(default_factory=dict)
    """Job name -> why its records cannot be used (the job is reported and left alone; the grid goes on)."""
    kinds: dict[str, str] = field(default_factory=dict)
    """Job name -> classify() result (pending, interrupted, failed, done, busy)."""


def plan_jobs(jobs: list[Job], retry_failed: bool = False) -> Plan:
    """Classify every job (done / busy / failed / interrupted / pending) and pick those to run."""
    plan = Plan()
    for job in jobs:
        try:
            kind = classify(job)
        except (OSError, ValueError) as err:  # RunDirError, JobRecordError: one bad job, named by its file
            plan.kinds[job.name] = "damaged"
            plan.damaged[job.name] = str(err)
            continue
        plan.kinds[job.name] = kind
        if kind == "done":
            plan.done.append(job)
        elif kind == "busy":
            plan.busy.append(job)
        elif kind == "failed" and not retry_failed:
            plan.failed_kept.append(job)
        else:
            plan.run.append(job)
    return plan


# ---------------------------------------------------------------- progress


def _job_steps(job: Job) -> int:
    """Environment steps the job has done so far (all its seeds), from its status.json."""
    status = read_json(Path(job.run_dir) / STATUS) or {}
    return min(int(status.get("global_step") or 0), int(job.config["total_steps"])) * job.num_seeds


class Progress:
    """Jobs done, aggregate steps/s over all workers (from each job's status.json), time left.

    The rate counts only steps trained since this grid started: each job's step count is compared with
    the last one seen, and only increases add up. A resumed job first goes back to its checkpoint's step
    (below what its status said when it stopped); that drop is not negative progress.
    """

    def __init__(self, jobs: list[Job], total_jobs: int, already_done: int):
        self.jobs = jobs
        self.total_jobs = total_jobs
        self.already_done = already_done
        self.start = time.monotonic()
        self.last = {j.name: _job_steps(j) for j in jobs}
        self.trained = 0  # steps trained since the grid started, over all jobs
        self.steps_total = sum(j.total_steps for j in jobs)

    def sample(self) -> int:
        """Read every job's steps, add the increases since the last sample; return the steps done in all."""
        for job in self.jobs:
            now = _job_steps(job)
            self.trained += max(0, now - self.last[job.name])
            self.last[job.name] = now
        return sum(self.last.values())

    def rate(self) -> float | None:
        """Steps per second since the grid started; None until some step was trained."""
        elapsed = time.monotonic() - self.start
        return self.trained / elapsed if self.trained > 0 and elapsed > 0 else None

    def line(self, done: int, failed: int, running: int) -> str:
        steps = self.sample()
        rate = self.rate()
        speed = f"{rate:,.0f} steps/s" if rate is not None else "n/a steps/s"
        left = f"~{fmt_duration((self.steps_total - steps) / rate)} left" if rate else "time left n/a"
        return (f"[grid] {self.already_done + done}/{self.total_jobs} jobs done, {failed} failed, "
                f"{running} running | {speed} (all workers) | "
                f"{steps:,}/{self.steps_total:,} steps | {left} (training steps only)")


class GridLog:
    """Per-job lines appended to ``OUT/grid.log`` (and echoed to stdout)."""

    def __init__(self, path: Path, echo: Callable[[str], None] = print):
        self.path = path
        self.echo = echo

    def __call__(self, message: str, echo: bool = True) -> None:
        line = f"{utc_timestamp()} {message}"
        with open_append(self.path) as f:
            f.write(line + "\n")
        if echo:
            self.echo(line)


# ---------------------------------------------------------------- running


@dataclass
class Summary:
    """Outcome of one grid invocation."""

    done: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    busy: list[str] = field(default_factory=list)
    stopped: list[str] = field(default_factory=list)
    """Jobs that ended on the grid's stop signal (checkpointed; a plain rerun resumes them)."""
    not_started: int = 0
    """Jobs left unstarted because the grid was stopped."""
    stop_signal: int | None = None
    """The signal that stopped the grid (SIGINT, SIGTERM), or None."""
    interrupted: bool = False
    out: Path | None = None

    @property
    def exit_code(self) -> int:
        if self.stop_signal is not None:
            return 128 + self.stop_signal
        if self.interrupted:
            return 130
        return 1 if self.failed else 0

    def text(self) -> str:
        lines = [f"[grid] summary: {len(self.done)} done, {len(self.failed)} failed, "
                 f"{len(self.skipped)} skipped (already done)"
                 + (f", {len(self.busy)} skipped (running elsewhere)" if self.busy else "")
                 + (f", {len(self.stopped)} stopped, {self.not_started} not started"
                    if self.stop_signal is not None else "")]
        for name, error in self.failed.items():
            lines.append(f"[grid]   FAILED {name}: {error}")
        if self.stop_signal is not None:
            where = f" (--out {self.out})" if self.out is not None else ""
            lines.append(f"[grid] stopped by {signal.Signals(self.stop_signal).name}: rerun the same sensorppo grid "
                         f"command{where} to continue; stopped jobs resume from their checkpoints")
        elif self.interrupted:
            lines.append("[grid] interrupted; rerun the same command to resume")
        elif self.failed:
            lines.append("[grid] see each job's job.json and job.log; --retry-failed runs them again")
        return "\n".join(lines)


def _record_finish(fin: Finished, log: GridLog, stopping: bool = False) -> tuple[str, str | None]:
    """Settle a finished job's record; return (state, error)."""
    record = read_record(fin.job.run_dir) or {}
    result = fin.result or {}
    if result.get("state") == "busy":
        log(f"busy    {fin.job.name}: another process holds it; left alone")
        return "busy", None
    if fin.error is not None and record.get("state") not in ("done", "failed", "stopped"):
        # The process died before the job could write its own end: say how. Ended by the grid itself after a
        # second stop signal, it is stopped, not failed (its last checkpoint is whole).
        state = "stopped" if stopping else "failed"
        record = update_record(fin.job.run_dir, state=state, error=None if stopping else fin.error,
                               signal=fin.signal, exit_code=fin.exit_code, ended=utc_timestamp(), traceback=None)
    state = record.get("state", "failed")
    error = record.get("error") or fin.error
    if state == "done":
        resumed = record.get("resumed_from_step")
        extra = f", resumed from step {resumed}" if resumed else ""
        log(f"done    {fin.job.name} in {fmt_duration(record.get('duration_s') or 0)}"
            f" (attempt {record.get('attempts')}{extra})")
        return "done", None
    if state == "stopped":
        log(f"stopped {fin.job.name} by {record.get('signal') or fin.signal} (resumes from its checkpoint "
            "on the next run)")
        return "stopped", None
    log(f"failed  {fin.job.name}: {error}")
    return "failed", error or "unknown error"


def run_plan(plan: Plan, backend: Backend, out: Path, total_jobs: int, *,
             poll_s: float = 1.0, progress_every_s: float = 30.0,
             echo: Callable[[str], None] = print) -> Summary:
    """Run ``plan.run`` on ``backend`` until every job ended; return the summary."""
    log = GridLog(out / "grid.log", echo)
    summary = Summary(skipped=[j.name for j in plan.done], busy=[j.name for j in plan.busy])
    for job in plan.failed_kept:
        record = read_record(job.run_dir) or {}
        summary.failed[job.name] = f"failed earlier, not retried: {record.get('error')}"
    for name, why in plan.damaged.items():
        summary.failed[name] = f"damaged records, left alone: {why}"
        log(f"damaged {name}: {why}")
    log(f"grid    {len(plan.run)} to run, {len(plan.done)} done, {len(plan.failed_kept)} failed earlier, "
        f"{len(plan.busy)} busy; backend {backend.name}")
    for job in plan.run:
        kind = plan.kinds.get(job.name, "pending")
        record = read_record(job.run_dir) or {}
        if record.get("attempts"):  # keep the last attempt's outcome until the job starts again
            update_record(job.run_dir, queued=utc_timestamp())
        else:
            update_record(job.run_dir, name=job.name, state="pending", queued=utc_timestamp(), attempts=0)
        log(f"queued  {job.name} ({kind})", echo=False)
    progress = Progress(plan.run, total_jobs, len(plan.done))
    submitted_at = utc_timestamp()
    started: set[str] = set()
    ended: set[str] = set()
    summary.out = out
    stop = StopSignals("starting no more jobs; running jobs checkpoint and stop", on_first=backend.request_stop)
    try:
        with stop:
            backend.submit(plan.run)
            try:
                _poll(plan, backend, log, summary, progress, submitted_at, started, ended, poll_s,
                      progress_every_s, echo, stop)
            except RunStopped as second:  # a second signal: every job stops at once, keeping its checkpoint
                log(f"stop    {second.signal_name} again: stopping running jobs at once")
                backend.stop_now(second.signum)
                deadline = time.monotonic() + SECOND_STOP_WAIT_S
                with contextlib.suppress(RunStopped):  # a third signal: stop waiting, close() kills the rest
                    while backend.outstanding() and time.monotonic() < deadline:
                        _settle(backend.wait(0.5), log, summary, ended, True)
        if stop.received is not None:
            summary.stop_signal = stop.received
            summary.not_started = sum(1 for j in plan.run if j.name not in started and j.name not in ended)
            log(f"stopped by {signal.Signals(stop.received).name}: {len(summary.stopped)} stopped, "
                f"{summary.not_started} not started")
    except KeyboardInterrupt:  # where the handlers could not be installed (not the main thread)
        summary.interrupted = True
        log("interrupted; running jobs keep their checkpoints and resume on the next run")
    finally:
        backend.close()
    return summary


SECOND_STOP_WAIT_S = 30.0
"""After a second stop signal: how long the grid waits for its jobs to stop before it kills them."""


def _settle(finished: list[Finished], log: GridLog, summary: Summary, ended: set[str], stopping: bool) -> None:
    """Record each finished job in ``summary``."""
    for fin in finished:
        state, error = _record_finish(fin, log, stopping)
        ended.add(fin.job.name)
        if state == "done":
            summary.done.append(fin.job.name)
        elif state == "busy":
            summary.busy.append(fin.job.name)
        elif state == "stopped":
            summary.stopped.append(fin.job.name)
        else:
            summary.failed[fin.job.name] = error or "unknown error"


def _poll(plan: Plan, backend: Backend, log: GridLog, summary: Summary, progress: Progress, submitted_at: str,
          started: set[str], ended: set[str], poll_s: float, progress_every_s: float,
          echo: Callable[[str], None], stop: StopSignals) -> None:
    """Wait for the jobs, logging starts, ends and progress."""
    last_progress = time.monotonic()
    while backend.outstanding():
        finished = backend.wait(poll_s)
        _settle(finished, log, summary, ended, stop.received is not None)
        started.update(fin.job.name for fin in finished)
        running = 0
        for job in plan.run:  # log starts as job.json shows them, whatever the backend
            record = read_record(job.run_dir) or {}
            if record.get("state") == "running" and (record.get("started") or "") >= submitted_at:
                running += 1
                if job.name not in started:
                    started.add(job.name)
                    gpu = record.get("cuda_visible_devices")
                    log(f"start   {job.name} attempt {record.get('attempts')} on {record.get('host')} "
                        f"pid {record.get('pid')}{f' gpu {gpu}' if gpu else ''} ({record.get('backend')})")
        if finished or time.monotonic() - last_progress >= progress_every_s:
            echo(progress.line(len(summary.done), len(summary.failed), running))
            last_progress = time.monotonic()


# ---------------------------------------------------------------- dry-run estimate


@dataclass
class Estimate:
    """Measured throughput per encoder and the extrapolated cost of the jobs to run."""

    env: str
    rows: list[dict[str, Any]]
    core_hours: float
    wall_hours: float
    workers: int
    device: MeasureDevice | None = None
    """Where the probe trained (and whether that is the jobs' device); None: the CPU."""
    gpus_per_job: float = 0.0
    gpu_hours: float | None = None
    """GPU-hours when the jobs hold GPUs and the probe ran on one; None otherwise."""

    def text(self) -> str:
        where = self.device.label if self.device else "cpu"
        lines = [f"[grid] cost estimate: EXTRAPOLATED from a short measured training on {self.env}, measured "
                 f"on {where} (2 iterations per encoder, steady-state iteration timed); other envs, machine "
                 "load and learning dynamics change it (Ant is slower than Hopper)"]
        if self.device and self.device.note:
            lines.append(f"[grid]   NOTE: {self.device.note}")
        lines += [row_text(r) for r in self.rows]
        total = (f"[grid]   total ~{_hours(self.core_hours)} core-hours; ~{_hours(self.wall_hours)} h wall "
                 f"on {self.workers} workers if perfectly packed")
        if self.gpu_hours is not None:
            total += (f"; ~{_hours(self.gpu_hours)} GPU-hours at {self.gpus_per_job:g} GPU(s) per job "
                      "(each job measured alone on the GPU: jobs sharing a GPU each run slower)")
        elif self.gpus_per_job > 0:
            total += (f"; GPU-hours not estimated ({self.gpus_per_job:g} GPU(s) per job, but the probe ran on "
                      "the CPU)")
        lines.append(total)
        return "\n".join(lines)


def row_text(r: dict[str, Any]) -> str:
    gpu = f", {r['gpu_hours']:.2f} GPU-h" if r.get("gpu_hours") is not None else ""
    return (f"[grid]   {r['encoder']:<12} {r['sps']:>9,.0f} steps/s per process ({counted(r['num_seeds'], 'seed')})  "
            f"{r['jobs']:>3} jobs  {r['core_hours']:8.2f} core-h{gpu} (eval <= {r['eval_core_hours']:.2f})")


def _measure(job: Job, steps: int, device: str = "cpu") -> tuple[float, float]:
    """Train ``job``'s config on ``device`` for 2 short iterations; (process steps/s, rollout steps/s) of the 2nd."""
    from sensorppo.config import TrainConfig
    from sensorppo.train import train

    cfg = TrainConfig.from_dict(job.config)
    mb = max(1, round(cfg.num_minibatches * steps / cfg.num_steps))  # keep the minibatch size
    while steps % mb:
        mb -= 1
    with tempfile.TemporaryDirectory(prefix="sensorppo-estimate-") as tmp:
        probe = replace(cfg, num_steps=steps, total_steps=2 * steps, num_minibatches=mb, run_dir=tmp,
                        progress=False, tensorboard=False, resume=False, force=True, device=device,
                        keep_models_at=())
        t0 = time.perf_counter()
        train(probe)
        wall = time.perf_counter() - t0
        with open(Path(tmp) / METRICS, newline="") as f:
            rows = [r for r in csv.DictReader(f) if r.get("iteration") == "2"]
    k = cfg.num_seeds
    try:
        rollout, update = float(rows[0]["rollout_time"]), float(rows[0]["update_time"])
        return steps * k / (rollout + update), steps * k / rollout
    except (IndexError, KeyError, ValueError, ZeroDivisionError):
        return 2 * steps * k / wall, 2 * steps * k / wall


def estimate_cost(jobs: list[Job], workers: int, cpus_per_job: int = 1, steps: int = 256,
                  echo: Callable[[str], None] = print, gpus_per_job: float = 0.0,
                  local_unpinned: bool = False) -> Estimate:
    """Measure one short training per distinct encoder (on the first job's env) and extrapolate.

    The probe trains on the device the jobs will use when this machine has it (CUDA for jobs asking for
    ``cuda``, or ``auto`` with a GPU); otherwise on the CPU, and the estimate says so. ``gpus_per_job``
    (the GPU share each job holds) turns job hours into GPU-hours; ``local_unpinned``: local jobs without
    ``--gpus``, which see this machine's devices as the dry run does.
    """
    import gymnasium

    from sensorppo.envs.custom import EnvSpec

    env = jobs[0].config["env"]
    where = measure_device(str(jobs[0].config.get("device", "cpu")), gpus_per_job, local_unpinned)
    gpu_on = where.device == "cuda" and gpus_per_job > 0
    rows = []
    for encoder in dict.fromkeys(j.config["encoder"] for j in jobs):
        mine = [j for j in jobs if j.config["encoder"] == encoder]
        probe = next((j for j in mine if j.config["env"] == env), mine[0])
        probe = replace(probe, config={**probe.config, "env": env})
        echo(f"[grid] measuring {encoder} on {env} ({min(steps, probe.config['num_steps'])} steps x 2 "
             f"iterations, {counted(probe.num_seeds, 'seed')}) on {where.label} ...")
        sps, rollout_sps = _measure(probe, min(steps, int(probe.config["num_steps"])), where.device)
        train_s = sum(j.total_steps for j in mine) / sps
        # The probe made the env, so its modules are imported; MODULE:ENV_ID is registered as ENV_ID.
        max_len = gymnasium.spec(EnvSpec(env).registered_id).max_episode_steps or 1000
        # Upper bound: every episode runs to the time limit, at the rollout rate.
        eval_steps = sum((j.eval_episodes * (len(j.eval_failures) + len(j.eval_sweep))
                          + j.eval_at_episodes * len(j.eval_at_failures) * len(j.eval_at_steps)) * max_len * j.num_seeds
                         for j in mine)
        eval_s = eval_steps / rollout_sps
        rows.append({"encoder": encoder, "sps": sps, "num_seeds": probe.num_seeds, "jobs": len(mine),
                     "core_hours": (train_s + eval_s) * cpus_per_job / 3600,
                     "eval_core_hours": eval_s * cpus_per_job / 3600,
                     "gpu_hours": (train_s + eval_s) * gpus_per_job / 3600 if gpu_on else None})
        echo(row_text(rows[-1]))
    core_hours = sum(r["core_hours"] for r in rows)
    gpu_hours = sum(r["gpu_hours"] for r in rows) if gpu_on else None
    return Estimate(env, rows, core_hours, core_hours / (max(workers, 1) * cpus_per_job), workers,
                    device=where, gpus_per_job=gpus_per_job, gpu_hours=gpu_hours)


def _hours(value: float) -> str:
    """Hours with enough digits that a small grid does not print as 0."""
    if value >= 10:
        return f"{value:,.0f}"
    if value >= 0.1:
        return f"{value:.2f}"
    return f"{value:.5f}"
