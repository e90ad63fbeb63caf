"""Sensor logs for fitting the failure process: reading LOG.csv, the groups, and the statistics the
likelihood needs, computed once per log.

LOG.csv has one row per time step and one 0/1 column per sensor (the header names the sensors), plus an
optional ``episode`` column: the chains restart where its value changes. Observed means 1.

What the fit needs from a group's mask ``X[t, i] = z_i(t) * y(t)`` (:mod:`sensorppo.failure.fit.em`): at a
step where some sensor of the group is up, ``y = 1`` and every ``z_i = X[t, i]`` is known; only the
*blackouts*, runs of steps where all its sensors are down, hide the state. So a group's log reduces to
counts of known transitions plus a list of blackout runs with their boundaries, all per episode, so that
a bootstrap over episodes only reweights them.
"""

from __future__ import annotations

import csv
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sensorppo.util import counted

EPISODE = "episode"
"""The optional column that numbers the episodes."""
TIME_NAMES = ("t", "time")
"""Columns with these names (any case) hold time, never a sensor; ``--time-column`` names another."""
MAX_ROWS = 2_000_000
"""Most rows (time steps) a log may have."""
MAX_SENSORS = 1024
"""Most sensor columns a log may have."""
MAX_CELLS = 50_000_000
"""Most rows x sensors (the masks take one byte each while reading)."""
MAX_EPISODE_CELLS = 2_000_000
"""Most episodes x sensors (the statistics hold six counts per sensor and episode)."""
_BITS = {"0": 0, "1": 1, "0.0": 0, "1.0": 1}

KNOWN, START, END = 0, 1, 2
"""Run boundary kinds: a known state (y = 1, z observed), the episode start (stationary law), its end."""


@dataclass(frozen=True)
class SensorLog:
    """A log's masks and where its episodes start."""

    names: tuple[str, ...]
    masks: np.ndarray  # [T, d] bool, True = observed
    starts: np.ndarray  # [E + 1] row index of each episode start, then T
    source: str = "log"
    time_column: str | None = None
    times: np.ndarray | None = None  # [T] the time column's values, when the log has one

    @property
    def episodes(self) -> list[np.ndarray]:
        return [self.masks[a:b] for a, b in zip(self.starts[:-1], self.starts[1:], strict=True)]


def _cells(path: str | Path) -> Iterator[tuple[int, list[str]]]:
    """(line number, cells) of every CSV row, a UTF-8 byte-order mark dropped; decoding and CSV errors are
    reported with the file and line."""
    f = Path(path).open(newline="", encoding="utf-8-sig")
    reader = csv.reader(f)
    with f:
        while True:
            try:
                row = next(reader)
            except StopIteration:
                return
            except UnicodeDecodeError as e:
                raise ValueError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start} of a chunk read after "
                                 f"line {reader.line_num}); save the log as UTF-8") from None
            except csv.Error as e:
                raise ValueError(f"{path}: line {reader.line_num}: {e}") from None
            yield reader.line_num, row


def _columns(path: str | Path, header: list[str], time_column: str | None) -> tuple[list[int], int | None]:
    """The sensor columns and the time column (``--time-column`` or one named t/time), by index."""
    if len(set(header)) != len(header) or any(not h for h in header):
        raise ValueError(f"{path}: column names must be distinct and non-empty, got {header}")
    if time_column is not None and time_column not in header:
        raise ValueError(f"--time-column: {path} has no column {time_column!r}; its columns: {', '.join(header)}")
    times = [i for i, h in enumerate(header) if h == time_column or h.lower() in TIME_NAMES]
    if len(times) > 1:
        raise ValueError(f"{path}: several time columns ({', '.join(header[i] for i in times)}); a log has one "
                         "(columns named t or time, or --time-column NAME, are never sensors)")
    sensors = [i for i, h in enumerate(header) if h != EPISODE and i not in times]
    if not sensors:
        raise ValueError(f"{path}: no sensor columns (only {', '.join(header)})")
    if len(sensors) > MAX_SENSORS:
        raise ValueError(f"{path}: {len(sensors)} sensor columns; the fitter takes at most {MAX_SENSORS}")
    return sensors, (times[0] if times else None)


