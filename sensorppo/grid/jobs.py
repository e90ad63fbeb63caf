"""The one job function every backend runs, and the ``job.json`` record it keeps.

A job trains the seeds of one (env, encoder, failure) cell in one process with
:func:`sensorppo.train.train` and then evaluates them with :func:`sensorppo.analysis.evaluate.evaluate_run`.
Its directory is an ordinary run directory plus:

- ``job.json``: state (pending | running | done | failed | stopped), attempts, start/end times, error and
  traceback (or the signal that killed the process), backend, host, pid, the ``CUDA_VISIBLE_DEVICES``
  the process was given, the step a resume started from, and a short history of earlier attempts.
- ``job.log``: the job's stdout/stderr (training progress lines), one header per attempt.
- ``.sensorppo.lock``: the run directory's one-writer lock (:mod:`sensorppo.rundir.lock`), held while a
  process works on the job (train and evaluate inside take the same lock again), so a rerun can tell a
  live job from one whose process died; the kernel drops it when the process dies, however it dies.
  Directories of earlier versions have ``.job.lock`` instead; it is honoured the same way.

Test hooks (environment variables, comma-separated job names such as ``Hopper-v4/mlp/none/seeds-1-1``):
``SENSORPPO_GRID_FAIL_JOB`` makes the named jobs raise before training; ``SENSORPPO_GRID_KILL_JOB``
makes the named jobs SIGKILL their own process as soon as their first checkpoint of this attempt exists.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import threading
import time
import traceback
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sensorppo import rundir
from sensorppo.signals import STOP_SIGNALS, RunStopped
from sensorppo.util import configure_threads, open_append, read_json, utc_timestamp

JOB_FILE = rundir.JOB
LOG_FILE = rundir.JOB_LOG
FAIL_HOOK = "SENSORPPO_GRID_FAIL_JOB"
KILL_HOOK = "SENSORPPO_GRID_KILL_JOB"
STATES = ("pending", "running", "done", "failed", "stopped")
"""``stopped``: ended on a stop signal (the grid's Ctrl-C, SIGTERM) after checkpointing; a plain rerun
resumes it (only ``failed`` waits for ``--retry-failed``)."""


@dataclass(frozen=True, eq=False)
class Job:
    """One grid cell: the seeds of one (env, encoder, failure) trained together in one process."""

    name: str
    """Relative path inside the grid directory: ``<env>/<encoder>/<failure>/seeds-<a>-<b>``."""
    run_dir: str
    config: dict[str, Any]
    """``TrainConfig.to_dict()`` of the run (``resume`` is decided when the job starts)."""
    eval_failures: tuple[str, ...] = ("none", "paper")
    eval_episodes: int = 100
    eval_seed: int = 1_000_000
    eval_sweep: tuple[float, ...] = ()
    """Availability levels the final model is also evaluated at (rows ``CONDITION@LEVEL`` in eval.csv)."""
    eval_at_steps: tuple[int, ...] = ()
    """Steps of kept snapshots evaluated too (``eval-at-STEP.csv``), ``eval_at_episodes`` each under
    ``eval_at_failures``."""
    eval_at_episodes: int = 50
    eval_at_failures: tuple[str, ...] = ("none", "paper")
    trust_checkpoint: bool = False
    """Admit the earlier formats' numpy types in checkpoints of any format (``sensorppo grid --trust-checkpoint``)."""

    @property
    def num_seeds(self) -> int:
        return int(self.config["num_seeds"])

    @property
    def total_steps(self) -> int:
        """Environment steps of the job: per-seed steps times seeds."""
        return int(self.config["total_steps"]) * self.num_seeds


# ---------------------------------------------------------------- records


_RECORD_TYPES: dict[str, tuple[type, ...]] = {
    "name": (str,), "state": (str,), "attempts": (int,), "error": (str,), "history": (list,), "host": (str,),
    "pid": (int,), "started": (str,), "ended": (str,), "queued": (str,), "backend": (str,),
    "resumed_from_step": (int,), "exit_code": (int,), "signal": (str,),
}
"""job.json keys read by the grid and their JSON types (each may also be null)."""


class JobRecordError(rundir.RunDirError):
    """A job's records (job.json, status.json, the directory itself) are damaged or hostile."""


def read_record(run_dir: str | Path) -> dict[str, Any] | None:
    """The job's ``job.json``, or None when it has none (or it is torn: a write cut short is redone).

    A record that parses but holds the wrong shape (not an object, a wrong-typed key, an unknown state) is
    :class:`JobRecordError`, naming the file and key: the grid reports that one job and goes on."""
    path = Path(run_dir) / JOB_FILE
    if path.is_symlink():
        raise JobRecordError(f"{path} is a symbolic link; sensorppo reads no record through a link")
    record = read_json(path)
    if record is None:
        return None
    if not isinstance(record, dict):
        raise JobRecordError(f"{path} holds a JSON {type(record).__name__}, expected an object")
    for key, types in _RECORD_TYPES.items():
        value = record.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, types)):
            raise JobRecordError(f"{path}: key {key!r} must be {types[0].__name__} or null, got "
                                 f"{json.dumps(value)[:60]}")
    if record.get("state") is not None and record["state"] not in STATES:
        raise JobRecordError(f"{path}: key 'state' must be one of {', '.join(STATES)}, got {record['state']!r}")
    return record


