"""What ``train`` may do with the directory it is given: start, resume, start over, or refuse.

Called with the directory's lock held (:func:`sensorppo.rundir.lock.writing`), before anything is
written. The rules, each with the one line it prints or raises:

- ``--force``: removes sensorppo's own outputs (and says which) from a directory sensorppo recognizes
  (:mod:`sensorppo.rundir.layout`); any other directory is refused, its files untouched.
- config.json present: a different config is refused; ``--resume`` continues from the newest checkpoint,
  is an error when there is none, and on a finished run does nothing and says so. A run that never
  reached its first checkpoint (it failed at once, e.g. ``--device cuda`` without CUDA) does not block a
  corrected retry: the retry takes its directory over.
- no config.json: a directory holding results (eval.csv, metrics.csv, model.pt, checkpoints) is refused,
  and so is any other non-empty directory sensorppo did not create (no marker, files of someone else's);
  ``--resume`` is an error.
- no message suggests ``--force`` for a run that ``--resume`` can continue: it would remove the run.

Training always leaves the marker (:data:`~sensorppo.rundir.layout.MARKER`), so ``--force`` works later in
any directory a run was trained in (a directory written before the marker existed is marked on resume).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sensorppo.rundir.layout import (
    CHECKPOINTS,
    CONFIG,
    LAST,
    PREVIOUS,
    RunDirError,
    describe,
    inspect,
    mark,
    remove_outputs,
    started,
)
from sensorppo.rundir.records import read_status

if TYPE_CHECKING:
    from sensorppo.config import TrainConfig


class AlreadyFinished(Exception):  # noqa: N818 - an outcome, not an error
    """``--resume`` on a run that is done: nothing to do, nothing touched (the message says so)."""


def prepare_training(cfg: TrainConfig) -> bool:
    """Check and prepare ``cfg.run_dir`` for training; True when resuming from a checkpoint.

    Raises :class:`RunDirError` (one line) when the directory must not be used, and
    :class:`AlreadyFinished` for ``--resume`` on a finished run.
    """
    run_dir = Path(cfg.run_dir)
    if cfg.force and cfg.resume:
        raise RunDirError("--force (start over) and --resume (continue) contradict each other; give one")
    contents = inspect(run_dir)
    resuming = False
    if cfg.force:
        if not contents.empty:
            _removed(run_dir, remove_outputs(run_dir), "--force")
    elif contents.has_config:
        if _never_started(run_dir) and contents.recognized and not cfg.resume:
            _removed(run_dir, remove_outputs(run_dir), "its earlier run never reached a checkpoint; starting over")
        else:
            resuming = _continue(cfg, run_dir)
    else:
        if cfg.resume:
            raise RunDirError(f"--resume: {run_dir} holds no run to resume (no {CONFIG}); start it without "
                              f"--resume")
        results = contents.results()
        if results:
            raise RunDirError(f"{run_dir} holds {describe(results)} but no {CONFIG}: results of some run, not "
                              f"overwritten; use another --run-dir, or move them away (--force cleans only a "
                              f"directory sensorppo created)")
        if not contents.marked and contents.foreign:
            raise RunDirError(f"{run_dir} is not empty and sensorppo did not create it (it holds "
                              f"{_shown(contents.foreign)}); use another --run-dir, or empty it")
    (run_dir / CHECKPOINTS).mkdir(parents=True, exist_ok=True)
    cfg.save(run_dir / CONFIG)
    if not contents.marked:  # every run directory carries the marker, so --force can clean it later
        mark(run_dir, "sensorppo train")
    return resuming


def _shown(names: list[str], limit: int = 5) -> str:
    """The first ``limit`` names and how many more."""
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


def _never_started(run_dir: Path) -> bool:
    """No checkpoint, model or evaluation, and not finished (a run whose weights were pruned is done)."""
    return not started(run_dir) and read_status(run_dir).get("state") != "done"


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in d.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def config_diff(stored: dict[str, Any], given: dict[str, Any]) -> str:
    """Only the settings that differ, ``key: stored → given`` (nested ones dotted, ``arch.hidden_size``),
    joined by ``; ``; a key one side lacks shows as ``(unset)``, a long value (a condition file's text) by
    its start and length."""
    old, new = _flat(stored), _flat(given)
    missing = object()
    parts = []
    for key in sorted(old.keys() | new.keys()):
        a, b = old.get(key, missing), new.get(key, missing)
        if a != b:
            show = [("(unset)" if v is missing else _short(v)) for v in (a, b)]
            parts.append(f"{key}: {show[0]} → {show[1]}")
    return "; ".join(parts)


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def _continue(cfg: TrainConfig, run_dir: Path) -> bool:
    """A directory that holds a run: same config, and ``--resume`` with something to resume."""
    old = type(cfg).load(Path(run_dir))  # the config class reads its own file: no import up the floors
    given, stored = cfg.comparable(), old.comparable()
    status = read_status(run_dir)
    finished = status.get("state") == "done"
    if stored != given:
        diff = config_diff(stored, given)
        if cfg.resume:
            raise RunDirError(f"{run_dir}: the settings given with --resume differ from the run's {CONFIG} "
                              f"(stored → given: {diff}); `sensorppo train --run-dir {run_dir} --resume` alone "
                              f"resumes it with its own settings, another --run-dir starts a new run")
        what = "a finished run" if finished else "a run"
        raise RunDirError(f"{run_dir} already holds {what} with a different config (stored → given: {diff}); "
                          f"use another --run-dir for a new run" + ("" if finished else
                                                                     f", or --run-dir {run_dir} --resume alone "
                                                                     f"to continue that one"))
    if not cfg.resume:
        if finished:
            raise RunDirError(f"{run_dir} already holds this run, finished; its results are kept: use another "
                              f"--run-dir for a new run")
        raise RunDirError(f"{run_dir} already holds this run; pass --resume to continue it (another --run-dir "
                          f"starts a new run)")
    if finished:
        raise AlreadyFinished(f"{run_dir} is finished (iteration {status.get('iteration')}/{cfg.num_iterations}); "
                              f"--resume has nothing to do, every file is kept")
    if not any((run_dir / CHECKPOINTS / n).is_file() for n in (LAST, PREVIOUS)):
        raise RunDirError(f"--resume: {run_dir} has no checkpoint to resume from ({CHECKPOINTS}/{LAST} and "
                          f"{PREVIOUS} are missing); start it again without --resume, or --force to start over")
    return True


def _removed(run_dir: Path, removed: list[str], why: str) -> None:
    """Say which of sensorppo's files were removed (every other file in the directory is kept)."""
    if removed:
        print(f"{run_dir}: {why}: removed sensorppo's {', '.join(removed)} (other files kept)", file=sys.stderr,
              flush=True)
