"""Everything a run writes as it goes: metrics CSV, episodes CSV, TensorBoard, status, progress line."""

from __future__ import annotations

import contextlib
import csv
import io
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from sensorppo.rundir import EPISODES, METRICS, STATUS, TB, read_status, write_json
from sensorppo.util import atomic_write, fmt_duration, open_append, utc_timestamp

METRIC_COLUMNS = [
    "iteration", "seed", "global_step", "episodic_return", "episodic_length", "episodes",
    "policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "first_approx_kl", "first_clipfrac",
    "explained_variance", "learning_rate", "sps", "rollout_time", "update_time", "wall_time", "epochs", "failed",
    "logratio_start_max", "logratio_start_mean",
]
EPISODE_COLUMNS = ["seed", "global_step", "return", "length"]
NAN_COLUMN = "nan_readings"
"""episodes.csv's extra column with ``nan_as_failure``: the episode's non-finite readings (sensor-steps)."""


def _all_seeds(n: int) -> str:
    """"all 4 seeds", or "1 seed" for a run of one."""
    return "1 seed" if n == 1 else f"all {n} seeds"


def write_status(run_dir: Path, state: str, **fields: Any) -> None:
    """``RUN_DIR/status.json``: running | stopped | done | failed, with progress and any error."""
    prev = read_status(run_dir)  # a torn or wrong-typed file is one error naming file and key
    prev.update(fields)
    prev["state"] = state
    prev["updated"] = utc_timestamp()
    prev.setdefault("error", None)
    prev.setdefault("traceback", None)
    write_json(Path(run_dir) / STATUS, prev)


def truncate_csv(path: Path, keep) -> None:
    """Drop rows of a CSV for which ``keep(row)`` is False (used when resuming past a checkpoint)."""
    if not path.exists():
        return
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
        fields = rows[0].keys() if rows else None
    if fields is None:
        return
    kept = [r for r in rows if keep(r)]

    def write(tmp: Path) -> None:
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(fields))
            w.writeheader()
            w.writerows(kept)

    atomic_write(path, write)


class CsvAppender:
    """Append rows to a CSV with a fixed header, a whole write at a time.

    Each batch of rows is formatted first and written with one ``write`` + flush; if that fails (a full
    disk, say) the file is cut back to its last complete row, so it never holds half a line.
    """

    def __init__(self, path: Path, columns: list[str]):
        self.path = path
        new = not path.exists() or path.stat().st_size == 0
        if not new:  # a resumed run keeps the header its file was started with
            with path.open(newline="") as f:
                columns = next(csv.reader(f), None) or columns
        self.columns = columns
        self.file = open_append(path, binary=True)  # never through a link the directory ships
        if new:
            self._write_text(",".join(columns) + "\r\n")

    def write(self, rows: list[dict[str, Any]]) -> None:
        buffer = io.StringIO()
        csv.DictWriter(buffer, fieldnames=self.columns, extrasaction="ignore").writerows(rows)
        self._write_text(buffer.getvalue())

    def _write_text(self, text: str) -> None:
        size = self.file.tell()
        try:
            self.file.write(text.encode())
            self.file.flush()
        except OSError as err:
            with contextlib.suppress(OSError):
                self.file.truncate(size)  # drop the partial line; earlier rows stay whole
            raise OSError(err.errno, f"could not append to {self.path} ({err.strerror}); the rows written "
                                     f"before are intact") from err

    def close(self) -> None:
        self.file.close()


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
