"""Slurm jobs that requeue themselves on a time limit or preemption (submitit's checkpointing).

Slurm (and submitit's local executor) signal a job shortly before its time limit or when it is
preempted; submitit then calls the callable's ``checkpoint`` method and requeues what it returns. The
grid's job function resumes from the run's own checkpoint whenever one exists, so requeueing the same
call is all it takes: the new attempt continues where the last checkpoint left it, and ``job.json``
counts the attempts.
"""

from __future__ import annotations

from typing import Any

import submitit

from sensorppo.grid.jobs import Job, run_job


class RequeueingJob(submitit.helpers.Checkpointable):
    """``run_job`` as a submitit callable that is requeued, unchanged, when its job is interrupted."""

    def __call__(self, job: Job, backend: str) -> dict[str, Any]:
        return run_job(job, backend)

    def checkpoint(self, job: Job, backend: str) -> submitit.helpers.DelayedSubmission:  # noqa: D102
        # The training run checkpoints itself every few iterations; the resubmitted call resumes from it.
        print(f"[grid] {job.name}: interrupted by the scheduler, requeueing (it resumes from its checkpoint)",
              flush=True)
        return submitit.helpers.DelayedSubmission(self, job, backend)
