"""Small helpers shared across the package: atomic file writes, UTC timestamps, durations, thread setup.

Nothing here imports torch at module level: the grid's job processes import this module before they
choose their thread count, which must happen before torch starts its thread pools.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

THREADS_ENV = "SENSORPPO_THREADS"
DEFAULT_THREADS = 1
# Libraries that size their own thread pools from the environment (OpenMP, MKL) when they start.
_POOL_ENVS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")


# ---------------------------------------------------------------- files


def atomic_write(path: Path | str, write: Callable[[Path], object], *, per_process: bool = False) -> None:
    """Write ``path`` through ``write(tmp)`` on a temporary sibling, then rename it over ``path``.

    A kill never leaves a half-written ``path``: readers see the old file or the new one. The temporary
    file is ``<name>.tmp``, or ``<name>.<pid>.tmp`` with ``per_process`` (for files that several
    processes may write at once, such as a grid job's ``job.json``).
    """
    path = Path(path)
    suffix = f".{os.getpid()}.tmp" if per_process else ".tmp"
    tmp = path.with_name(path.name + suffix)
    write(tmp)
    os.replace(tmp, path)


def atomic_write_text(path: Path | str, text: str, *, per_process: bool = False) -> None:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_write`)."""
    atomic_write(path, lambda tmp: tmp.write_text(text), per_process=per_process)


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


def counted(n: int, noun: str, plural: str | None = None) -> str:
    """``n`` with its noun in the right number: ``counted(1, "seed")`` is "1 seed", ``counted(4, "seed")``
    "4 seeds" (``plural`` for nouns that do not take an s)."""
    return f"{n:,} {noun if n == 1 else (plural or noun + 's')}"
