"""A run directory's logs: the metrics and episodes CSVs (appended a whole row batch at a time, cut back
on resume), status.json, and the columns of the evaluation tables. The training-time logger that fills
the logs is :class:`sensorppo.runlog.RunLogger`."""

from __future__ import annotations

import contextlib
import csv
import io
from pathlib import Path
from typing import Any

from sensorppo.rundir.layout import STATUS
from sensorppo.rundir.records import read_status, write_json
from sensorppo.util import atomic_write, open_append, utc_timestamp

METRIC_COLUMNS = [
    "iteration", "seed", "global_step", "episodic_return", "episodic_length", "episodes",
    "policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "first_approx_kl", "first_clipfrac",
    "explained_variance", "learning_rate", "sps", "rollout_time", "update_time", "wall_time", "epochs", "failed",
    "logratio_start_max", "logratio_start_mean",
]
EPISODE_COLUMNS = ["seed", "global_step", "return", "length"]
EVAL_COLUMNS = ["env", "encoder", "train_failure", "eval_failure", "seed", "episode", "return", "length",
                "availability"]
"""eval.csv's (and eval-at-STEP.csv's, reference.csv's) columns, in the order ``evaluate`` writes them.
``availability`` is the sweep's pi_x, empty for named conditions; files written before it existed lack it and
still load."""
EVAL_KEY_COLUMNS = ("env", "encoder", "train_failure", "eval_failure", "seed", "episode", "return")
"""The columns every reader of an evaluation table needs (the report reads files from before ``length``)."""
EVAL_NUMERIC = ("seed", "episode", "return", "length", "availability")
"""Evaluation-table columns whose every cell must be a number (``availability`` may be empty)."""
EVAL_ID_INTEGERS = ("seed", "episode")
"""Evaluation-table columns read as integers (a seed names a policy, an episode its order)."""
NAN_COLUMN = "nan_readings"
"""episodes.csv's extra column with ``nan_as_failure``: the episode's non-finite readings (sensor-steps)."""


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
