"""Where jobs run: local processes, a Ray cluster, or Slurm through submitit.

Every backend runs the same :func:`sensorppo.grid.jobs.run_job` and reports each finished job as a
:class:`Finished`, with ``error`` set when the process running it died (a signal, a non-zero exit, a lost
Ray worker, a Slurm job that timed out or was cancelled) before the job could record its own end.

GPUs: the local backend pins each job process to one id of ``gpus`` (``CUDA_VISIBLE_DEVICES``); Ray tasks
declare ``num_gpus=gpus_per_job`` and Ray sets their ``CUDA_VISIBLE_DEVICES``; Slurm jobs ask for
``gpus_per_job`` GPUs per task (or a raw ``--gres``).
"""

from __future__ import annotations

import math
import multiprocessing as mp
import multiprocessing.connection
import os
import signal
import sys
import time
from abc import ABC, abstractmethod
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sensorppo.grid.gpus import GpuSlots, check_ray_task_gpus, within_inherited_mask
from sensorppo.grid.jobs import Job, run_job
from sensorppo.util import thread_count

BACKENDS = ("local", "ray", "slurm")
SLURM_CLUSTERS = ("slurm", "local", "debug")


@dataclass
class Finished:
    """A job whose process ended: its returned record, or how the process was lost."""

    job: Job
    result: dict[str, Any] | None = None
    error: str | None = None
    signal: str | None = None
    exit_code: int | None = None


class Backend(ABC):
    """Runs jobs; the runner submits them all, then calls :meth:`wait` until none is outstanding."""

    name: str

    @abstractmethod
    def submit(self, jobs: list[Job]) -> None:
        """Queue ``jobs`` (the backend decides when each starts)."""

    @abstractmethod
    def wait(self, timeout: float) -> list[Finished]:
        """Block up to ``timeout`` seconds; return the jobs that ended since the last call."""

    @abstractmethod
    def outstanding(self) -> int:
        """Jobs submitted that have not yet been returned by :meth:`wait`."""

    def close(self) -> None:  # noqa: B027 (optional hook)
        """Release resources (kill what still runs when the grid is interrupted)."""

    stop_signal: int | None = None
    """The stop signal the grid received (:meth:`request_stop`); no job starts after it."""

    def request_stop(self, signum: int) -> None:
        """Start no more jobs. Called from the grid's signal handler, so it only sets a flag; the backend
        passes the stop on to running jobs at its next :meth:`wait`."""
        self.stop_signal = signum

    def stop_now(self, signum: int) -> None:  # noqa: B027 (optional hook)
        """A second stop signal: pass it on, so running jobs stop at once (their last checkpoint stays)."""


def _package_on_pythonpath() -> None:
    """Make ``sensorppo`` importable in worker processes started by other programs (submitit, Ray)."""
    root = str(Path(__file__).resolve().parents[2])
    parts = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    if root not in parts:
        os.environ["PYTHONPATH"] = os.pathsep.join([root, *parts])


def _signal_name(code: int) -> str:
    try:
        return signal.Signals(code).name
    except ValueError:
        return f"signal {code}"


# ---------------------------------------------------------------- local


def _watch_parent(parent: int) -> None:
    """SIGTERM this process (a checkpointed stop) when the grid that started it is gone."""
    import threading

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, daemon=True, name="grid-parent-watch").start()


def _child_main(job: Job, gpu: str | None = None, parent: int | None = None) -> None:
    # A process group of its own: Ctrl-C at the terminal reaches the grid only, which passes the stop on
    # exactly once (a job that got the terminal's signal and the grid's would take them as two: stop at
    # once, not after checkpointing). If the grid dies without passing it on, the watch stops the job.
    os.setpgrp()
    if parent is not None:
        _watch_parent(parent)
    if gpu is not None:
        # Set before anything in this fresh process touches CUDA: the job then sees only this GPU, as
        # cuda:0. PCI bus order makes the ids those nvidia-smi prints (CUDA's default order differs).
        os.environ.setdefault("CUDA_DEVICE_ORDER", "PCI_BUS_ID")
        os.environ["CUDA_VISIBLE_DEVICES"] = gpu
    run_job(job, "local")


