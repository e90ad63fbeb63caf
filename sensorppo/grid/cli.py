"""``sensorppo grid``: run a study's grid of jobs on a local pool, Ray or Slurm.

``GridArgs`` is a tyro-ready dataclass; :func:`run_grid` returns the process exit code (0: every job
done; 1: some job failed; 2: invalid spec or arguments; 128 + signal number, 130 for SIGINT (Ctrl-C) and 143
for SIGTERM: stopped, running jobs checkpointed and recorded ``stopped``, which a plain rerun resumes).
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from sensorppo.cli_parse import empty_default_hint
from sensorppo.grid.backends import Backend, LocalBackend, RayBackend, SlurmBackend
from sensorppo.grid.gpus import GpuError, cuda_index, gpu_list_text, gres_gpu_count, parse_gpu_list
from sensorppo.grid.jobs import Job
from sensorppo.grid.runner import estimate_cost, plan_jobs, run_plan
from sensorppo.grid.spec import (
    GridSpec,
    SpecError,
    expand_jobs,
    load_spec,
    seed_chunks,
    seeds_per_job,
    with_overrides,
)
from sensorppo.rundir import RunDirError, refuse_links, write_json
from sensorppo.util import counted


@dataclass
class GridArgs:
    """Run (or resume) an experiment grid: every (env, encoder, failure) cell, its seeds, then evaluation."""

    spec: str = "smoke"
    """A shipped spec (smoke, laptop, paper) or a path to a TOML spec file."""
    out: str | None = None
    """Grid directory (one run directory per job); default runs/grid-<spec name>."""
    backend: Literal["local", "ray", "slurm"] = "local"
    """local: a process per job on this machine; ray: Ray tasks; slurm: submitit job arrays."""
    workers: int | None = None
    """Jobs running at once (local: default os.cpu_count(); slurm: array parallelism)."""
    envs: tuple[str, ...] | None = None
    """Replace the spec's envs axis (space or comma separated)."""
    encoders: tuple[str, ...] | None = None
    """Replace the spec's encoders axis."""
    failures: tuple[str, ...] | None = None
    """Replace the spec's training failure conditions."""
    seeds: str | None = None
    """Replace the seeds: a count (8), a range (1-8) or a list (1,2,5)."""
    seeds_per_job: int | None = None
    """Replace how many seeds one process trains together."""
    total_steps: int | None = None
    """Replace the environment steps per seed."""
    set_: Annotated[tuple[str, ...], tyro.conf.arg(name="set", help_behavior_hint=empty_default_hint)] = ()
    """TrainConfig overrides key=value (arch.hidden_size=64, learning_rate=1e-4); eval.episodes=10 too."""
    dry_run: bool = False
    """Print the job list and core-hours (GPU-hours with GPUs) extrapolated from a short measured training on
    the jobs' device when this machine has it; run nothing."""
    retry_failed: bool = False
    """Run jobs that failed before again (resuming from their checkpoint when they have one)."""
    cpus_per_job: int | None = None
    """CPUs each job declares (Ray num_cpus, Slurm cpus_per_task); default: the spec's [resources], else 1."""
    gpus_per_job: float | None = None
    """GPUs each job declares: Ray num_gpus (0.25: four jobs share a GPU), Slurm GPUs per task (whole
    numbers); default: the spec's [resources], else 0. The local backend takes --gpus instead."""
    gpus: tuple[str, ...] | None = None
    """Local backend: GPU ids (0,1) to pin job processes to, one each (CUDA_VISIBLE_DEVICES), round-robin;
    more workers than GPUs put several jobs on a GPU."""
    ray_address: str | None = None
    """Ray cluster address ('auto' for a running cluster); default: start a local Ray instance."""
    slurm_partition: str | None = None
    """Slurm partition."""
    slurm_time: int = 1440
    """Slurm time limit per job in minutes."""
    slurm_cluster: Literal["slurm", "local", "debug"] = "slurm"
    """submitit cluster: slurm, or local (subprocesses) / debug (in this process) to test without Slurm."""
    slurm_mem_gb: float | None = None
    """Memory per Slurm job in GB (default: the partition's)."""
    slurm_gres: str | None = None
    """Raw Slurm --gres of each job (gpu:a100:1, shard:1); it replaces the --gpus-per-job request."""
    slurm_requeues: int = 3
    """Times a Slurm job requeues itself on its time limit or preemption, resuming from its checkpoint."""
    ray_retries: int = 2
    """Times Ray retries a job whose worker died (it resumes from its checkpoint); job errors are not retried."""
    report: bool = True
    """Write the report over the grid directory at the end (sensorppo.analysis.report.write_report)."""
    poll: float = 1.0
    """Seconds between polls of the running jobs."""
    progress_every: float = 30.0
    """Seconds between progress lines (also printed whenever a job ends)."""
    trust_checkpoint: bool = False
    """Let jobs resume from a checkpoint of any format that holds the earlier formats' numpy types;
    loading stays torch.load(weights_only=True), so no setting runs code from a file (docs/security.md)."""