def write_record(run_dir: str | Path, record: dict[str, Any]) -> None:
    """Write ``job.json`` atomically; the grid and the job process both write it, so each process
    uses a temporary file of its own."""
    rundir.create(run_dir, "sensorppo grid")  # a new job directory is marked as sensorppo's
    rundir.write_json(Path(run_dir) / JOB_FILE, record, per_process=True, sort_keys=True)


def update_record(run_dir: str | Path, **changes: Any) -> dict[str, Any]:
    """Merge ``changes`` into ``job.json`` (creating it) and return the new record."""
    record = read_record(run_dir) or {}
    record.update(changes)
    write_record(run_dir, record)
    return record


# ---------------------------------------------------------------- liveness


def is_live(run_dir: str | Path) -> bool:
    """True when some process holds the job's run-directory lock, i.e. is working on it right now."""
    return rundir.is_locked(run_dir)


# ---------------------------------------------------------------- classification


def _config_matches(run_dir: Path, config: dict[str, Any]) -> bool:
    """Whether the run directory's config.json describes the same experiment as ``config``."""
    from sensorppo.config import TrainConfig

    saved = read_json(run_dir / rundir.CONFIG)
    if saved is None:
        return False
    try:
        return TrainConfig.from_dict(saved).comparable() == TrainConfig.from_dict(config).comparable()
    except (TypeError, ValueError):
        return False


def training_finished(job: Job) -> bool:
    """The run's training is complete (status done, model.pt written, same config)."""
    run_dir = Path(job.run_dir)
    status = read_json(run_dir / rundir.STATUS) or {}
    return (status.get("state") == "done" and (run_dir / rundir.MODEL).exists()
            and _config_matches(run_dir, job.config))


def is_complete(job: Job) -> bool:
    """Training and evaluation of the job are both on disk for this job's config.

    A job that was trained and evaluated stays complete when its weights are removed afterwards (results
    committed to a repository keep status.json, config.json, metrics and eval.csv, not model.pt).
    """
    record = read_record(job.run_dir) or {}
    run_dir = Path(job.run_dir)
    evaluated = job.eval_episodes == 0 or ((run_dir / rundir.EVAL).exists() and all(
        (run_dir / rundir.eval_name(at)).exists() for at in job.eval_at_steps))
    if record.get("state") != "done" or not evaluated:
        return False
    if training_finished(job):
        return True
    status = read_json(run_dir / rundir.STATUS) or {}
    pruned = job.eval_episodes > 0 and not (run_dir / rundir.MODEL).exists()
    return pruned and status.get("state") == "done" and _config_matches(run_dir, job.config)


def _refuse_linked_path(job: Job) -> None:
    """:class:`JobRecordError` when a folder between the grid directory and the job's (``Hopper-v4/``,
    ``mlp/`` ...) is a symbolic link: a grid directory from elsewhere may route a job's writes out of it."""
    run_dir, parts = Path(job.run_dir), Path(job.name).parts
    if len(run_dir.parts) < len(parts) or tuple(run_dir.parts[-len(parts):]) != parts:
        return  # a job made by hand, not under a grid directory
    node = Path(*run_dir.parts[: len(run_dir.parts) - len(parts)])
    for part in parts[:-1]:
        node = node / part
        if node.is_symlink():
            raise JobRecordError(f"{node} is a symbolic link (to {os.readlink(node)!r}); the grid writes only "
                                 f"into real directories")