class LocalBackend(Backend):
    """One fresh process per job (spawn), at most ``workers`` at a time: a crash costs only that job.

    With ``gpus`` each job process sees exactly one of them (``CUDA_VISIBLE_DEVICES``), the one running the
    fewest jobs at its start; with more workers than GPUs, several jobs share a GPU.
    """

    name = "local"

    def __init__(self, workers: int | None = None, gpus: tuple[str, ...] | None = None):
        self.workers = max(1, workers or os.cpu_count() or 1)
        self.ctx = mp.get_context("spawn")
        self.queue: deque[Job] = deque()
        self.running: dict[int, tuple[Job, mp.process.BaseProcess, str | None]] = {}
        self.signalled: dict[int, int] = {}
        """pid -> stop signals passed on to that job process (one per signal the grid received)."""
        self.wanted = 0  # stop signals received by the grid
        # Ids index into an inherited CUDA_VISIBLE_DEVICES (a Slurm allocation, a container), not past it.
        self.slots = (GpuSlots(within_inherited_mask(gpus, os.environ.get("CUDA_VISIBLE_DEVICES")))
                      if gpus else None)

    def submit(self, jobs: list[Job]) -> None:
        self.queue.extend(jobs)

    def request_stop(self, signum: int) -> None:
        super().request_stop(signum)
        self.wanted = 1

    def stop_now(self, signum: int) -> None:
        self.stop_signal = signum
        self.wanted = 2
        self._pass_on()

    def _pass_on(self) -> None:
        """Send each running job process the stop signals it has not had yet (one per signal received)."""
        if self.stop_signal is None:
            return
        for _, proc, _ in list(self.running.values()):
            if proc.pid is not None and proc.is_alive():
                while self.signalled.get(proc.pid, 0) < self.wanted:
                    os.kill(proc.pid, self.stop_signal)
                    self.signalled[proc.pid] = self.signalled.get(proc.pid, 0) + 1

    def _fill(self) -> None:
        while self.queue and len(self.running) < self.workers and self.stop_signal is None:
            job = self.queue.popleft()
            gpu = self.slots.acquire() if self.slots else None
            proc = self.ctx.Process(target=_child_main, args=(job, gpu, os.getpid()), name=f"grid:{job.name}")
            proc.start()
            self.running[proc.sentinel] = (job, proc, gpu)

    def wait(self, timeout: float) -> list[Finished]:
        self._fill()
        if self.stop_signal is not None:
            self.queue.clear()  # stopping: the jobs not started stay as they are, for the next run
        if not self.running:
            return []
        deadline = time.monotonic() + timeout
        while True:  # in short slices, so a stop signal reaches the jobs within 0.1 s
            self._pass_on()
            ready = mp.connection.wait(list(self.running), timeout=max(0.0, min(0.1, deadline - time.monotonic())))
            if ready or time.monotonic() >= deadline:
                break
        done = []
        for sentinel in ready:
            job, proc, gpu = self.running.pop(sentinel)
            if self.slots and gpu is not None:
                self.slots.release(gpu)
            proc.join()
            code = proc.exitcode or 0
            if code < 0:
                done.append(Finished(job, error=f"killed by {_signal_name(-code)}",
                                     signal=_signal_name(-code), exit_code=code))
            elif code > 0:
                done.append(Finished(job, error=f"worker process exited with code {code}", exit_code=code))
            else:
                done.append(Finished(job))
        self._fill()
        return done

    def outstanding(self) -> int:
        return len(self.queue) + len(self.running)

    def close(self) -> None:
        for _, proc, _ in self.running.values():
            if proc.is_alive():
                proc.terminate()
        for _, proc, _ in self.running.values():
            proc.join(timeout=10)
        self.running.clear()
        self.queue.clear()


# ---------------------------------------------------------------- ray


def run_ray_job(job: Job, backend: str = "ray") -> dict:
    """A Ray task: :func:`run_job`, after checking that a job asking for CUDA was given a GPU."""
    check_ray_task_gpus(str(job.config.get("device", "cpu")), dict(os.environ))
    return run_job(job, backend)