def default_out(spec_name: str) -> Path:
    return Path("runs") / f"grid-{spec_name}"


def make_backend(args: GridArgs, out: Path, spec: GridSpec | None = None) -> Backend:
    """The backend ``args`` asks for; CPUs and GPUs per job from ``spec`` (already overridden by ``args``)."""
    cpus = spec.cpus_per_job if spec else (args.cpus_per_job or 1)
    gpus = spec.gpus_per_job if spec else (args.gpus_per_job or 0.0)
    if args.backend == "local":
        return LocalBackend(args.workers, parse_gpu_list(args.gpus) if args.gpus is not None else None)
    if args.backend == "ray":
        return RayBackend(args.ray_address, cpus, args.workers, gpus_per_job=gpus, retries=args.ray_retries)
    return SlurmBackend(out / "_submitit", cluster=args.slurm_cluster, partition=args.slurm_partition,
                        time_min=args.slurm_time, cpus_per_job=cpus, workers=args.workers,
                        mem_gb=args.slurm_mem_gb, gpus_per_job=gpus, gres=args.slurm_gres,
                        requeues=args.slurm_requeues)


def gpu_share(args: GridArgs, spec: GridSpec) -> float:
    """GPUs each job holds: --gpus-per-job / [resources] on Ray and Slurm (or the GPUs of --slurm-gres),
    on the local backend its share of the --gpus list (1 when each job has a GPU to itself)."""
    if args.backend == "local":
        if args.gpus is None:
            return 0.0
        workers = args.workers or os.cpu_count() or 1
        return min(1.0, len(parse_gpu_list(args.gpus)) / workers)
    if args.backend == "slurm" and args.slurm_gres and not spec.gpus_per_job:
        return float(gres_gpu_count(args.slurm_gres) or 0)
    return spec.gpus_per_job


def describe_gpus(args: GridArgs, spec: GridSpec, jobs: list[Job]) -> str | None:
    """One line on the GPUs the jobs get, or None when they get none."""
    devices = ", ".join(dict.fromkeys(str(j.config.get("device", "cpu")) for j in jobs))
    if args.backend == "local" and args.gpus is not None:
        ids = parse_gpu_list(args.gpus)
        workers = args.workers or os.cpu_count() or 1
        return (f"GPUs: each local job process sees one of {','.join(ids)} (CUDA_VISIBLE_DEVICES), up to "
                f"{math.ceil(workers / len(ids))} job(s) per GPU; device {devices}")
    if args.backend == "slurm" and args.slurm_gres:
        return f"GPUs: each Slurm job asks --gres={args.slurm_gres}; device {devices}"
    if spec.gpus_per_job > 0:
        what = "Ray num_gpus" if args.backend == "ray" else "Slurm GPUs per task"
        return f"GPUs: {spec.gpus_per_job:g} per job ({what}); device {devices}"
    return None