def read_log(path: str | Path, blocks: int | None = None, time_column: str | None = None) -> SensorLog:
    """Read LOG.csv; values must be 0 or 1. ``blocks`` cuts a log into that many consecutive pieces treated
    as episodes (for a log without an episode column; a restart costs the fit a little information).

    A time column (``time_column``, or a column named ``t`` or ``time``) is never a sensor: its cells must be
    numbers that increase within an episode. The rows are the chain's steps; the times are only checked.
    Rows, sensors and episodes are bounded (:data:`MAX_ROWS`, :data:`MAX_SENSORS`, :data:`MAX_CELLS`,
    :data:`MAX_EPISODE_CELLS`) before memory is spent on them: the masks are stored as they are read."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"sensor log {path} does not exist")
    rows = _cells(p)
    first = next(rows, None)
    if first is None or not first[1]:
        raise ValueError(f"{path}: empty; the first line names the sensor columns")
    header = [h.strip() for h in first[1]]
    sensors, t_col = _columns(path, header, time_column)
    e_col = header.index(EPISODE) if EPISODE in header else None
    max_rows = min(MAX_ROWS, MAX_CELLS // len(sensors))
    bits = bytearray()  # one byte per cell: the log's size, nothing more
    starts: list[int] = [0]
    seen: set[str] = set()
    episode_id: str | None = None
    times: list[float] = []
    n = 0
    for line, r in rows:
        if not any(c.strip() for c in r):
            continue
        if len(r) != len(header):
            raise ValueError(f"{path}: line {line} has {len(r)} values, the header {len(header)}")
        if n == max_rows:
            raise ValueError(f"{path}: more than {max_rows} rows; the fitter takes at most {MAX_ROWS} rows and "
                             f"{MAX_CELLS} cells (rows x sensors)")
        for i in sensors:
            cell = r[i].strip()
            if cell not in _BITS:
                raise ValueError(f"{path}: line {line}, column {header[i]!r}: {cell!r} is not 0 or 1 (1 = observed)")
            bits.append(_BITS[cell])
        new_episode = False
        if e_col is not None:
            ident = r[e_col].strip()
            if n and ident != episode_id:
                if ident in seen:
                    raise ValueError(f"{path}: episode {ident!r} appears again at line {line}; the rows of an "
                                     "episode must be consecutive")
                starts.append(n)
                new_episode = True
            seen.add(ident)
            episode_id = ident
        if t_col is not None:
            times.append(_time(path, line, header[t_col], r[t_col], None if (new_episode or not n) else times[-1]))
        n += 1
    if not n:
        raise ValueError(f"{path}: no rows after the header")
    if e_col is not None and blocks is not None:
        raise ValueError(f"--blocks: {path} has an {EPISODE!r} column; --blocks is for logs without one")
    if e_col is None:
        n_blocks = 1 if blocks is None else int(blocks)
        if not 1 <= n_blocks <= n:
            raise ValueError(f"--blocks must be in 1..{n} (the log's rows), got {blocks}")
        starts = [int(v) for v in np.linspace(0, n, n_blocks + 1)[:-1].round()]
    if len(starts) * len(sensors) > MAX_EPISODE_CELLS:
        raise ValueError(f"{path}: {counted(len(starts), 'episode')} of {counted(len(sensors), 'sensor')}; the "
                         f"fitter takes at most {MAX_EPISODE_CELLS:,} (episodes x sensors)")
    masks = np.frombuffer(bytes(bits), dtype=np.uint8).reshape(n, len(sensors)).astype(bool)
    return SensorLog(tuple(header[i] for i in sensors), masks, np.asarray([*starts, n], dtype=np.int64), str(path),
                     header[t_col] if t_col is not None else None, np.asarray(times) if times else None)


def _time(path: str | Path, line: int, name: str, cell: str, before: float | None) -> float:
    """A time cell: a finite number, above the one before it in the same episode."""
    try:
        value = float(cell)
    except ValueError:
        value = float("nan")
    if not np.isfinite(value):
        raise ValueError(f"{path}: line {line}, column {name!r} (time): {cell.strip()!r} is not a finite number")
    if before is not None and value <= before:
        raise ValueError(f"{path}: line {line}, column {name!r} (time): {value:g} does not increase (the row before: "
                         f"{before:g}); rows must be in time order within an episode (a new episode needs an "
                         f"{EPISODE!r} column)")
    return value


def time_note(log: SensorLog) -> str | None:
    """A note when the time column's steps are uneven: the fit counts rows, not seconds."""
    if log.times is None or len(log.times) < 3:
        return None
    inside = np.ones(len(log.times) - 1, dtype=bool)
    inside[log.starts[1:-1] - 1] = False  # no step across an episode start
    dt = np.diff(log.times)[inside]
    if dt.size and dt.max() > 1.01 * dt.min():
        return (f"the time column {log.time_column!r} has uneven steps ({dt.min():.4g} to {dt.max():.4g}): the rates "
                "are per row (one logged step), not per unit of time")
    return None


