"""What a run directory holds, which of its files sensorppo wrote, and removing only those.

A run directory is recognized as sensorppo's in one of two ways:

- it holds the marker ``.sensorppo-run``, written when sensorppo creates the directory (``train``, a grid
  job); or
- (directories written before the marker existed) it holds ``config.json`` and every entry in it is one
  sensorppo writes, by exact name (``config.json``, ``status.json``, ``metrics.csv``, ``checkpoints/last.pt``,
  ``tb/events.out.tfevents.*`` ...). ``config.json`` alone never makes a directory sensorppo's.

``train --force`` removes only sensorppo's own training and evaluation outputs, and only in a recognized
directory; anything else in it (a user's notes, a ``src/`` folder) is never touched.
"""

from __future__ import annotations

import fnmatch
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from sensorppo.util import atomic_write_text, utc_timestamp

CONFIG, STATUS, METRICS, EPISODES, EVAL, MODEL = (
    "config.json", "status.json", "metrics.csv", "episodes.csv", "eval.csv", "model.pt")
REFERENCE = "reference.csv"
"""A reference policy's returns under the run's conditions (``evaluate --reference random``)."""
CHECKPOINTS, LAST, PREVIOUS = "checkpoints", "last.pt", "prev.pt"
TB, TRACES, BOUND = "tb", "traces", "bound"
SNAPSHOTS = "snapshots"
"""Models kept along training (``--keep-models-at``): ``snapshots/model-STEP.pt``."""
EVAL_AT = "eval-at-*.csv"
"""The evaluation of a snapshot (``evaluate --at STEP``): ``eval-at-STEP.csv``, eval.csv's columns."""
JOB, JOB_LOG = "job.json", "job.log"
MARKER = ".sensorppo-run"
"""Written when sensorppo creates a run directory; its presence lets ``--force`` clean the directory."""
LOCK = ".sensorppo.lock"
"""The writers' lock (:mod:`sensorppo.rundir.lock`)."""
LEGACY_LOCK = ".job.lock"
"""The grid's lock file before the run directory had one lock; still honoured, never created."""
EVAL_BACKUP = "eval.csv.damaged-*"
"""A damaged eval.csv moved aside by ``evaluate`` before it stopped rewriting them (kept by ``--force``)."""
EVAL_BESIDE = "eval*.csv.new-*"
"""An evaluation written beside a damaged table, which ``evaluate`` never rewrites (kept by ``--force``)."""

OUTPUT_FILES = (CONFIG, STATUS, METRICS, EPISODES, EVAL, MODEL, REFERENCE)
"""Top-level files that ``--force`` removes."""
OUTPUT_DIRS = {CHECKPOINTS: ("last.pt", "prev.pt", "*.tmp"), TB: ("events.out.tfevents.*",),
               TRACES: ("*.npz", "*.gif", "*.mp4", "*.tmp*"), BOUND: ("*.json", "*.png", "*.pdf", "*.svg"),
               SNAPSHOTS: ("model-*.pt", "*.tmp")}
"""Subdirectories that ``--force`` empties, with the names sensorppo writes in each."""
KEPT_FILES = (JOB, JOB_LOG, MARKER, LOCK, LEGACY_LOCK)
"""sensorppo's own files that ``--force`` keeps: the grid's record of attempts, the marker, the locks."""
RESULTS = (EVAL, METRICS, EPISODES, MODEL, f"{CHECKPOINTS}/{LAST}", f"{CHECKPOINTS}/{PREVIOUS}")
"""Files holding computed results: a directory with any of them and no config.json is not overwritten."""


class RunDirError(ValueError):
    """A run directory (or one of its files) that a command refuses to use; the message names it."""


def _temporary(name: str, owners: tuple[str, ...] = (*OUTPUT_FILES, *KEPT_FILES)) -> bool:
    """``config.json.tmp``, ``job.json.1234.tmp``, ``eval.csv.k3j_9x2q.tmp``: an atomic write of one of
    ``owners`` (or of a snapshot evaluation ``eval-at-STEP.csv``) cut short."""
    if not name.endswith(".tmp"):
        return False
    base = name[: -len(".tmp")]
    stem, _, tag = base.rpartition(".")
    candidates = [base] + ([stem] if stem and tag and all(c.isalnum() or c == "_" for c in tag) else [])
    return any(c in owners or _eval_at(c) for c in candidates)