def check_gpu_args(args: GridArgs, spec: GridSpec, jobs: list[Job]) -> list[str]:
    """Reject GPU flags that cannot work together (GpuError); return warnings for ones that waste GPUs."""
    if args.gpus is not None:
        text = gpu_list_text(args.gpus)
        if args.backend != "local":
            raise GpuError(f"--gpus {text!r} applies to the local backend only (it pins each local job process "
                           f"to one GPU); with --backend {args.backend} use --gpus-per-job N")
        parse_gpu_list(args.gpus)
    if args.backend == "local" and args.gpus_per_job is not None:
        raise GpuError(f"--gpus-per-job {args.gpus_per_job} applies to the ray and slurm backends; the local "
                       "backend pins job processes to GPUs with --gpus 0,1")
    if args.slurm_gres is not None and (args.backend != "slurm" or not args.slurm_gres.strip()):
        raise GpuError(f"--slurm-gres {args.slurm_gres!r}: expected a Slurm GRES such as gpu:1 or gpu:a100:2, "
                       "with --backend slurm")
    if args.backend == "slurm" and not args.slurm_gres and spec.gpus_per_job != int(spec.gpus_per_job):
        raise GpuError(f"--gpus-per-job {spec.gpus_per_job:g} (or [resources] gpus_per_job): Slurm allocates "
                       "whole GPUs; use a whole number, or ask for GPU shards with --slurm-gres (e.g. shard:1) "
                       "where the cluster has them (fractions share a GPU on the ray backend)")
    if args.backend == "ray" and spec.gpus_per_job > 1 and spec.gpus_per_job != int(spec.gpus_per_job):
        raise GpuError(f"--gpus-per-job {spec.gpus_per_job:g} (or [resources] gpus_per_job): Ray takes "
                       "fractions below 1 (0.5, 0.25: jobs share a GPU) and whole numbers above it")
    warnings_: list[str] = []
    if args.backend == "local" and args.gpus is None and spec.gpus_per_job > 0:
        warnings_.append(f"[resources] gpus_per_job = {spec.gpus_per_job:g} applies to the ray and slurm "
                         "backends; the local backend pins jobs to GPUs with --gpus 0,1 (without it every job "
                         "sees all of this machine's GPUs)")
    share = gpu_share(args, spec)
    # Every backend shows a job only its own GPUs, renumbered from cuda:0.
    visible = {"local": 1 if args.gpus is not None else None,
               "ray": math.ceil(share) if share > 0 else None,
               "slurm": math.ceil(share) if share > 0 else None}[args.backend]
    for device in dict.fromkeys(str(j.config.get("device", "cpu")) for j in jobs):
        index = cuda_index(device)
        if index is not None and visible is not None and index >= visible:
            raise GpuError(f"[train] device = {device!r}: each job sees only the {visible} GPU(s) its backend "
                           f"gave it, as cuda:0{f'..cuda:{visible - 1}' if visible > 1 else ''}; use "
                           "device = 'cuda'")
        if device.startswith("cuda") and share == 0:
            if args.backend == "slurm" and not args.slurm_gres:
                raise GpuError(f"[train] device = {device!r} but no GPU is requested from Slurm: set "
                               "--gpus-per-job N (or [resources] gpus_per_job) or --slurm-gres")
            if args.backend == "ray":
                warnings_.append(f"[train] device = {device!r} with --gpus-per-job 0: Ray does not count the "
                                 "jobs' GPU use, and each job sees all GPUs of its node (and uses the first)")
        if device == "cpu" and share > 0:
            warnings_.append(f"the jobs hold GPUs ({share:g} each) but [train] device = 'cpu': they will not "
                             "use them; set device = 'cuda' (or 'auto')")
    return warnings_


def _write_report(out: Path) -> None:
    try:
        from sensorppo.analysis.report import write_report

        write_report(out)
        print(f"[grid] report written over {out}")
    except Exception as err:  # the grid's results stand without the report
        warnings.warn(f"report over {out} skipped: {type(err).__name__}: {err}", stacklevel=2)