def parse_group_spec(spec: str, names: tuple[str, ...]) -> tuple[tuple[tuple[int, ...], ...], tuple[str, ...]]:
    """``"imu=ax,ay;bus=0,1,2"`` -> index lists and group names; sensors by name or column index, a group's
    name optional (``group0``, ...). Every sensor is in at most one group; sensors in none have no group."""
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError("give the groups, e.g. --groups \"imu=ax,ay,az;bus=v1,v2\" (sensors by name or index, "
                         "groups separated by ';')")
    lists, labels, owner = [], [], {}
    for j, part in enumerate(spec.split(";")):
        label, sep, members = part.partition("=")
        label, members = (label.strip(), members) if sep else (f"group{j}", part)
        items = [m.strip() for m in members.split(",") if m.strip()]
        if not items:
            raise ValueError(f"--groups: group {j} ({label}) is empty")
        idx = []
        for m in items:
            if m in names:
                i = names.index(m)
            elif m.isdigit() and int(m) < len(names):
                i = int(m)
            else:
                raise ValueError(f"--groups: unknown sensor {m!r}; the log's sensors: {', '.join(names)} (or indices "
                                 f"0..{len(names) - 1})")
            if i in owner:
                raise ValueError(f"--groups: sensor {names[i]!r} is in group {owner[i]} and group {j}; every sensor "
                                 "is in at most one group")
            owner[i] = j
            idx.append(i)
        if len(idx) < 2:
            raise ValueError(f"--groups: group {label!r} has one sensor; with one sensor its own chain and its "
                             "group's cannot be told apart in a log (x = z * y is symmetric in them): give a group "
                             "at least two sensors, or leave the sensor out of --groups (no group layer)")
        lists.append(tuple(idx))
        labels.append(label)
    if len(set(labels)) != len(labels):
        raise ValueError(f"--groups: group names must be distinct, got {labels}")
    return tuple(lists), tuple(labels)


def _transition_counts(prev: np.ndarray, nxt: np.ndarray) -> np.ndarray:
    """[..., 4] counts of (up->up, up->down, down->up, down->down) over the first axis."""
    return np.stack([(prev & nxt).sum(0), (prev & ~nxt).sum(0), (~prev & nxt).sum(0), (~prev & ~nxt).sum(0)], -1)


@dataclass(frozen=True)
class Runs:
    """A group's blackout runs: length, episode, boundary kinds and the known sensor states beside them."""

    length: np.ndarray  # [R]
    episode: np.ndarray  # [R]
    left: np.ndarray  # [R] KNOWN or START
    right: np.ndarray  # [R] KNOWN or END
    a: np.ndarray  # [R, n] bool: z before the run (left KNOWN)
    b: np.ndarray  # [R, n] bool: z after the run (right KNOWN)
    offset: np.ndarray  # [R] the run's first row within its episode


