"""Sensor logs for fitting the failure process: reading LOG.csv, the groups, and the statistics the
likelihood needs, computed once per log.

LOG.csv has one row per time step and one 0/1 column per sensor (the header names the sensors), plus an
optional ``episode`` column: the chains restart where its value changes. Observed means 1.

What the fit needs from a group's mask ``X[t, i] = z_i(t) * y(t)`` (:mod:`sensorppo.failure.fit_em`): at a
step where some sensor of the group is up, ``y = 1`` and every ``z_i = X[t, i]`` is known; only the
*blackouts*, runs of steps where all its sensors are down, hide the state. So a group's log reduces to
counts of known transitions plus a list of blackout runs with their boundaries, all per episode, so that
a bootstrap over episodes only reweights them.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

EPISODE = "episode"
"""The optional column that numbers the episodes."""

KNOWN, START, END = 0, 1, 2
"""Run boundary kinds: a known state (y = 1, z observed), the episode start (stationary law), its end."""


@dataclass(frozen=True)
class SensorLog:
    """A log's masks and where its episodes start."""

    names: tuple[str, ...]
    masks: np.ndarray  # [T, d] bool, True = observed
    starts: np.ndarray  # [E + 1] row index of each episode start, then T
    source: str = "log"

    @property
    def episodes(self) -> list[np.ndarray]:
        return [self.masks[a:b] for a, b in zip(self.starts[:-1], self.starts[1:], strict=True)]


def read_log(path: str | Path, blocks: int | None = None) -> SensorLog:
    """Read LOG.csv; values must be 0 or 1. ``blocks`` cuts a log into that many consecutive pieces treated
    as episodes (for a log without an episode column; a restart costs the fit a little information)."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"sensor log {path} does not exist")
    with p.open(newline="") as f:
        rows = list(csv.reader(f))
    if not rows or not rows[0]:
        raise ValueError(f"{path}: empty; the first line names the sensor columns")
    header = [h.strip() for h in rows[0]]
    if len(set(header)) != len(header) or any(not h for h in header):
        raise ValueError(f"{path}: column names must be distinct and non-empty, got {header}")
    body = [r for r in rows[1:] if any(c.strip() for c in r)]
    if not body:
        raise ValueError(f"{path}: no rows after the header")
    for n, r in enumerate(body, start=2):
        if len(r) != len(header):
            raise ValueError(f"{path}: line {n} has {len(r)} values, the header {len(header)}")
    sensors = [i for i, h in enumerate(header) if h != EPISODE]
    if not sensors:
        raise ValueError(f"{path}: no sensor columns (only {EPISODE!r})")
    values = np.empty((len(body), len(sensors)), dtype=bool)
    for n, r in enumerate(body):
        for k, i in enumerate(sensors):
            cell = r[i].strip()
            if cell not in ("0", "1", "0.0", "1.0"):
                raise ValueError(f"{path}: line {n + 2}, column {header[i]!r}: {cell!r} is not 0 or 1 (1 = observed)")
            values[n, k] = cell[0] == "1"
    if EPISODE in header:
        if blocks is not None:
            raise ValueError(f"{path}: has an {EPISODE!r} column; blocks is for logs without one")
        ids = [r[header.index(EPISODE)].strip() for r in body]
        starts = [0] + [t for t in range(1, len(ids)) if ids[t] != ids[t - 1]]
        seen: set[str] = set()
        for t in starts:
            if ids[t] in seen:
                raise ValueError(f"{path}: episode {ids[t]!r} appears again at line {t + 2}; the rows of an episode "
                                 "must be consecutive")
            seen.add(ids[t])
    else:
        n_blocks = 1 if blocks is None else int(blocks)
        if not 1 <= n_blocks <= len(body):
            raise ValueError(f"blocks must be in 1..{len(body)} (the log's rows), got {blocks}")
        starts = [int(v) for v in np.linspace(0, len(body), n_blocks + 1)[:-1].round()]
    names = tuple(header[i] for i in sensors)
    return SensorLog(names, values, np.asarray([*starts, len(body)], dtype=np.int64), str(path))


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
    runs: dict[str, list] = {k: [] for k in ("length", "episode", "left", "right", "a", "b")}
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
            runs["episode"].append(e)
            runs["left"].append(START if s == 0 else KNOWN)
            runs["right"].append(END if t == len(x) else KNOWN)
            runs["a"].append(x[s - 1] if s > 0 else np.zeros(n, dtype=bool))
            runs["b"].append(x[t] if t < len(x) else np.zeros(n, dtype=bool))
    r = Runs(np.asarray(runs["length"], dtype=np.int64), np.asarray(runs["episode"], dtype=np.int64),
             np.asarray(runs["left"], dtype=np.int64), np.asarray(runs["right"], dtype=np.int64),
             np.asarray(runs["a"], dtype=bool).reshape(-1, n), np.asarray(runs["b"], dtype=bool).reshape(-1, n))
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
           "chain_stats", "group_stats", "outage_starts", "parse_group_spec", "read_log"]