def run_grid(args: GridArgs) -> int:
    """Validate the spec, then run (or dry-run) its grid; the exit code says how it went."""
    for name in ("workers", "slurm_time"):
        value = getattr(args, name)
        if value is not None and value < 1:
            print(f"sensorppo grid: error: --{name.replace('_', '-')} must be >= 1, got {value}", file=sys.stderr)
            return 2
    try:
        spec = with_overrides(load_spec(args.spec), envs=args.envs, encoders=args.encoders,
                              failures=args.failures, seeds=args.seeds, seeds_per_job=args.seeds_per_job,
                              total_steps=args.total_steps, sets=args.set_, cpus_per_job=args.cpus_per_job,
                              gpus_per_job=args.gpus_per_job)
        out = Path(args.out) if args.out else default_out(spec.name)
        if out.is_dir() or out.is_symlink():
            refuse_links(out, "grid")  # grid.log, grid.json: a grid directory from elsewhere may ship links
        jobs = expand_jobs(spec, out)
        if args.trust_checkpoint:
            jobs = [dataclasses.replace(j, trust_checkpoint=True) for j in jobs]
        for warning in check_gpu_args(args, spec, jobs):
            print(f"[grid] warning: {warning}", file=sys.stderr)
    except (SpecError, GpuError, RunDirError) as err:
        print(f"sensorppo grid: error: {err}", file=sys.stderr)
        return 2
    workers = args.workers or os.cpu_count() or 1
    plan = plan_jobs(jobs, retry_failed=args.retry_failed)
    groups = sorted({len(seed_chunks(spec.seeds, seeds_per_job(spec, e))) for e in spec.encoders})
    print(f"[grid] spec {spec.name}: {counted(len(jobs), 'job')} = {counted(len(spec.envs), 'env')} x "
          f"{counted(len(spec.encoders), 'encoder')} x {counted(len(spec.failures), 'failure')} x "
          f"{' or '.join(map(str, groups))} seed group{'' if groups == [1] else 's'}; "
          f"{counted(len(spec.seeds), 'seed')} x {spec.total_steps:,} steps; grid dir {out}")
    gpu_line = describe_gpus(args, spec, jobs)
    if gpu_line:
        print(f"[grid] {gpu_line}")
    if args.dry_run:
        for job in jobs:
            print(f"[grid]   {plan.kinds[job.name]:<11} {job.name}")
        todo = plan.run or jobs
        print(f"[grid] {len(plan.run)} to run, {len(plan.done)} done, {len(plan.failed_kept)} failed earlier")
        print(estimate_cost(todo, workers, spec.cpus_per_job, gpus_per_job=gpu_share(args, spec),
                            local_unpinned=args.backend == "local" and args.gpus is None).text())
        return 0
    out.mkdir(parents=True, exist_ok=True)
    gpus = list(parse_gpu_list(args.gpus)) if args.gpus is not None else None
    write_json(out / "grid.json", {"spec": dataclasses.asdict(spec), "backend": args.backend, "gpus": gpus,
                                   "slurm_gres": args.slurm_gres, "jobs": [j.name for j in jobs]})
    try:
        backend = make_backend(args, out, spec)
    except (RuntimeError, ValueError, ImportError) as err:
        print(f"sensorppo grid: error: {err}", file=sys.stderr)
        return 2
    summary = run_plan(plan, backend, out, len(jobs), poll_s=args.poll, progress_every_s=args.progress_every)
    print(summary.text())
    if args.report and not summary.interrupted and summary.stop_signal is None:
        _write_report(out)
    return summary.exit_code


if __name__ == "__main__":  # ``python -m sensorppo.grid.cli --spec smoke``, as ``sensorppo grid --spec smoke``
    from sensorppo.cli import main as sensorppo_main  # run as a script, this module is the command floor

    sys.exit(sensorppo_main(["grid", *sys.argv[1:]]))