@dataclass(frozen=True)
class GroupStats:
    """Everything the likelihood needs from one group's columns, per episode.

    ``y_known[e]`` and ``z_known[e, i]`` are counts ``(n11, n10, n01, n00, m1, m0)`` of the known
    transitions and known start states (1 = up); ``runs`` the blackouts."""

    sensors: tuple[int, ...]
    y_known: np.ndarray  # [E, 6]
    z_known: np.ndarray  # [E, n, 6]
    runs: Runs


def group_stats(log: SensorLog, sensors: tuple[int, ...]) -> GroupStats:
    """The known counts and the blackout runs of one group."""
    n, n_ep = len(sensors), len(log.starts) - 1
    y_known, z_known = np.zeros((n_ep, 6)), np.zeros((n_ep, n, 6))
    runs: dict[str, list] = {k: [] for k in ("length", "episode", "left", "right", "a", "b", "offset")}
    for e, x in enumerate(log.episodes):
        x = x[:, list(sensors)]
        known = x.any(axis=1)
        if known[0]:
            y_known[e, 4] += 1
            z_known[e, :, 4] += x[0]
            z_known[e, :, 5] += ~x[0]
        both = known[:-1] & known[1:]
        y_known[e, 0] += both.sum()
        z_known[e, :, :4] += _transition_counts(x[:-1][both], x[1:][both])
        edges = np.diff(np.concatenate([[1], known.astype(np.int8), [1]]))
        for s, t in zip(np.flatnonzero(edges == -1), np.flatnonzero(edges == 1), strict=True):  # run = [s, t)
            runs["length"].append(t - s)
            runs["offset"].append(s)
            runs["episode"].append(e)
            runs["left"].append(START if s == 0 else KNOWN)
            runs["right"].append(END if t == len(x) else KNOWN)
            runs["a"].append(x[s - 1] if s > 0 else np.zeros(n, dtype=bool))
            runs["b"].append(x[t] if t < len(x) else np.zeros(n, dtype=bool))
    r = Runs(np.asarray(runs["length"], dtype=np.int64), np.asarray(runs["episode"], dtype=np.int64),
             np.asarray(runs["left"], dtype=np.int64), np.asarray(runs["right"], dtype=np.int64),
             np.asarray(runs["a"], dtype=bool).reshape(-1, n), np.asarray(runs["b"], dtype=bool).reshape(-1, n),
             np.asarray(runs["offset"], dtype=np.int64))
    return GroupStats(tuple(sensors), y_known, z_known, r)


def chain_stats(log: SensorLog, sensors: tuple[int, ...]) -> np.ndarray:
    """[E, n, 6] counts of fully observed chains (sensors without a group layer: x = z)."""
    out = np.zeros((len(log.starts) - 1, len(sensors), 6))
    for e, x in enumerate(log.episodes):
        x = x[:, list(sensors)]
        out[e, :, :4] = _transition_counts(x[:-1], x[1:])
        out[e, :, 4], out[e, :, 5] = x[0], ~x[0]
    return out


def outage_starts(log: SensorLog) -> np.ndarray:
    """Per sensor: how many outages (runs of 0) the log holds, censored ones included."""
    out = np.zeros(len(log.names), dtype=np.int64)
    for x in log.episodes:
        down = ~x
        out += down[0] + (down[1:] & ~down[:-1]).sum(0)
    return out


def blackout_starts(stats: GroupStats) -> int:
    """How many blackouts (every sensor of the group down) the group's log holds."""
    return int(len(stats.runs.length))


__all__ = ["EPISODE", "END", "KNOWN", "START", "GroupStats", "Runs", "SensorLog", "blackout_starts",
           "chain_stats", "group_stats", "outage_starts", "parse_group_spec", "read_log", "time_note",
           "MAX_CELLS", "MAX_EPISODE_CELLS", "MAX_ROWS", "MAX_SENSORS", "TIME_NAMES"]
