"""Reading and writing a run directory's record files: atomically, and with errors naming file and key.

Every JSON record (config.json, status.json, grid.json) is written through a temporary sibling and a
rename, so a reader sees the old file or the new one, never half of one. Reading one that is torn
anyway, or holds a wrong type (a hand edit, a copy cut short), raises :class:`RunDirError` in one line
naming the file and the key. The CSV checks tell a table with a non-numeric cell by file, row and column.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sensorppo.rundir.layout import STATUS, RunDirError
from sensorppo.util import atomic_write_text, check_writable_target, make_dir

if TYPE_CHECKING:
    import pandas as pd

STATES = ("running", "stopped", "done", "failed")
"""status.json's ``state`` values."""
_STATUS_TYPES: dict[str, tuple[type, ...]] = {
    "state": (str,), "iteration": (int,), "num_iterations": (int,), "global_step": (int,),
    "updated": (str,), "error": (str,), "traceback": (str,), "signal": (str,), "failed_seeds": (dict,),
}
"""status.json keys and their JSON types (each may also be null)."""


MAX_JSON_BYTES = 16 * 2**20
"""The largest JSON record read (16 MB; sensorppo's are a few KB)."""


def write_json(path: str | Path, data: Any, *, per_process: bool = False, sort_keys: bool = False) -> None:
    """Write ``data`` as indented JSON to ``path`` atomically."""
    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=sort_keys) + "\n", per_process=per_process)


def read_json_object(path: str | Path) -> dict[str, Any]:
    """A JSON object from ``path``; :class:`RunDirError` names the file when it is torn or not an object."""
    path = Path(path)
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise RunDirError(f"{path} is not a text file (damaged?); restore it from a copy") from None
    if len(text) > MAX_JSON_BYTES:
        raise RunDirError(f"{path} is {len(text):,} characters, over the bound of {MAX_JSON_BYTES:,} for a record")
    try:
        data = json.loads(text)
    except RecursionError:
        raise RunDirError(f"{path} is nested too deeply to be a sensorppo record (damaged, or made to crash "
                          f"readers)") from None
    except ValueError as err:
        raise RunDirError(f"{path} is not valid JSON ({err}): the file is torn or was edited; restore it "
                          f"from a copy") from None
    if not isinstance(data, dict):
        raise RunDirError(f"{path} holds a JSON {type(data).__name__}, expected an object {{key: value}}")
    return data


def read_status(run_dir: str | Path) -> dict[str, Any]:
    """``RUN_DIR/status.json`` checked key by key ({} when there is none)."""
    path = Path(run_dir) / STATUS
    if not path.exists():
        return {}
    status = read_json_object(path)
    for key, types in _STATUS_TYPES.items():
        value = status.get(key)
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, types):
            raise RunDirError(f"{path}: key {key!r} must be {_json_type(types[0])} or null, got "
                              f"{json.dumps(value)[:60]}")
    if status.get("state") is not None and status["state"] not in STATES:
        raise RunDirError(f"{path}: key 'state' must be one of {', '.join(STATES)}, got {status['state']!r}")
    for seed, why in (status.get("failed_seeds") or {}).items():
        if not seed.lstrip("-").isdigit() or not isinstance(why, str):
            raise RunDirError(f"{path}: key 'failed_seeds' must map seed numbers to reasons "
                              f'{{"3": "why"}}, got {json.dumps({seed: why})[:60]}')
    return status


def _json_type(t: type) -> str:
    return {str: "a string", int: "an integer", dict: "an object", float: "a number"}.get(t, t.__name__)


# ---------------------------------------------------------------- tables


MAX_TABLE_BYTES = 2**30
"""The largest CSV record read (1 GiB): bounded before reading."""
_NAN_TEXT = ("nan", "-nan", "+nan", "NaN")


def _where(path: Path, row: int, column: str) -> str:
    return f"{path} row {row + 1} (line {row + 2}), column {column!r}"