def classify(job: Job) -> str:
    """What a (re)run should do with ``job``.

    done: finished, skip. busy: a live process holds it, skip. failed: failed before (rerun only when
    asked). stopped: ended on a stop signal; resume it. interrupted: started but its process is gone, or a
    checkpoint exists; resume it. pending: never started.
    """
    run_dir = Path(job.run_dir)
    _refuse_linked_path(job)
    if run_dir.is_dir() or run_dir.is_symlink():
        rundir.refuse_links(run_dir, "grid")  # a job directory shipped with links is damaged, not resumed
        rundir.read_status(run_dir)  # a damaged status.json is named here, before any decision
    if is_complete(job):
        return "done"
    if is_live(run_dir):
        return "busy"
    state = (read_record(run_dir) or {}).get("state")
    if state in ("failed", "stopped"):
        return state
    if state in ("running", "done") or _has_checkpoint(run_dir):
        return "interrupted"
    return "pending"


# ---------------------------------------------------------------- test hooks


def _hooked(var: str, name: str) -> bool:
    return name in {n.strip() for n in os.environ.get(var, "").split(",") if n.strip()}


def _kill_after_first_checkpoint(run_dir: Path, started: float) -> threading.Event:
    """Watch for this attempt's first checkpoint, then SIGKILL the process (simulates a hard crash).

    Setting the returned event stops the watch (a reused worker process must outlive the job).
    """
    ckpt = run_dir / rundir.CHECKPOINTS / rundir.LAST
    stop = threading.Event()

    def watch() -> None:
        while not stop.wait(0.005):
            with contextlib.suppress(OSError):
                if ckpt.stat().st_mtime >= started:
                    os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=watch, daemon=True).start()
    return stop


# ---------------------------------------------------------------- the job function


def _has_checkpoint(run_dir: Path) -> bool:
    return any((run_dir / rundir.CHECKPOINTS / n).exists() for n in (rundir.LAST, rundir.PREVIOUS))


def _checkpoint_step(run_dir: Path, trust: bool = False) -> int | None:
    from sensorppo.checkpoint import CheckpointError, load_resume_checkpoint

    try:
        return int(load_resume_checkpoint(run_dir / rundir.CHECKPOINTS, trust=trust)[0]["global_step"])
    except CheckpointError:  # none usable: train reports it
        return None


def _history_entry(record: dict[str, Any]) -> dict[str, Any]:
    keys = ("attempts", "state", "started", "ended", "error", "signal", "backend", "host", "cuda_visible_devices")
    return {k: record.get(k) for k in keys}


def run_job(job: Job, backend: str = "local") -> dict[str, Any]:
    """Train and evaluate one job in this process; record everything in ``job.json``; never raise.

    Resumes from ``checkpoints/last.pt`` when it exists, evaluates only when training already finished.
    Returns the final record (``state`` done or failed; ``busy`` when another process holds the job).
    """
    # The entry point of every job process (local, Ray, Slurm): SENSORPPO_THREADS, default 1 (more
    # threads per process are several times slower on small models).
    configure_threads()

    run_dir = Path(job.run_dir)
    rundir.create(run_dir, "sensorppo grid")
    try:
        rundir.lock.acquire(run_dir, f"grid job {job.name} ({backend})")
    except rundir.RunDirBusy:
        return {"name": job.name, "state": "busy"}
    try:
        previous = read_record(run_dir) or {}
        history = list(previous.get("history", []))
        if previous.get("attempts"):
            history.append(_history_entry(previous))
        started = time.time()
        record: dict[str, Any] = {
            "name": job.name, "state": "running", "attempts": int(previous.get("attempts", 0)) + 1,
            "started": utc_timestamp(), "ended": None, "duration_s": None, "error": None, "traceback": None,
            "signal": None, "exit_code": None, "backend": backend, "host": socket.gethostname(),
            "pid": os.getpid(), "resumed_from_step": None, "history": history[-10:],
            # The GPU(s) the backend gave this process (None: not set, the process sees every GPU).
            "cuda_visible_devices": os.environ.get("CUDA_VISIBLE_DEVICES"),
        }
        write_record(run_dir, record)
        with open_append(run_dir / LOG_FILE, buffering=1) as log, \
                contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
            try:
                with _stop_on_signal(backend):
                    _run(job, run_dir, record, started)
                record["state"] = "done"
            except RunStopped as err:  # checkpointed by train (or stopped outside training): resumable
                record["state"], record["signal"] = "stopped", err.signal_name
                record["error"] = None
                print(f"stopped by {err.signal_name}: {err}", flush=True)
            except Exception as err:
                record["state"] = "failed"
                record["error"] = f"{type(err).__name__}: {err}"
                record["traceback"] = traceback.format_exc()
                print(record["traceback"], flush=True)
        record["ended"] = utc_timestamp()
        record["duration_s"] = round(time.time() - started, 3)
        write_record(run_dir, record)
        return record
    finally:
        rundir.lock.release(run_dir)