class RayBackend(Backend):
    """Ray tasks over :func:`run_job`, each declaring ``cpus_per_job`` CPUs and ``gpus_per_job`` GPUs.

    Ray packs tasks by those declarations and sets each task's ``CUDA_VISIBLE_DEVICES`` to the GPU(s) it
    was given; ``gpus_per_job=0.25`` runs four jobs on each GPU.
    """

    name = "ray"

    def __init__(self, address: str | None = None, cpus_per_job: float = 1, workers: int | None = None,
                 gpus_per_job: float = 0.0, retries: int = 2):
        try:
            import ray
        except ImportError:
            raise RuntimeError("the ray backend needs ray: pip install 'ray[default]'") from None
        self.ray = ray
        self.owns_ray = False
        self.local_instance = False  # a Ray instance started here, whose GPUs are this machine's
        if not ray.is_initialized():
            _package_on_pythonpath()
            # Ray sizes its workers' OpenMP pools from this unless it is set.
            os.environ.setdefault("OMP_NUM_THREADS", str(thread_count()))
            if address:
                ray.init(address=address)
            else:  # a local instance sized like the local backend
                ray.init(num_cpus=workers or os.cpu_count(), include_dashboard=False)
                self.local_instance = True
            self.owns_ray = True
        if gpus_per_job > 0:
            self._check_gpus(gpus_per_job)
        # A task whose worker dies (node lost, OOM kill) is retried and resumes from the run's checkpoint;
        # an exception raised by the job is its result (recorded as failed), not retried.
        self.remote = ray.remote(run_ray_job).options(num_cpus=cpus_per_job, num_gpus=gpus_per_job,
                                                  max_retries=int(retries), retry_exceptions=False)
        self.refs: dict[Any, Job] = {}
        self.cancelled = False

    def _check_gpus(self, gpus_per_job: float) -> None:
        """Refuse GPU tasks a Ray instance of ours could never place (they would wait forever)."""
        have = float(self.ray.cluster_resources().get("GPU", 0))
        if have >= gpus_per_job:
            return
        message = (f"--gpus-per-job {gpus_per_job:g}: the Ray cluster has {have:g} GPU(s), so no job could "
                   "start")
        if self.local_instance:
            self.ray.shutdown()
            raise RuntimeError(f"{message}; the local Ray instance found no (or too few) GPUs on this "
                               "machine: join a GPU cluster with --ray-address, or use --gpus-per-job 0")
        # A joined cluster may add GPU nodes later (autoscaling); say so and go on.
        print(f"[grid] warning: {message} until GPU nodes join", file=sys.stderr)

    def submit(self, jobs: list[Job]) -> None:
        for job in jobs:
            self.refs[self.remote.remote(job, "ray")] = job

    def wait(self, timeout: float) -> list[Finished]:
        if self.stop_signal is not None and not self.cancelled:
            # Tasks not started never start; running ones get Ray's KeyboardInterrupt (SIGINT), which
            # train takes as a stop signal: checkpoint, stop, job.json "stopped".
            self.cancelled = True
            for ref in self.refs:
                self.ray.cancel(ref, force=False)
        if not self.refs:
            return []
        ready, _ = self.ray.wait(list(self.refs), num_returns=len(self.refs), timeout=timeout)
        done = []
        for ref in ready:
            job = self.refs.pop(ref)
            try:
                done.append(Finished(job, result=self.ray.get(ref)))
            except Exception as err:  # worker died (signal, OOM kill, node lost)
                done.append(Finished(job, error=f"ray task lost: {type(err).__name__}: {err}"))
        return done

    def outstanding(self) -> int:
        return len(self.refs)

    def close(self) -> None:
        for ref in self.refs:
            self.ray.cancel(ref, force=True)
        self.refs.clear()
        if self.owns_ray:
            self.ray.shutdown()


# ---------------------------------------------------------------- slurm (submitit)


def slurm_parameters(cluster: str = "slurm", partition: str | None = None, time_min: int = 1440,
                     cpus_per_job: int = 1, workers: int | None = None, mem_gb: float | None = None,
                     gpus_per_job: float = 0.0, gres: str | None = None) -> dict[str, Any]:
    """The ``AutoExecutor.update_parameters`` of a grid's Slurm jobs (one task per job).

    GPUs: ``slurm_gpus_per_task`` (sbatch ``--gpus-per-task``) on Slurm, or a raw ``slurm_gres`` (sbatch
    ``--gres``) that then replaces it, for clusters that want ``gpu:<type>:N`` or GPU shards; submitit's
    local executor takes ``gpus_per_node`` and sets ``CUDA_VISIBLE_DEVICES`` of each job from it.
    """
    if gpus_per_job and not gres and gpus_per_job != int(gpus_per_job):
        raise ValueError(f"--gpus-per-job {gpus_per_job:g}: Slurm allocates whole GPUs; use a whole number, "
                         "or ask for GPU shards with --slurm-gres (e.g. shard:1) where the cluster has them")
    params: dict[str, Any] = {"timeout_min": int(time_min), "cpus_per_task": int(cpus_per_job),
                              "name": "sensorppo-grid", "nodes": 1, "tasks_per_node": 1}
    if cluster == "slurm":
        if partition:
            params["slurm_partition"] = partition
        if workers:
            params["slurm_array_parallelism"] = int(workers)
        if mem_gb:
            params["mem_gb"] = mem_gb
        if gres:
            params["slurm_gres"] = gres
        elif gpus_per_job:
            params["slurm_gpus_per_task"] = int(gpus_per_job)
    elif gpus_per_job:
        params["gpus_per_node"] = math.ceil(gpus_per_job)
    return params


