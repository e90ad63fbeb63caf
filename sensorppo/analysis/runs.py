"""Reading a tree of run directories for the report: what each run holds, its state, its tables.

A run directory is read as data and treated as hostile: a failed, unfinished or empty run is listed with
its state, never fatal; a damaged table (a cell that is not a number) leaves its run out with a note
naming file, row and column; a seed that failed inside a finished run has its rows left out. Besides
``eval.csv`` (the final model) a run may hold ``eval-at-STEP.csv`` (a model kept at STEP,
``train --keep-models-at``), read the same way into :attr:`RunRecord.evals_at`.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from sensorppo.analysis.reference import REFERENCE_FILE, read_reference
from sensorppo.envs.custom import EnvSpec
from sensorppo.failure.settings import OVERRIDE_NAMES
from sensorppo.rundir import read_table
from sensorppo.rundir.logs import EVAL_ID_INTEGERS, EVAL_KEY_COLUMNS, EVAL_NUMERIC, METRIC_COLUMNS
from sensorppo.util import fmt_duration

EVAL_COLUMNS = EVAL_KEY_COLUMNS
NUMERIC_COLUMNS = {"eval.csv": EVAL_NUMERIC, "metrics.csv": METRIC_COLUMNS}
"""Columns whose every cell must be a number (empty allowed for ``availability``); a file with another
cell leaves its run out of the report, with a note naming file, row and column."""
INTEGER_COLUMNS = {"eval.csv": EVAL_ID_INTEGERS, "metrics.csv": ("seed",)}
"""Columns read as integers (a seed is a number that names a policy, not a measurement)."""
FAILURE_OVERRIDES = OVERRIDE_NAMES


@dataclass
class RunRecord:
    """What one run directory holds. ``state`` is status.json's state (done, running, failed), or
    no-status / bad-status / bad-config when that file is missing or unreadable. ``failed_seeds`` maps
    a seed that failed while the others went on to its one-line reason (status.json's "failed_seeds")."""

    path: Path
    name: str
    state: str
    env: str | None = None
    encoder: str | None = None
    failure: str | None = None
    seeds: list[int] = field(default_factory=list)
    total_steps: int | None = None
    global_step: int | None = None
    error: str | None = None
    config: dict[str, Any] | None = None
    metrics: pd.DataFrame | None = None
    eval: pd.DataFrame | None = None
    notes: list[str] = field(default_factory=list)
    failed_seeds: dict[int, str] = field(default_factory=dict)
    evals_at: dict[int, pd.DataFrame] = field(default_factory=dict)
    """The evaluations of models kept along training (``eval-at-STEP.csv``), by STEP."""
    reference: pd.DataFrame | None = None
    """A reference policy's rows (``reference.csv``, ``evaluate --reference``), with the run's agent in
    ``agent``; a damaged file is a note, never fatal to the run's own results."""

    @property
    def final_step(self) -> int | None:
        """The step of ``eval.csv``'s model: the run's global_step (status.json), else its configured
        total_steps."""
        step = self.global_step if isinstance(self.global_step, int) else self.total_steps
        return int(step) if isinstance(step, int) and not isinstance(step, bool) else None


# ------------------------------------------------------------------------------------------- reading


def check_has_runs(root: Path | str) -> None:
    """Refuse (ValueError, one line) a report root that is not a directory or holds no run directory."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"report root {str(root)!r} is not a directory")
    if not any(root.rglob("config.json")):
        raise ValueError(f"{str(root)!r} holds no run directories (searched recursively): a run directory holds "
                         "config.json and status.json, with metrics.csv and, once evaluated, eval.csv; "
                         "sensorppo train and sensorppo grid write them")


def collect_runs(root: Path | str) -> list[RunRecord]:
    """Every run directory under ``root`` (``root`` itself included), sorted by path."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"report root {str(root)!r} is not a directory")
    records = []
    for dirpath, dirnames, filenames in os.walk(root):
        if "config.json" in filenames:
            records.append(read_run(Path(dirpath), root))
            dirnames[:] = []  # a run's own subdirectories (tb/, checkpoints/) hold no runs
        else:
            dirnames.sort()
    return sorted(records, key=lambda r: r.name)


def read_run(path: Path, root: Path) -> RunRecord:
    """Read one run directory; problems become the record's state and notes."""
    name = str(path.relative_to(root)) if path != root else "."
    try:
        config = json.loads((path / "config.json").read_text())
        if not isinstance(config, dict):
            raise ValueError("config.json does not hold an object")
        seed, num_seeds = int(config.get("seed", 0)), int(config.get("num_seeds", 1))
    except (OSError, ValueError, TypeError) as exc:
        return RunRecord(path, name, "bad-config", error=f"config.json unreadable: {exc}")
    encoder, preset = config.get("encoder"), config.get("preset", "paper")
    # A CleanRL-preset agent is a different agent from the paper's encoder of the same name.
    agent = encoder if preset == "paper" else f"{encoder}-{preset}"
    rec = RunRecord(path, name, "no-status", env=env_label(config), encoder=agent,
                    failure=config.get("failure"), seeds=list(range(seed, seed + num_seeds)),
                    total_steps=config.get("total_steps"), config=config)
    overrides = {k: config[k] for k in FAILURE_OVERRIDES if config.get(k) is not None}
    if overrides:
        rec.notes.append(f"failure preset {rec.failure!r} overridden: {overrides}")
    _read_status(rec)
    metrics = _read_table(rec, "metrics.csv", ("seed", "global_step", "episodic_return"))
    rec.metrics = _drop_failed_seeds(rec, metrics, "metrics.csv")
    if rec.metrics is not None:
        rec.metrics = rec.metrics.assign(env=rec.env, encoder=agent, train_failure=rec.failure, run=name)
    rec.eval = _drop_failed_seeds(rec, _read_table(rec, "eval.csv", EVAL_COLUMNS), "eval.csv")
    if rec.eval is not None:
        rec.eval = rec.eval.assign(env=rec.env, encoder=agent, run=name)
    for step, filename in snapshot_evaluations(path):
        at = _drop_failed_seeds(rec, _read_table(rec, filename, EVAL_COLUMNS), filename)
        if at is not None:
            rec.evals_at[step] = at.assign(env=rec.env, encoder=agent, run=name)
    ref, problem = read_reference(path)
    if problem:
        rec.notes.append(problem)
    ref = _drop_failed_seeds(rec, ref, REFERENCE_FILE)
    if ref is not None:
        rec.reference = ref.assign(env=rec.env, agent=agent, run=name)
    if rec.state == "bad-data":  # a damaged table: the whole run is left out, not half of it
        rec.metrics = rec.eval = rec.reference = None
        rec.evals_at = {}
    return rec


EVAL_AT_NAME = re.compile(r"eval-at-([0-9]{1,12})\.csv")
MAX_SNAPSHOT_EVALS = 1000
"""At most this many ``eval-at-STEP.csv`` files are read per run (a directory can hold any number)."""


def snapshot_evaluations(path: Path) -> list[tuple[int, str]]:
    """(STEP, file name) of every regular ``eval-at-STEP.csv`` in run directory ``path``, by step; links
    and other names are ignored, and at most :data:`MAX_SNAPSHOT_EVALS` are taken."""
    found = []
    try:
        names = os.listdir(path)
    except OSError:
        return []
    for name in names:
        m = EVAL_AT_NAME.fullmatch(name)
        if m and (path / name).is_file() and not (path / name).is_symlink():
            found.append((int(m.group(1)), name))
    return sorted(found)[:MAX_SNAPSHOT_EVALS]


def env_label(config: dict[str, Any]) -> str | None:
    """The env a run's ``config.json`` names, as the report groups it: the registered id (``MyRobot-v0``
    whether it was named ``my_robot_env:MyRobot-v0`` or imported with ``--env-import``), with its
    ``env_kwargs`` appended when it has any (other kwargs, another env)."""
    env = config.get("env")
    if not isinstance(env, str):
        return env
    label = EnvSpec(env).registered_id
    kwargs = config.get("env_kwargs")
    if isinstance(kwargs, dict) and kwargs:
        label += " " + json.dumps(kwargs, sort_keys=True)
    return label


def _read_status(rec: RunRecord) -> None:
    file = rec.path / "status.json"
    if not file.exists():
        rec.notes.append("no status.json")
        return
    try:
        status = json.loads(file.read_text())
        rec.state = str(status["state"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        rec.state, rec.error = "bad-status", f"status.json unreadable: {exc}"
        return
    rec.global_step, rec.error = status.get("global_step"), status.get("error")
    _read_failed_seeds(rec, status.get("failed_seeds"))


def _read_failed_seeds(rec: RunRecord, value: Any) -> None:
    """Parse status.json's "failed_seeds" ({"seed": "reason"}); a malformed entry becomes a note."""
    if value is None:
        return
    if not isinstance(value, dict):
        rec.notes.append(f"status.json failed_seeds is a {type(value).__name__}, expected an object "
                         '{"seed": "reason"}; ignored')
        return
    for key, reason in value.items():
        try:
            seed = int(key)
        except (TypeError, ValueError):
            rec.notes.append(f"status.json failed_seeds key {key!r} is not a seed number; ignored")
            continue
        lines = str(reason).strip().splitlines()
        rec.failed_seeds[seed] = lines[-1][:160] if lines else "no reason given"
        if rec.seeds and seed not in rec.seeds:
            rec.notes.append(f"failed seed {seed} is not among the run's seeds {rec.seeds}")


def _drop_failed_seeds(rec: RunRecord, df: pd.DataFrame | None, filename: str) -> pd.DataFrame | None:
    """``df`` without the rows of failed seeds: a failed seed's partial results are not evidence."""
    if df is None or not rec.failed_seeds:
        return df
    bad = df["seed"].isin(list(rec.failed_seeds))
    if bad.any():
        rec.notes.append(f"{filename}: left out {int(bad.sum())} rows of failed seeds "
                         f"{sorted(set(df.loc[bad, 'seed'].astype(int)))}")
    kept = df[~bad].reset_index(drop=True)
    if kept.empty:
        rec.notes.append(f"{filename} has no rows of a seed that did not fail")
        return None
    return kept


def _read_table(rec: RunRecord, filename: str, required: Sequence[str]) -> pd.DataFrame | None:
    file = rec.path / filename
    if not file.exists():
        rec.notes.append(f"no {filename}")
        return None
    kind = "eval.csv" if EVAL_AT_NAME.fullmatch(filename) else filename
    df, problem = read_table(file, required, NUMERIC_COLUMNS.get(kind, ()), allow_empty=("availability",),
                             integers=INTEGER_COLUMNS.get(kind, ()))
    if problem is not None:
        rec.notes.append(f"left out of the report: {problem}")
        rec.state, rec.error = "bad-data", problem
        return None
    if df.empty:
        rec.notes.append(f"{filename} has no rows")
        return None
    return df


# -------------------------------------------------------------------------------------------- tables


def training_seconds(metrics: pd.DataFrame | None) -> float | None:
    """Wall-clock seconds of the training iterations logged in metrics.csv (all seeds of an iteration
    share one row time; an iteration logged twice, by a run resumed behind its last log line, counts
    once). Time lost to a killed attempt and evaluation time are not in it. None without the column."""
    if metrics is None or "wall_time" not in metrics.columns or "iteration" not in metrics.columns:
        return None
    per_iteration = metrics.drop_duplicates("iteration", keep="last")["wall_time"]
    return float(pd.to_numeric(per_iteration, errors="coerce").sum())


def runs_table(records: Sequence[RunRecord]) -> pd.DataFrame:
    """One row per run directory: what it trains, how far it got, how long its training took (one
    process: K seeds share it), its state and error."""
    rows = []
    for r in records:
        seeds = f"{r.seeds[0]}-{r.seeds[-1]} ({len(r.seeds)})" if r.seeds else ""
        if r.failed_seeds:
            seeds += f"; failed: {', '.join(map(str, sorted(r.failed_seeds)))}"
        steps = f"{r.global_step if r.global_step is not None else '?'} / {r.total_steps or '?'}"
        error = (r.error or "").strip().splitlines()
        rows.append({"run": r.name, "env": r.env, "encoder": r.encoder, "train failure": r.failure,
                     "seeds": seeds, "steps": steps,
                     "training time": "" if (t := training_seconds(r.metrics)) is None else fmt_duration(t),
                     "state": r.state,
                     "error": error[-1][:160] if error else "", "notes": "; ".join(r.notes)})
    return pd.DataFrame(rows)


FAILED_COLUMNS = ["run", "env", "encoder", "train failure", "seeds", "what", "reason"]


def failed_table(records: Sequence[RunRecord]) -> pd.DataFrame:
    """What gives no statistics: runs not done, done runs without an evaluation, and failed seeds."""
    rows = []
    for r in records:
        base = {"run": r.name, "env": r.env, "encoder": r.encoder, "train failure": r.failure}
        error = (r.error or "").strip().splitlines()
        if r.state != "done":
            rows.append({**base, "seeds": "all", "what": f"run {r.state}",
                         "reason": error[-1][:160] if error else "; ".join(r.notes)})
        elif r.eval is None:
            rows.append({**base, "seeds": "all", "what": "not evaluated",
                         "reason": next((n for n in r.notes if "eval.csv" in n), "no eval.csv")})
        for seed, reason in sorted(r.failed_seeds.items()):
            rows.append({**base, "seeds": str(seed), "what": "seed failed", "reason": reason})
    return pd.DataFrame(rows, columns=FAILED_COLUMNS)