def snapshot_name(step: int) -> str:
    """``snapshots/model-STEP.pt``: the model kept at ``step`` (as asked, not the iteration's exact step)."""
    return f"{SNAPSHOTS}/model-{int(step)}.pt"


def eval_name(at: int | None) -> str:
    """eval.csv for the final model, ``eval-at-STEP.csv`` for the snapshot kept at ``at``."""
    return EVAL if at is None else f"eval-at-{int(at)}.csv"


def _eval_at(name: str) -> bool:
    return name.startswith("eval-at-") and name.endswith(".csv") and name[len("eval-at-"):-4].isdigit()


def _own_file(name: str) -> bool:
    return (name in OUTPUT_FILES or name in KEPT_FILES or fnmatch.fnmatch(name, EVAL_BACKUP)
            or fnmatch.fnmatch(name, EVAL_BESIDE)
            or _temporary(name) or _eval_at(name))


@dataclass
class Contents:
    """What is in a directory, split into sensorppo's entries and everything else."""

    path: Path
    exists: bool
    marked: bool = False
    entries: list[str] = field(default_factory=list)
    foreign: list[str] = field(default_factory=list)
    """Entries sensorppo never writes (``notes.md``, ``tb/other.txt``), relative to ``path``."""

    @property
    def has_config(self) -> bool:
        return CONFIG in self.entries

    @property
    def recognized(self) -> bool:
        """sensorppo's run directory: marked, or config.json with nothing but sensorppo's files."""
        return self.marked or (self.has_config and not self.foreign)

    @property
    def empty(self) -> bool:
        return not [e for e in self.entries if e not in (MARKER, LOCK)]

    def results(self) -> list[str]:
        """The result files present (eval.csv, metrics.csv, model.pt, checkpoints ...)."""
        return [r for r in RESULTS if (self.path / r).is_file()]


def inspect(path: str | Path) -> Contents:
    """List ``path``'s entries and tell sensorppo's from others (a missing directory is empty)."""
    path = Path(path)
    if not path.is_dir():
        if path.exists():
            raise RunDirError(f"{path} is a file, not a run directory")
        return Contents(path, exists=False)
    entries = sorted(os.listdir(path))
    out = Contents(path, exists=True, marked=MARKER in entries, entries=entries)
    for name in entries:
        full = path / name
        if full.is_symlink():
            out.foreign.append(name)  # never followed: a link may point anywhere
        elif name in OUTPUT_DIRS and full.is_dir():
            out.foreign += [f"{name}/{inner}" for inner in sorted(os.listdir(full))
                            if not _own_inner(full, name, inner)]
        elif not (_own_file(name) and full.is_file()):
            out.foreign.append(name)
    return out


def _own_inner(folder: Path, name: str, inner: str) -> bool:
    """Whether ``name/inner`` is a file sensorppo writes in that subdirectory."""
    full = folder / inner
    return (full.is_file() and not full.is_symlink()
            and any(fnmatch.fnmatch(inner, p) for p in OUTPUT_DIRS[name]))


def links_in(path: str | Path) -> list[str]:
    """The entries of ``path`` (and of sensorppo's subfolders in it) that are symbolic links, relative to it."""
    path = Path(path)
    found = []
    try:
        names = sorted(os.listdir(path))
    except OSError:
        return []
    for name in names:
        full = path / name
        if full.is_symlink():
            found.append(name)
        elif name in OUTPUT_DIRS and full.is_dir():
            found += [f"{name}/{inner}" for inner in sorted(os.listdir(full)) if (full / inner).is_symlink()]
    return found