@contextlib.contextmanager
def _stop_on_signal(backend: str) -> Iterator[None]:
    """In a local job process: SIGINT/SIGTERM outside training (during evaluation, between the two) stops the
    job at once with :class:`RunStopped`; during training, train's own handler checkpoints first.
    Other backends keep their schedulers' signal handling (Slurm's requeue, Ray's cancel)."""
    if backend != "local" or threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum: int, frame: object) -> None:
        raise RunStopped(signum)

    previous = {sig: signal.signal(sig, stop) for sig in STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _run(job: Job, run_dir: Path, record: dict[str, Any], started: float) -> None:
    # Everything the job will run is imported now, so a job runs one version of the code from start to
    # end even when the installed package changes while it trains (an editable install under a grid).
    from sensorppo.analysis.evaluate import evaluate_run
    from sensorppo.config import TrainConfig
    from sensorppo.envs.custom import allow_spec

    cfg = TrainConfig.from_dict(job.config)
    allow_spec(cfg.env_spec)  # the job's config comes from the user's grid spec, not from a record
    finished = training_finished(job)
    step = None if finished else _checkpoint_step(run_dir, job.trust_checkpoint)
    record["resumed_from_step"] = step
    write_record(run_dir, record)
    what = "evaluation only" if finished else (f"resume from step {step}" if step else "fresh start")
    print(f"=== attempt {record['attempts']} {record['started']} on {record['host']} "
          f"({record['backend']}): {what} ===", flush=True)
    if _hooked(FAIL_HOOK, job.name):
        raise RuntimeError(f"injected failure ({FAIL_HOOK} names {job.name})")
    stop_watch = _kill_after_first_checkpoint(run_dir, started) if _hooked(KILL_HOOK, job.name) else None
    try:
        if not finished:
            from sensorppo.train import train

            # Resume from a checkpoint when there is one; a run that never reached one starts over. A run
            # that finished but whose weights were pruned (and whose evaluation is missing) trains again:
            # --force replaces only sensorppo's own files, job.json and job.log stay.
            pruned = ((read_json(run_dir / rundir.STATUS) or {}).get("state") == "done"
                      and not (run_dir / rundir.MODEL).exists() and _config_matches(run_dir, job.config))
            resume = _has_checkpoint(run_dir) and not pruned
            train(TrainConfig.from_dict({**cfg.to_dict(), "resume": resume, "force": pruned and not resume,
                                         "trust_checkpoint": job.trust_checkpoint}))
    finally:
        if stop_watch is not None:
            stop_watch.set()
    if job.eval_episodes > 0:

        # Snapshots first: they are cheaper, and eval.csv's presence is what marks the final evaluation done.
        for at in job.eval_at_steps:
            evaluate_run(run_dir, eval_failures=list(job.eval_at_failures), episodes=job.eval_at_episodes,
                         eval_seed=job.eval_seed, at=at)
        evaluate_run(run_dir, eval_failures=list(job.eval_failures), episodes=job.eval_episodes,
                     eval_seed=job.eval_seed, sweep_availability=job.eval_sweep)
