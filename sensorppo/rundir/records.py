"""Reading and writing a run directory's record files: atomically, and with errors naming file and key.

Every JSON record (config.json, status.json, grid.json) is written through a temporary sibling and a
rename, so a reader sees the old file or the new one, never half of one. Reading one that is torn
anyway, or holds a wrong type (a hand edit, a copy cut short), raises :class:`RunDirError` in one line
naming the file and the key. The CSV checks tell a table with a non-numeric cell by file, row and column.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sensorppo.rundir.layout import CONFIG, STATUS, RunDirError
from sensorppo.util import atomic_write_text

if TYPE_CHECKING:
    import pandas as pd

    from sensorppo.config import TrainConfig

STATES = ("running", "stopped", "done", "failed")
"""status.json's ``state`` values."""
_STATUS_TYPES: dict[str, tuple[type, ...]] = {
    "state": (str,), "iteration": (int,), "num_iterations": (int,), "global_step": (int,),
    "updated": (str,), "error": (str,), "traceback": (str,), "signal": (str,), "failed_seeds": (dict,),
}
"""status.json keys and their JSON types (each may also be null)."""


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
    try:
        data = json.loads(text)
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


def read_config(path: str | Path) -> TrainConfig:
    """A run's config from ``config.json`` (a run directory or the file), each key's type checked."""
    from sensorppo.config import TrainConfig

    path = Path(path)
    if path.is_dir() or not path.name.endswith(".json"):
        path = path / CONFIG
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist (is {path.parent} a run directory written by "
                                f"sensorppo train or sensorppo grid?)")
    try:
        return TrainConfig.from_record(read_json_object(path))
    except RunDirError:
        raise
    except (TypeError, ValueError) as err:
        raise RunDirError(f"{path}: {err}") from None


# ---------------------------------------------------------------- tables


def first_bad_cell(df: pd.DataFrame, columns: Iterable[str], allow_empty: Iterable[str] = ()) -> str | None:
    """Where ``df`` first holds a non-number in ``columns``: ``row 3, column 'return': 'abc'``, else None.

    Rows count from 1 after the header line. Empty cells are allowed in ``allow_empty`` (and ``nan``
    everywhere: metrics log NaN for an iteration without an episode).
    """
    import pandas as pd

    empty_ok = set(allow_empty)
    for column in columns:
        if column not in df.columns:
            continue
        raw = df[column]
        numbers = pd.to_numeric(raw, errors="coerce")
        bad = numbers.isna() & ~_nan_text(raw)
        if column in empty_ok:
            bad &= raw.notna()
        if bad.any():
            row = int(bad.to_numpy().nonzero()[0][0])
            return (f"row {row + 1} (line {row + 2}), column {column!r}: {str(raw.iloc[row])[:40]!r} is not a "
                    "number")
    return None


def _nan_text(raw: pd.Series) -> pd.Series:
    """Cells that are a spelled-out NaN (pandas reads ``nan`` as a float NaN already)."""
    def is_nan(value: Any) -> bool:
        if isinstance(value, float):
            return math.isnan(value)
        return isinstance(value, str) and value.strip().lower() in ("nan", "-nan", "+nan")

    return raw.map(is_nan).astype(bool)


def read_table(path: str | Path, required: Iterable[str], numeric: Iterable[str],
               allow_empty: Iterable[str] = ()) -> tuple[pd.DataFrame | None, str | None]:
    """A CSV with its ``required`` columns and numbers in ``numeric``: ``(table, None)`` or ``(None, why)``.

    ``why`` names the file and what is wrong with it: unreadable (binary, torn), empty, missing columns,
    or the row and column of the first cell that is not a number.
    """
    import pandas as pd

    path = Path(path)
    try:
        df = pd.read_csv(path)
    except pd.errors.EmptyDataError:
        return None, f"{path} is empty"
    except (OSError, ValueError, UnicodeDecodeError) as err:  # ParserError is a ValueError
        return None, f"{path} cannot be read as CSV ({type(err).__name__}: {str(err).splitlines()[0][:80]})"
    missing = [c for c in required if c not in df.columns]
    if missing:
        return None, f"{path} lacks the columns {missing} (it has {list(df.columns)[:8]})"
    cell = first_bad_cell(df, numeric, allow_empty)
    if cell is not None:
        return None, f"{path} {cell}"
    return df, None


# ---------------------------------------------------------------- whole-or-absent output


def publish(target: str | Path, names: Iterable[str], build: Callable[[Path], Any]) -> Any:
    """Run ``build(staging)`` in a temporary directory inside ``target``, then move ``names`` into place.

    Each file of ``names`` replaces the one in ``target``; a directory's files are moved into the
    directory of that name (its other files are kept: nothing is deleted that this did not write). The
    moves happen in the order of ``names``, after ``build`` has finished; when ``build`` fails nothing in
    ``target`` changes. Returns what ``build`` returned.
    """
    target = Path(target)
    target.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".staging-", dir=target))
    try:
        result = build(staging)
        for name in names:
            _move_into(staging / name, target / name)
        return result
    finally:
        with contextlib.suppress(OSError):
            shutil.rmtree(staging)  # the temporary directory made above, with whatever is left in it


def _move_into(new: Path, old: Path) -> None:
    if new.is_dir() and not new.is_symlink():
        old.mkdir(exist_ok=True)
        for child in sorted(new.iterdir()):
            _move_into(child, old / child.name)
    elif new.exists():
        os.replace(new, old)