def refuse_links(path: str | Path, command: str = "write") -> None:
    """:class:`RunDirError` when ``path`` itself or any entry of it is a symbolic link: a directory from
    elsewhere may ship links to files outside it, and a write through one would land there."""
    path = Path(path)
    if path.is_symlink():
        raise RunDirError(f"{path} is a symbolic link (to {os.readlink(path)!r}); sensorppo {command} writes only "
                          f"into real directories: give the directory it points to, if you trust it")
    links = links_in(path)
    if links:
        shown = ", ".join(links[:8]) + (f" and {len(links) - 8} more" if len(links) > 8 else "")
        raise RunDirError(f"{path} holds symbolic links ({shown}); sensorppo {command} refuses to write into a "
                          f"directory with links, since a write could follow one out of it. Remove them "
                          f"(they are not sensorppo's) or copy the run without links (cp -rL, after checking "
                          f"where they point)")


def is_run_dir(path: str | Path) -> bool:
    """Whether ``path`` is a run directory (marked, or holding config.json)."""
    path = Path(path)
    return (path / MARKER).is_file() or (path / CONFIG).is_file()


def run_owning(path: str | Path) -> Path | None:
    """The run directory that ``path`` would be one of sensorppo's files of (``RUN/model.pt``,
    ``RUN/checkpoints/last.pt``, ``RUN/tb``), else None."""
    path = Path(path)
    parent = path.parent
    if is_run_dir(parent) and (_own_file(path.name) or path.name in OUTPUT_DIRS):
        return parent
    if parent.name in OUTPUT_DIRS and is_run_dir(parent.parent):
        return parent.parent
    return None


def started(path: str | Path) -> bool:
    """Whether a run computed anything that cannot simply be redone: a checkpoint, a model, an evaluation.

    A run that failed before its first checkpoint (a wrong ``--device``, say) has not started: its
    directory does not block a corrected retry.
    """
    path = Path(path)
    return any((path / r).is_file() for r in (MODEL, EVAL, f"{CHECKPOINTS}/{LAST}", f"{CHECKPOINTS}/{PREVIOUS}"))


def remove_outputs(path: str | Path) -> list[str]:
    """Remove sensorppo's training and evaluation outputs from a recognized run directory.

    Returns what was removed (``tb/`` with a count for directories). Keeps the grid's ``job.json`` /
    ``job.log``, the marker, the locks, moved-aside evaluation backups and every entry sensorppo does
    not write. Raises :class:`RunDirError` for a directory sensorppo does not recognize as its own.
    """
    contents = inspect(path)
    path = Path(path)
    if not contents.exists:
        return []
    if not contents.recognized:
        shown = ", ".join(contents.foreign[:6]) + (" ..." if len(contents.foreign) > 6 else "")
        why = (f"it holds files sensorppo does not write ({shown})" if contents.foreign
               else "it holds no config.json")
        raise RunDirError(f"{path} is not a sensorppo run directory (no {MARKER} marker, and {why}); --force "
                          f"only cleans directories sensorppo created. Use another --run-dir, or move the "
                          f"files yourself")
    removed = []
    for name in contents.entries:
        full = path / name
        if full.is_symlink():
            continue
        if full.is_file() and (name in OUTPUT_FILES or _temporary(name, OUTPUT_FILES) or _eval_at(name)):
            full.unlink()
            removed.append(name)
        elif name in OUTPUT_DIRS and full.is_dir():
            files = [f for f in sorted(os.listdir(full)) if _own_inner(full, name, f)]
            for f in files:
                (full / f).unlink()
            if not os.listdir(full):
                full.rmdir()  # only once empty: nothing foreign goes with it
            if files:
                removed.append(f"{name}/ ({len(files)} file{'s' if len(files) != 1 else ''})")
    return removed


def mark(path: str | Path, by: str) -> None:
    """Write the marker that makes ``path`` a run directory sensorppo created."""
    text = json.dumps({"created": utc_timestamp(), "by": by}, indent=2) + "\n"
    atomic_write_text(Path(path) / MARKER, text, per_process=True)


def create(path: str | Path, by: str) -> bool:
    """Create the run directory ``path`` (parents too) and mark it; True when it did not exist.

    An existing empty directory is marked as well; an existing directory with files in it is left
    unmarked (sensorppo did not create what is in it).
    """
    path = Path(path)
    new = not path.exists()
    path.mkdir(parents=True, exist_ok=True)
    if not (path / MARKER).exists() and (new or not os.listdir(path)):
        mark(path, by)
    return new


def describe(names: list[str]) -> str:
    """``a, b and c``."""
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]
