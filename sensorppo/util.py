"""Small helpers shared across the package: atomic file writes, UTC timestamps, durations, thread setup.

Nothing here imports torch at module level: the grid's job processes import this module before they
choose their thread count, which must happen before torch starts its thread pools.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import stat
import tempfile
from collections.abc import Callable, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

THREADS_ENV = "SENSORPPO_THREADS"
DEFAULT_THREADS = 1
# Libraries that size their own thread pools from the environment (OpenMP, MKL) when they start.
_POOL_ENVS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")


# ---------------------------------------------------------------- files


class UnsafePathError(OSError):
    """A write refused because its target, its folder or an entry it would pass through is a symbolic link
    or not a regular file: a directory from elsewhere may plant links to files outside it."""


def _lstat(path: Path) -> os.stat_result | None:
    try:
        return os.lstat(path)
    except FileNotFoundError:
        return None


def check_writable_target(path: Path | str) -> Path:
    """``path`` if a write may replace it: its folder is a real directory (not a link) and it is absent or a
    regular file (not a link, a fifo, a device or a directory). Raises :class:`UnsafePathError` otherwise."""
    path = Path(path)
    parent = path.parent
    st = _lstat(parent)
    if st is not None and stat.S_ISLNK(st.st_mode):
        raise UnsafePathError(f"refusing to write {path}: its folder {parent} is a symbolic link (to "
                              f"{os.readlink(parent)!r}); sensorppo never writes through links")
    st = _lstat(path)
    if st is not None and not stat.S_ISREG(st.st_mode):
        kind = "a symbolic link" if stat.S_ISLNK(st.st_mode) else "not a regular file"
        raise UnsafePathError(f"refusing to write {path}: it is {kind}; sensorppo writes regular files only "
                              f"and never through links (remove it, or use another directory)")
    return path


def atomic_write(path: Path | str, write: Callable[[Path], object], *, per_process: bool = False) -> None:
    """Write ``path`` through ``write(tmp)`` on a temporary sibling, then rename it over ``path``.

    A kill never leaves a half-written ``path``: readers see the old file or the new one. The temporary
    file is created exclusively (``O_EXCL``) with an unpredictable name ``<name>.<random>.tmp`` in the
    target's folder, so no link planted beside the target can redirect the write; the target itself and
    its folder must not be links (:func:`check_writable_target`). ``per_process`` is accepted for callers
    written when the name was ``<name>.<pid>.tmp``; every temporary name is unique now.
    """
    del per_process  # every temporary file is unique to its writer
    path = check_writable_target(path)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f"{path.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        st = os.lstat(tmp)
        if not stat.S_ISREG(st.st_mode):  # replaced under us: never rename something else into place
            raise UnsafePathError(f"refusing to write {path}: its temporary file {tmp} was replaced")
        check_writable_target(path)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path | str, text: str, *, per_process: bool = False) -> None:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_write`)."""
    atomic_write(path, lambda tmp: tmp.write_text(text), per_process=per_process)


def open_nofollow(path: Path | str, flags: int, mode: int = 0o644) -> int:
    """``os.open`` that refuses a symbolic link at ``path`` (``O_NOFOLLOW``) or in its folder, and anything
    but a regular file once open (checked with ``fstat``); returns the file descriptor."""
    path = check_writable_target(path)
    try:
        fd = os.open(path, flags | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0), mode)
    except OSError as err:
        if err.errno == errno.ELOOP:
            raise UnsafePathError(f"refusing to open {path}: it is a symbolic link; sensorppo never writes "
                                  f"through links") from None
        raise
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise UnsafePathError(f"refusing to open {path}: it is not a regular file")
    return fd


def open_append(path: Path | str, binary: bool = False, buffering: int = -1):
    """A file object appending to ``path`` (created when missing) that never follows a link."""
    fd = open_nofollow(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT)
    return os.fdopen(fd, "ab" if binary else "a", buffering=buffering)


def make_dir(path: Path | str) -> Path:
    """``mkdir -p`` that refuses when ``path`` or a folder it creates into is a symbolic link."""
    path = Path(path)
    st = _lstat(path)
    if st is not None and stat.S_ISLNK(st.st_mode):
        raise UnsafePathError(f"refusing to use {path}: it is a symbolic link (to {os.readlink(path)!r}); "
                              f"sensorppo never writes through links")
    path.mkdir(parents=True, exist_ok=True)
    return path


# ---------------------------------------------------------------- time


def read_json(path: Path | str) -> dict[str, Any] | None:
    """A JSON file's content, or None when it is missing or torn."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def utc_timestamp() -> str:
    """The current UTC time to the second, ISO 8601 with offset: ``2024-01-01T12:00:00+00:00``.

    Every timestamp the package writes (status.json, job.json, grid.log, the report) has this form, so
    timestamps compare correctly as strings.
    """
    return datetime.now(UTC).isoformat(timespec="seconds")


def fmt_duration(seconds: float) -> str:
    """A duration for progress lines: ``1h05m`` from an hour on, ``4m07s`` below (negative: ``0m00s``)."""
    seconds = int(max(seconds, 0))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


# ---------------------------------------------------------------- threads


def thread_count(environ: Mapping[str, str] | None = None) -> int:
    """The thread count an entry point uses: ``SENSORPPO_THREADS`` (default 1).

    One thread is the default because two made small-model updates several times slower on some
    machines; others (large matmuls on AMX CPUs) gain from more, so measure before raising it.
    """
    env = os.environ if environ is None else environ
    raw = env.get(THREADS_ENV, "").strip()
    if not raw:
        return DEFAULT_THREADS
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"{THREADS_ENV} must be a whole number >= 1, got {raw!r}")
    return n


def configure_threads(n: int | None = None) -> int:
    """Set this process's thread count (``n``, or :func:`thread_count` when None) and return it.

    Called once by each entry point (the ``sensorppo`` command, a grid job process, a benchmark main),
    never by library functions. Sets torch's intra-op threads and ``OMP_NUM_THREADS`` /
    ``MKL_NUM_THREADS``, which processes started from this one inherit.
    """
    n = thread_count() if n is None else int(n)
    if n < 1:
        raise ValueError(f"thread count must be >= 1, got {n}")
    for name in _POOL_ENVS:
        os.environ[name] = str(n)
    import torch  # after the environment: OpenMP reads it when torch starts

    torch.set_num_threads(n)
    return n


def printable(text: object, limit: int | None = None) -> str:
    """``text`` with control characters (terminal escapes included) shown escaped, cut to ``limit``: safe to
    print or embed when it came from a file."""
    out = "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(text))
    return out if limit is None else out[:limit]


def counted(n: int, noun: str, plural: str | None = None) -> str:
    """``n`` with its noun in the right number: ``counted(1, "seed")`` is "1 seed", ``counted(4, "seed")``
    "4 seeds" (``plural`` for nouns that do not take an s)."""
    return f"{n:,} {noun if n == 1 else (plural or noun + 's')}"