def read_table(path: str | Path, required: Iterable[str], numeric: Iterable[str],
               allow_empty: Iterable[str] = (), *, integers: Iterable[str] = (),
               nan_ok: Iterable[str] | None = None) -> tuple[pd.DataFrame | None, str | None]:
    """A CSV with its ``required`` columns and numbers in ``numeric``: ``(table, None)`` or ``(None, why)``.

    ``why`` names the file and what is wrong with it: unreadable (binary, torn, too large), empty, missing
    columns, no final newline (a write cut short: its last row may be half a number), an empty cell in a
    required column (other than ``allow_empty``), a cell that is not a number, a non-integer in ``integers``,
    or NaN/inf outside ``nan_ok`` (default: NaN allowed in every numeric column, as metrics log it). The
    table comes back with ``numeric`` as numbers (``integers`` as int64, empty cells as NaN).
    """
    import pandas as pd

    path = Path(path)
    try:
        size = os.stat(path).st_size
        if size > MAX_TABLE_BYTES:
            return None, f"{path} is {size:,} bytes, over the bound of {MAX_TABLE_BYTES:,} for a record"
        # Every cell as written: an empty cell stays "" (pandas would read it as NaN, like "nan").
        df = pd.read_csv(path, encoding="utf-8-sig", dtype=str, keep_default_na=False)
        with open(path, "rb") as f:
            f.seek(size - 1)
            if f.read(1) not in (b"\n", b"\r"):
                return None, (f"{path} does not end with a newline: its last row was cut short (a write "
                              f"interrupted, a copy truncated)")
    except pd.errors.EmptyDataError:
        return None, f"{path} is empty"
    except (OSError, ValueError, UnicodeDecodeError) as err:  # ParserError is a ValueError
        return None, f"{path} cannot be read as CSV ({type(err).__name__}: {str(err).splitlines()[0][:80]})"
    required, numeric = list(required), list(numeric)
    finite_only = set(numeric) - set(numeric if nan_ok is None else nan_ok)
    # An empty cell is NaN where NaN is allowed (pandas writes NaN as ""), and missing elsewhere.
    empty_ok = set(allow_empty) | (set(numeric) - finite_only)
    missing = [c for c in required if c not in df.columns]
    if missing:
        return None, f"{path} lacks the columns {missing} (it has {list(df.columns)[:8]})"
    for column in required:
        if column in empty_ok:
            continue
        holes = df[column].str.strip() == ""
        if holes.any():
            return None, f"{_where(path, int(holes.to_numpy().nonzero()[0][0]), column)}: the cell is empty"
    for column in [c for c in numeric if c in df.columns]:
        raw = df[column].str.strip()
        empty = raw == ""
        values = pd.to_numeric(raw.where(~empty), errors="coerce")
        spelled_nan = raw.isin(_NAN_TEXT) | (raw.str.lower() == "nan")
        bad = values.isna() & ~empty & ~spelled_nan
        if column not in empty_ok:
            bad |= empty
        if bad.any():
            row = int(bad.to_numpy().nonzero()[0][0])
            return None, f"{_where(path, row, column)}: {raw.iloc[row][:40]!r} is not a number"
        if column in finite_only:
            nonfinite = ~empty.to_numpy() & ~np.isfinite(values.to_numpy(dtype=float))
            if nonfinite.any():
                row = int(nonfinite.nonzero()[0][0])
                return None, f"{_where(path, row, column)}: {raw.iloc[row][:40]!r} is not a finite number"
        if column in set(integers):
            wrong = values.isna() | (values != values.round()) | (values.abs() > 2**53)
            if wrong.any():
                row = int(wrong.to_numpy().nonzero()[0][0])
                return None, f"{_where(path, row, column)}: {raw.iloc[row][:40]!r} is not an integer"
            df[column] = values.astype("int64")
        else:
            df[column] = values.astype(float)
    return df, None


# ---------------------------------------------------------------- whole-or-absent output


def publish(target: str | Path, names: Iterable[str], build: Callable[[Path], Any]) -> Any:
    """Run ``build(staging)`` in a temporary directory inside ``target``, then move ``names`` into place.

    Each file of ``names`` replaces the one in ``target``; a directory's files are moved into the
    directory of that name (its other files are kept: nothing is deleted that this did not write). The
    moves happen in the order of ``names``, after ``build`` has finished; when ``build`` fails nothing in
    ``target`` changes. Returns what ``build`` returned.
    """
    target = make_dir(target)
    remove_stale_staging(target)
    prefix = f"{_STAGING}{socket.gethostname()}-{os.getpid()}-"
    staging = Path(tempfile.mkdtemp(prefix=prefix, dir=target))
    (staging / _STAGING_MARK).write_text("")  # only a directory holding this is ever removed as stale
    try:
        result = build(staging)
        for name in names:
            _move_into(staging / name, target / name)
        return result
    finally:
        with contextlib.suppress(OSError):
            shutil.rmtree(staging)  # the temporary directory made above, with whatever is left in it


_STAGING = ".staging-"
_STAGING_MARK = ".sensorppo-staging"


def remove_stale_staging(target: Path) -> list[str]:
    """Remove staging directories a killed :func:`publish` left in ``target``: ``.staging-HOST-PID-*`` of this
    host whose process is gone, real directories (never a link) holding the marker publish writes first, so a
    directory sensorppo did not create is never removed, whatever its name. Returns their names."""
    host = socket.gethostname()
    removed = []
    for entry in os.scandir(target):
        if not entry.name.startswith(f"{_STAGING}{host}-") or not entry.is_dir(follow_symlinks=False):
            continue
        pid = entry.name[len(f"{_STAGING}{host}-"):].split("-", 1)[0]
        mark = Path(entry.path) / _STAGING_MARK
        if not pid.isdigit() or _alive(int(pid)) or mark.is_symlink() or not mark.is_file():
            continue
        with contextlib.suppress(OSError):
            shutil.rmtree(entry.path)  # rmtree never follows links inside it
            removed.append(entry.name)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _move_into(new: Path, old: Path) -> None:
    if new.is_dir() and not new.is_symlink():
        make_dir(old)  # a linked folder in the target is refused, never written through
        for child in sorted(new.iterdir()):
            _move_into(child, old / child.name)
    elif new.exists():
        check_writable_target(old)
        os.replace(new, old)