class SlurmBackend(Backend):
    """submitit job arrays (``map_array``); ``cluster="local"`` or ``"debug"`` run here without Slurm.

    On Slurm all jobs go in one array, ``workers`` capping how many run at once. submitit's local
    executor starts every job of an array at once, so here jobs are submitted ``workers`` at a time.
    """

    name = "slurm"

    def __init__(self, folder: str | Path, cluster: str = "slurm", partition: str | None = None,
                 time_min: int = 1440, cpus_per_job: int = 1, workers: int | None = None,
                 mem_gb: float | None = None, gpus_per_job: float = 0.0, gres: str | None = None,
                 requeues: int = 3):
        import submitit

        from sensorppo.grid.requeue import RequeueingJob

        if cluster not in SLURM_CLUSTERS:
            raise ValueError(f"slurm cluster {cluster!r} is not one of {', '.join(SLURM_CLUSTERS)}")
        params = slurm_parameters(cluster, partition, time_min, cpus_per_job, workers, mem_gb, gpus_per_job, gres)
        _package_on_pythonpath()
        self.cluster = cluster
        # Requeued on time limit or preemption up to ``requeues`` times (submitit's max_num_timeout).
        self.executor = submitit.AutoExecutor(folder=str(folder), cluster=cluster,
                                              slurm_max_num_timeout=int(requeues),
                                              local_max_num_timeout=int(requeues))
        self.job_fn = RequeueingJob()
        self.executor.update_parameters(**params)
        self.window = None if cluster == "slurm" else max(1, workers or os.cpu_count() or 1)
        self.queue: deque[Job] = deque()
        self.jobs: list[tuple[Job, Any]] = []
        self.cancelled_pending = False

    def submit(self, jobs: list[Job]) -> None:
        self.queue.extend(jobs)
        self._fill()

    def _fill(self) -> None:
        if self.stop_signal is not None:  # stopping: nothing new is submitted, queued jobs never start
            if not self.cancelled_pending:
                self.cancelled_pending = True
                self.queue.clear()
                for _, handle in self.jobs:
                    if _slurm_state(handle) == "PENDING":
                        handle.cancel(check=False)
            return
        free = len(self.queue) if self.window is None else self.window - len(self.jobs)
        batch = [self.queue.popleft() for _ in range(min(free, len(self.queue)))]
        if batch:
            handles = self.executor.map_array(self.job_fn, batch, [self.name] * len(batch))
            self.jobs.extend(zip(batch, handles, strict=True))

    def wait(self, timeout: float) -> list[Finished]:
        deadline = time.monotonic() + timeout
        while True:
            done = []
            for pair in list(self.jobs):
                job, handle = pair
                if self.cluster == "debug" or handle.done():  # debug jobs run inside done()/result()
                    self.jobs.remove(pair)
                    try:
                        done.append(Finished(job, result=handle.result()))
                    except Exception as err:  # timed out, cancelled, killed, node failure
                        done.append(Finished(job, error=f"submitit job {handle.job_id} ended without a "
                                                        f"result: {_first_line(err)}"))
            self._fill()
            if done or not self.jobs or time.monotonic() >= deadline:
                return done
            time.sleep(min(0.5, max(0.0, deadline - time.monotonic())))

    def outstanding(self) -> int:
        return len(self.queue) + len(self.jobs)

    def close(self) -> None:
        for _, handle in self.jobs:
            try:
                handle.cancel(check=False)
            except Exception as err:  # best effort while shutting down
                print(f"[grid] could not cancel submitit job {handle.job_id}: {err}", file=sys.stderr)
        self.jobs.clear()
        self.queue.clear()


def _slurm_state(handle: Any) -> str:
    try:
        return str(handle.state)
    except Exception:  # best effort: an unknown state is left alone
        return "UNKNOWN"


def _first_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0] if text else ''}"
