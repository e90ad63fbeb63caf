"""The training-time logger: metrics and episodes rows, TensorBoard scalars and the progress line.

The files and their formats belong to the run directory (:mod:`sensorppo.rundir.logs`); the names below
``RunLogger`` are re-exported from there for code that imports them from here.
"""

from __future__ import annotations

import sys
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from sensorppo.rundir.layout import EPISODES, METRICS, TB
from sensorppo.rundir.logs import (
    EPISODE_COLUMNS,
    METRIC_COLUMNS,
    NAN_COLUMN,
    CsvAppender,
    truncate_csv,
    write_status,
)
from sensorppo.util import fmt_duration

__all__ = ["EPISODE_COLUMNS", "METRIC_COLUMNS", "NAN_COLUMN", "CsvAppender", "RunLogger", "truncate_csv",
           "write_status"]


def _all_seeds(n: int) -> str:
    """"all 4 seeds", or "1 seed" for a run of one."""
    return "1 seed" if n == 1 else f"all {n} seeds"


class RunLogger:
    """Metrics per iteration and seed, episodes, TensorBoard scalars and the progress display."""

    def __init__(self, run_dir: Path, seeds: list[int], total_steps: int, *, tensorboard: bool = True,
                 progress: bool = True, start_step: int = 0, nan_readings: bool = False):
        self.seeds = seeds
        self.total_steps = total_steps
        self.metrics = CsvAppender(run_dir / METRICS, METRIC_COLUMNS)
        self.episodes = CsvAppender(run_dir / EPISODES, EPISODE_COLUMNS + ([NAN_COLUMN] if nan_readings else []))
        self.progress = progress
        self.recent: list[deque] = [deque(maxlen=10) for _ in seeds]
        self.start_time = time.time()
        self.start_step = start_step
        self.tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            # purge_step drops events a killed run logged after its last checkpoint.
            self.tb = SummaryWriter(str(run_dir / TB), purge_step=start_step or None)

    def log_episodes(self, episodes: list[tuple[int, float, int] | tuple[int, float, int, int]],
                     global_step: int) -> None:
        """``(seed index, return, length[, non-finite readings])`` per episode that ended at ``global_step``."""
        rows = []
        for k, ret, length, *nan in episodes:
            self.recent[k].append(ret)
            row = {"seed": self.seeds[k], "global_step": global_step, "return": ret, "length": length}
            rows.append(row | ({NAN_COLUMN: nan[0]} if nan else {}))
        if rows:
            self.episodes.write(rows)

    def log_iteration(self, iteration: int, num_iterations: int, global_step: int,
                      per_seed: list[dict[str, Any]]) -> None:
        rows = []
        for k, stats in enumerate(per_seed):
            row = {"iteration": iteration, "seed": self.seeds[k], "global_step": global_step, **stats}
            rows.append(row)
            if self.tb is not None:
                for name, value in stats.items():
                    if isinstance(value, float | int) and np.isfinite(value):
                        self.tb.add_scalar(f"seed{self.seeds[k]}/{name}", value, global_step)
        self.metrics.write(rows)
        if self.tb is not None:
            rets = [r["episodic_return"] for r in rows if np.isfinite(r.get("episodic_return", np.nan))]
            if rets:
                self.tb.add_scalar("all/episodic_return_median", float(np.median(rets)), global_step)
            self.tb.flush()
        if self.progress:
            self._print_progress(iteration, num_iterations, global_step, rows)

    def _print_progress(self, iteration: int, num_iterations: int, global_step: int, rows) -> None:
        elapsed = time.time() - self.start_time
        done_steps = (global_step - self.start_step) * len(self.seeds)
        sps = done_steps / max(elapsed, 1e-9)
        left = (self.total_steps - global_step) * len(self.seeds) / max(sps, 1e-9)
        recent = [np.mean(d) for d in self.recent if d]
        ret = f"{np.median(recent):9.1f}" if recent else "      n/a"
        print(
            f"[{iteration:>4}/{num_iterations}] step {global_step:>9,}/{self.total_steps:,} per seed | "
            f"{sps:7.0f} steps/s ({_all_seeds(len(self.seeds))}) | recent return {ret} | "
            f"left {fmt_duration(left)}",
            file=sys.stderr,
            flush=True,
        )

    def close(self) -> None:
        self.metrics.close()
        self.episodes.close()
        if self.tb is not None:
            self.tb.close()
