"""Experiment grids: a TOML spec expanded into jobs, run on local processes, Ray or Slurm, resumable.

See docs/grid.md. The command is ``sensorppo grid --spec smoke|laptop|paper|FILE.toml --out DIR``;
in Python, ``run_grid(GridArgs(spec="smoke", out="runs/smoke"))``.
"""

from __future__ import annotations

from typing import Any

from sensorppo.grid.jobs import Job, classify, read_record, run_job
from sensorppo.grid.spec import GridSpec, SpecError, expand_jobs, load_spec, shipped_specs, with_overrides

__all__ = [
    "GridArgs",
    "GridSpec",
    "Job",
    "SpecError",
    "classify",
    "expand_jobs",
    "load_spec",
    "read_record",
    "run_grid",
    "run_job",
    "shipped_specs",
    "with_overrides",
]


def __getattr__(name: str) -> Any:
    # The CLI is imported on demand, so `python -m sensorppo.grid.cli` does not import itself twice.
    if name in ("GridArgs", "run_grid"):
        from sensorppo.grid import cli

        return getattr(cli, name)
    raise AttributeError(f"module 'sensorppo.grid' has no attribute {name!r}")
