"""One writer per run directory: an exclusive ``flock`` on ``RUN_DIR/.sensorppo.lock``.

Every command that writes into a run directory (train, evaluate, export into it, a grid job) holds the
lock for as long as it writes; a second writer fails at once with one line naming the holder (pid, host,
command, since when), which the holder writes into the lock file. The kernel drops the lock when the
holding process dies, however it dies, so there are no stale locks to clean up. Readers (report, info,
``sensorppo.load``) take no lock.

The lock is re-entrant within a process (a grid job holds it and calls train and evaluate, which take it
again). A directory that still has the grid's earlier lock file ``.job.lock`` has that one taken too, so a
grid job of an earlier version still running there is never written over. On a filesystem without
``flock`` (some network mounts) commands run unlocked, as before.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import socket
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sensorppo.rundir import layout
from sensorppo.rundir.layout import JOB, LEGACY_LOCK, LOCK, MARKER, RunDirError
from sensorppo.util import open_nofollow, read_json, utc_timestamp


class RunDirBusy(RunDirError):
    """Another process holds the run directory's lock."""


@dataclass
class _Held:
    fds: list[int]
    count: int


_HELD: dict[str, _Held] = {}
"""Locks this process holds, by resolved run directory: a nested ``writing()`` only counts up."""


def _flock(fd: int) -> bool:
    """Try an exclusive lock; True when taken (or when the filesystem has no flock), False when held."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    except OSError as err:
        if err.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
            return False
        # No flock on this filesystem: run unlocked (liveness then rests on the status files alone).
    return True


def _unlock(fd: int) -> None:
    with contextlib.suppress(OSError):
        fcntl.flock(fd, fcntl.LOCK_UN)
    os.close(fd)


def holder(run_dir: str | Path) -> dict[str, Any] | None:
    """Who holds the lock of ``run_dir`` ({pid, host, command, since}), or None when nobody does."""
    run_dir = Path(run_dir)
    key = str(run_dir.resolve())
    if key in _HELD:
        return _read_holder(run_dir / LOCK) or {"pid": os.getpid(), "host": socket.gethostname()}
    for name in (LOCK, LEGACY_LOCK):
        path = run_dir / name
        try:
            fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
        except OSError:
            continue
        try:
            free = _flock(fd)
        finally:
            _unlock(fd)
        if not free:
            return _read_holder(path) if name == LOCK else _legacy_holder(run_dir)
    return None


def is_locked(run_dir: str | Path) -> bool:
    """True when some process is writing into ``run_dir`` right now."""
    return holder(run_dir) is not None


def _read_holder(path: Path) -> dict[str, Any]:
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)  # a planted link is not read
        with os.fdopen(fd, "rb") as f:
            data = json.loads(f.read(4096).decode("utf-8", "replace") or "{}")
    except (OSError, ValueError):
        data = {}
    return data if isinstance(data, dict) else {}


def _legacy_holder(run_dir: Path) -> dict[str, Any]:
    """What job.json says about a grid job of an earlier version holding ``.job.lock``."""
    record = read_json(run_dir / JOB) or {}
    return {"pid": record.get("pid"), "host": record.get("host"), "command": "grid job (.job.lock)",
            "since": record.get("started")}


def busy_message(run_dir: Path, info: dict[str, Any]) -> str:
    who = f"pid {info.get('pid', '?')} on {info.get('host', '?')}"
    what = f", {info['command']}" if info.get("command") else ""
    since = f", since {info['since']}" if info.get("since") else ""
    return (f"{run_dir} is in use by another sensorppo process ({who}{what}{since}); one process writes "
            f"into a run directory at a time: wait for it to end, or stop it")


def acquire(run_dir: str | Path, command: str) -> None:
    """Take the lock of the existing directory ``run_dir`` for ``command``; :class:`RunDirBusy` if held."""
    run_dir = Path(run_dir)
    key = str(run_dir.resolve())
    if key in _HELD:
        _HELD[key].count += 1
        return
    layout.refuse_links(run_dir, command)  # every writer comes through here: no write may follow a link
    fd = open_nofollow(run_dir / LOCK, os.O_RDWR | os.O_CREAT)  # never truncates: it may be another's lock
    if not _flock(fd):
        info = _read_holder(run_dir / LOCK)
        os.close(fd)
        raise RunDirBusy(busy_message(run_dir, info))
    fds = [fd]
    if (run_dir / LEGACY_LOCK).exists():
        legacy = open_nofollow(run_dir / LEGACY_LOCK, os.O_RDWR)
        if not _flock(legacy):
            os.close(legacy)
            _unlock(fd)
            raise RunDirBusy(busy_message(run_dir, _legacy_holder(run_dir)))
        fds.append(legacy)
    info = {"pid": os.getpid(), "host": socket.gethostname(), "command": command, "since": utc_timestamp()}
    with contextlib.suppress(OSError):
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
    _HELD[key] = _Held(fds, 1)


def release(run_dir: str | Path) -> None:
    """Give back one :func:`acquire` of ``run_dir``; the lock goes when the outermost one is released."""
    key = str(Path(run_dir).resolve())
    held = _HELD.get(key)
    if held is None:
        return
    held.count -= 1
    if held.count == 0:
        del _HELD[key]
        with contextlib.suppress(OSError):
            os.ftruncate(held.fds[0], 0)  # nobody holds it: no stale holder line
        for fd in reversed(held.fds):
            _unlock(fd)


@contextlib.contextmanager
def locked(run_dir: str | Path, command: str) -> Iterator[None]:
    """Hold the lock of the existing directory ``run_dir`` inside a ``with`` block."""
    acquire(run_dir, command)
    try:
        yield
    finally:
        release(run_dir)


@contextlib.contextmanager
def writing(run_dir: str | Path, command: str, create: bool = True) -> Iterator[bool]:
    """Create (and mark) ``run_dir`` when ``create`` and it is missing, then hold its lock.

    Yields whether the directory was created here. A directory created here that is left with nothing
    but the marker and the lock (the command refused, or failed before writing) is removed again, so a
    command that never started leaves nothing behind.
    """
    run_dir = Path(run_dir)
    if not create and not run_dir.is_dir():
        raise RunDirError(f"{run_dir} is not a directory")
    made = layout.create(run_dir, f"sensorppo {command}") if create else False

    def remove_if_unused() -> None:
        with contextlib.suppress(OSError):
            if made and set(os.listdir(run_dir)) <= {MARKER, LOCK}:
                for name in (MARKER, LOCK):
                    (run_dir / name).unlink(missing_ok=True)
                run_dir.rmdir()

    try:
        acquire(run_dir, command)
    except BaseException:
        remove_if_unused()
        raise
    try:
        yield made
    finally:
        try:
            if _HELD.get(str(run_dir.resolve()), _Held([], 1)).count == 1:
                remove_if_unused()
        finally:
            release(run_dir)
