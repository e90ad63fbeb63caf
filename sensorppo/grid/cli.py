"""``sensorppo grid``: run a study's grid of jobs on a local pool, Ray or Slurm.

``GridArgs`` is a tyro-ready dataclass; :func:`run_grid` returns the process exit code (0: every job
done; 1: some job failed; 2: invalid spec or arguments; 130: interrupted).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from sensorppo.grid.backends import Backend, LocalBackend, RayBackend, SlurmBackend
from sensorppo.grid.runner import estimate_cost, plan_jobs, run_plan
from sensorppo.grid.spec import (
    SpecError,
    expand_jobs,
    load_spec,
    seed_chunks,
    with_overrides,
)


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
    set_: Annotated[tuple[str, ...], tyro.conf.arg(name="set")] = ()
    """TrainConfig overrides key=value (arch.hidden_size=64, learning_rate=1e-4); eval.episodes=10 too."""
    dry_run: bool = False
    """Print the job list and core-hours extrapolated from a short measured training; run nothing."""
    retry_failed: bool = False
    """Run jobs that failed before again (resuming from their checkpoint when they have one)."""
    cpus_per_job: int = 1
    """CPUs each job declares (Ray num_cpus, Slurm cpus_per_task)."""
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
    report: bool = True
    """Write the report over the grid directory at the end (sensorppo.report.write_report)."""
    poll: float = 1.0
    """Seconds between polls of the running jobs."""
    progress_every: float = 30.0
    """Seconds between progress lines (also printed whenever a job ends)."""


def default_out(spec_name: str) -> Path:
    return Path("runs") / f"grid-{spec_name}"


def make_backend(args: GridArgs, out: Path) -> Backend:
    """The backend ``args`` asks for."""
    if args.backend == "local":
        return LocalBackend(args.workers)
    if args.backend == "ray":
        return RayBackend(args.ray_address, args.cpus_per_job, args.workers)
    return SlurmBackend(out / "_submitit", cluster=args.slurm_cluster, partition=args.slurm_partition,
                        time_min=args.slurm_time, cpus_per_job=args.cpus_per_job, workers=args.workers,
                        mem_gb=args.slurm_mem_gb)


def _write_report(out: Path) -> None:
    try:
        from sensorppo.report import write_report

        write_report(out)
        print(f"[grid] report written over {out}")
    except Exception as err:  # the grid's results stand without the report
        warnings.warn(f"report over {out} skipped: {type(err).__name__}: {err}", stacklevel=2)


def run_grid(args: GridArgs) -> int:
    """Validate the spec, then run (or dry-run) its grid; the exit code says how it went."""
    for name in ("workers", "cpus_per_job", "slurm_time"):
        value = getattr(args, name)
        if value is not None and value < 1:
            print(f"[grid] error: --{name.replace('_', '-')} must be >= 1, got {value}", file=sys.stderr)
            return 2
    try:
        spec = with_overrides(load_spec(args.spec), envs=args.envs, encoders=args.encoders,
                              failures=args.failures, seeds=args.seeds, seeds_per_job=args.seeds_per_job,
                              total_steps=args.total_steps, sets=args.set_)
        out = Path(args.out) if args.out else default_out(spec.name)
        jobs = expand_jobs(spec, out)
    except SpecError as err:
        print(f"[grid] error: {err}", file=sys.stderr)
        return 2
    workers = args.workers or os.cpu_count() or 1
    plan = plan_jobs(jobs, retry_failed=args.retry_failed)
    groups = len(seed_chunks(spec.seeds, spec.seeds_per_job))
    print(f"[grid] spec {spec.name}: {len(jobs)} jobs = {len(spec.envs)} envs x "
          f"{len(spec.encoders)} encoders x {len(spec.failures)} failures x {groups} seed group(s); "
          f"{len(spec.seeds)} seeds x {spec.total_steps:,} steps; grid dir {out}")
    if args.dry_run:
        for job in jobs:
            print(f"[grid]   {plan.kinds[job.name]:<11} {job.name}")
        todo = plan.run or jobs
        print(f"[grid] {len(plan.run)} to run, {len(plan.done)} done, {len(plan.failed_kept)} failed earlier")
        print(estimate_cost(todo, workers, args.cpus_per_job).text())
        return 0
    out.mkdir(parents=True, exist_ok=True)
    (out / "grid.json").write_text(json.dumps({"spec": dataclasses.asdict(spec), "backend": args.backend,
                                               "jobs": [j.name for j in jobs]}, indent=2) + "\n")
    try:
        backend = make_backend(args, out)
    except (RuntimeError, ValueError, ImportError) as err:
        print(f"[grid] error: {err}", file=sys.stderr)
        return 2
    summary = run_plan(plan, backend, out, len(jobs), poll_s=args.poll, progress_every_s=args.progress_every)
    print(summary.text())
    if args.report and not summary.interrupted:
        _write_report(out)
    return summary.exit_code


def main() -> None:
    """Entry point: ``python -m sensorppo.grid.cli --spec smoke``."""
    sys.exit(run_grid(tyro.cli(GridArgs)))


if __name__ == "__main__":
    main()
