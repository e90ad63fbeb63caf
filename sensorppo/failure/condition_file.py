"""Failure conditions from a TOML file: named sensors, explicit groups, rates per sensor and per group,
the fault mode per group, and the sensors' timing (docs/failure-model.md, "Conditions from a file").

A condition whose preset part ends in ``.toml`` (``robot.toml``, ``conds/robot.toml+hidden``) is a file.
:func:`read_condition_file` reads and checks it; the result, a :class:`ConditionFile`, carries the file's
content (not only its path), so a run records what it trained under and is evaluated later without the
file. :meth:`ConditionFile.params` builds the :class:`~sensorppo.failure.model.FailureParams`.

Every error names the file, the key and what is allowed; a file's mistakes are reported together, one
after the other on one line, as far as one mistake does not hide the next (a bad ``sensors`` stops the
checks of everything that names sensors). Counts are bounded before anything is sized by them.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from sensorppo.failure.faults import DRIFT_KINDS, FAULT_KINDS, FaultSpec
from sensorppo.failure.model import FailureParams
from sensorppo.failure.timing import MAX_DELAY, MAX_PERIOD, TIMING_KEYS, SensorTiming

SUFFIX = ".toml"
MAX_SENSORS = 10_000
"""The most sensors a condition file may describe (checked before any per-sensor table exists)."""
TOP_KEYS = ("name", "description", "sensors", "hidden", "p_fail", "p_recover", "p_group_fail", "p_group_recover",
            "fault", "fault_scale", "drift_kind", "drift_reset", *TIMING_KEYS, "groups", "sensor")
GROUP_KEYS = ("name", "sensors", "p_group_fail", "p_group_recover", "p_fail", "p_recover", "fault", "fault_scale",
              "drift_kind", "drift_reset", *TIMING_KEYS)
SENSOR_KEYS = ("p_fail", "p_recover", *TIMING_KEYS)
RATE_KEYS = ("p_fail", "p_recover")
FAULT_KEYS = ("fault", "fault_scale", "drift_kind", "drift_reset")
UNGROUPED = "ungrouped"
"""The name of the implicit group of the sensors no ``[[groups]]`` entry holds; it never fails."""
_T = TypeVar("_T")


def is_condition_file(preset: str) -> bool:
    """Whether a condition's preset part names a file (it ends in ``.toml``)."""
    return isinstance(preset, str) and preset.lower().endswith(SUFFIX)


def _digits(text: str) -> bool:
    """An index written as text (a table key): ASCII digits only (``"²".isdigit()`` is True, ``int`` refuses it)."""
    return text.isascii() and text.isdigit()


class _Mistake(ValueError):
    """One mistake in a file: the key and what is wrong with it."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"{key}: {message}")
        self.key, self.message = key, message


class _Checker:
    """Collects a file's mistakes; every message names the key."""

    def __init__(self, source: str) -> None:
        self.source = source
        self.mistakes: list[_Mistake] = []

    def fail(self, key: str, message: str) -> _Mistake:
        return _Mistake(key, message)

    def attempt(self, check: Callable[[], _T], default: _T) -> _T:
        """``check()``, or ``default`` with its mistake recorded (the checks go on)."""
        try:
            return check()
        except _Mistake as err:
            self.mistakes.append(err)
            return default

    def raise_all(self) -> None:
        if not self.mistakes:
            return
        parts = "; ".join(str(m) for m in self.mistakes)
        many = f"{len(self.mistakes)} mistakes: " if len(self.mistakes) > 1 else ""
        raise ValueError(f"failure condition {self.source}: {many}{parts}")

    def keys(self, table: Any, allowed: tuple[str, ...], where: str) -> dict[str, Any]:
        if not isinstance(table, dict):
            raise self.fail(where or "top level", f"must be a table, got {str(table)[:60]}")
        unknown = sorted(set(table) - set(allowed))
        if unknown:
            self.mistakes.append(self.fail(where or "top level",
                                           f"unknown key(s) {unknown}; allowed: {', '.join(allowed)}"))
        return table

    def prob(self, value: Any, key: str) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float) or not (math.isfinite(value)
                                                                                and 0.0 <= value <= 1.0):
            raise self.fail(key, f"must be a probability, a number in [0, 1], got {value!r}")
        return float(value)

    def fault(self, table: dict[str, Any], where: str, default: FaultSpec) -> FaultSpec:
        given = {k: table[k] for k in FAULT_KEYS if k in table}
        if not given:
            return default
        kind = given.get("fault", default.kind)
        if kind not in FAULT_KINDS:
            raise self.fail(f"{where}fault", f"must be one of {', '.join(FAULT_KINDS)}, got {kind!r}")
        drift_kind = given.get("drift_kind", default.drift_kind)
        if drift_kind not in DRIFT_KINDS:
            raise self.fail(f"{where}drift_kind", f"must be one of {', '.join(DRIFT_KINDS)}, got {drift_kind!r}")
        reset = given.get("drift_reset", default.drift_reset)
        if not isinstance(reset, bool):
            raise self.fail(f"{where}drift_reset", f"must be true or false, got {reset!r}")
        scale = given.get("fault_scale", default.scale)
        if isinstance(scale, bool) or not isinstance(scale, int | float) or not math.isfinite(scale) or scale < 0:
            raise self.fail(f"{where}fault_scale", f"must be a finite number >= 0, got {scale!r}")
        return FaultSpec(kind=kind, scale=float(scale), drift_kind=drift_kind, drift_reset=reset)

    def timing(self, table: dict[str, Any], where: str) -> dict[str, Any]:
        """The timing keys ``table`` gives, each checked on its own (their combination: :func:`_timings`)."""
        bounds = {"delay": (0, MAX_DELAY), "delay_max": (0, MAX_DELAY), "period": (1, MAX_PERIOD),
                  "phase": (0, MAX_PERIOD - 1)}
        out: dict[str, Any] = {}
        for key in TIMING_KEYS:
            if key not in table:
                continue
            value = table[key]
            if key == "stale_mask":
                ok = isinstance(value, bool)
                what = "must be true or false"
            else:
                low, high = bounds[key]
                ok = isinstance(value, int) and not isinstance(value, bool) and low <= value <= high
                what = f"must be a whole number of steps in [{low}, {high}]"
            if ok:
                out[key] = value
            else:
                self.mistakes.append(self.fail(f"{where}{key}", f"{what}, got {value!r}"))
        return out


def _sensor_names(c: _Checker, value: Any) -> tuple[tuple[str, ...], int]:
    """(names, count) from ``sensors``: a list of distinct names, or a count of unnamed sensors."""
    if isinstance(value, float):
        raise c.fail("sensors", f"must be a whole number of sensors, 1 to {MAX_SENSORS}, or a list of their names, "
                     f"got {value!r}")
    if isinstance(value, int) and not isinstance(value, bool):
        if not 1 <= value <= MAX_SENSORS:
            raise c.fail("sensors", f"must be the number of sensors, 1 to {MAX_SENSORS}, got {value}")
        return (), value
    if not isinstance(value, list) or not value or not all(isinstance(n, str) and n for n in value):
        raise c.fail("sensors", "must be a list of sensor names in observation order, or the number of sensors, "
                     f"got {str(value)[:60]}")
    if len(value) > MAX_SENSORS:
        raise c.fail("sensors", f"lists {len(value)} sensors; a condition file describes at most {MAX_SENSORS}")
    dup = sorted({n for n in value if value.count(n) > 1})
    if dup:
        raise c.fail("sensors", f"names must be distinct; repeated: {dup}")
    bad = [n for n in value if _digits(n)]
    if bad:
        raise c.fail("sensors", f"a name may not be a number (numbers are indices), got {bad}")
    return tuple(value), len(value)


def _index(c: _Checker, item: Any, names: tuple[str, ...], d: int, key: str) -> int:
    """A sensor given by name or by index (an int, or a digit string in a table key)."""
    if isinstance(item, str) and _digits(item):
        item = int(item)
    if isinstance(item, bool):
        raise c.fail(key, f"a sensor is a name or an index, got {item!r}")
    if isinstance(item, int):
        if not 0 <= item < d:
            raise c.fail(key, f"sensor index {item} is out of range: there are {d} sensors (0..{d - 1})")
        return item
    if isinstance(item, str) and item in names:
        return names.index(item)
    known = f"known names: {', '.join(names)}" if names else "the sensors have no names: give indices"
    raise c.fail(key, f"unknown sensor {item!r}; {known}")


@dataclass(frozen=True)
class ConditionFile:
    """A condition file's content (canonical JSON of the TOML tables) and where it was read from."""

    source: str
    text: str

    @property
    def content(self) -> dict[str, Any]:
        return json.loads(self.text)

    def to_record(self) -> dict[str, Any]:
        """What a run stores in config.json: the path it was given and the whole content."""
        return {"source": self.source, "content": self.content}

    @classmethod
    def from_record(cls, record: Any) -> ConditionFile:
        """A condition from what :meth:`to_record` wrote; checked again like a file."""
        if not isinstance(record, dict) or set(record) != {"source", "content"}:
            raise ValueError(f"a recorded failure condition must be {{'source': PATH, 'content': TABLE}}, got "
                             f"{str(record)[:80]}")
        out = cls(str(record["source"]), json.dumps(record["content"], sort_keys=True))
        out.params()  # the same checks as a file
        return out

    def params(self) -> FailureParams:
        """The failure model the file describes (see the module docstring and docs/failure-model.md)."""
        return build_params(self.content, self.source)


def read_condition_file(path: str | Path) -> ConditionFile:
    """Read and check a condition file (UTF-8, with or without a byte-order mark); a missing file or bad TOML
    is an error naming it."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"failure condition file {path} does not exist (a condition ending in {SUFFIX} "
                                "is a file; docs/failure-model.md shows the format)")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8-sig"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"failure condition {path}: not valid TOML: {err}") from None
    out = ConditionFile(str(path), json.dumps(data, sort_keys=True, default=str))
    out.params()
    return out


def build_params(data: dict[str, Any], source: str) -> FailureParams:
    """Check the tables of a condition file and build its :class:`FailureParams` (every mistake at once)."""
    c = _Checker(source)
    params = None
    try:
        params = _build(c, data, source)
    except _Mistake as err:  # one that stops the checks (no sensors to check the rest against)
        c.mistakes.append(err)
    c.raise_all()
    assert params is not None  # no mistakes: built
    return params


def _build(c: _Checker, data: Any, source: str) -> FailureParams | None:
    c.keys(data, TOP_KEYS, "")
    if "sensors" not in data:
        raise c.fail("sensors", "missing: give the sensor names in observation order, or their number")
    names, d = _sensor_names(c, data["sensors"])
    shared = {k: c.attempt(lambda k=k: c.prob(data[k], k), 0.0 if k.endswith("fail") else 1.0)
              for k in ("p_fail", "p_recover", "p_group_fail", "p_group_recover") if k in data}
    p_fail, p_recover = shared.get("p_fail", 0.0), shared.get("p_recover", 1.0)
    p_group_fail, p_group_recover = shared.get("p_group_fail", 0.0), shared.get("p_group_recover", 1.0)
    fault = c.attempt(lambda: c.fault(data, "", FaultSpec()), FaultSpec())
    top_timing = c.timing(data, "")
    groups_table = data.get("groups", [])
    if not isinstance(groups_table, list):
        c.mistakes.append(c.fail("groups", "must be an array of tables, [[groups]] entries"))
        groups_table = []
    if not groups_table and ("p_group_fail" in shared or "p_group_recover" in shared):
        c.mistakes.append(c.fail("p_group_fail", "group rates need groups: add [[groups]] entries (sensors = [...])"))
    owner: dict[int, int] = {}
    index_lists: list[tuple[int, ...]] = []
    group_names: list[str] = []
    group_rates: list[tuple[int, float, float]] = []
    group_faults: list[tuple[int, FaultSpec]] = []
    sensor_defaults: dict[int, dict[str, float]] = {}
    timing: dict[int, tuple[str, dict[str, Any]]] = {}  # sensor -> (where, its group's timing keys)
    for j, g in enumerate(groups_table):
        where = f"groups[{j}]."
        g = c.attempt(lambda g=g, j=j: c.keys(g, GROUP_KEYS, f"groups[{j}]"), None)
        if g is None:
            continue
        members = g.get("sensors")
        idx: list[int] = []
        if not isinstance(members, list) or not members:
            c.mistakes.append(c.fail(f"{where}sensors", "missing or empty: list the group's sensors (names or "
                                                        "indices)"))
        else:
            for m in members:
                i = c.attempt(lambda m=m, where=where: _index(c, m, names, d, f"{where}sensors"), None)
                if i is None:
                    continue
                if i in owner:
                    c.mistakes.append(c.fail(f"{where}sensors", f"sensor {names[i] if names else i} is already in "
                                             f"groups[{owner[i]}]; every sensor is in at most one group"))
                    continue
                owner[i] = j
                idx.append(i)
        if not idx:
            continue  # an empty group is a mistake above; it takes no index, so later groups keep theirs
        jj = len(index_lists)
        index_lists.append(tuple(idx))
        name = g.get("name", f"group{j}")
        if not isinstance(name, str) or not name:
            c.mistakes.append(c.fail(f"{where}name", f"must be a non-empty string, got {name!r}"))
            name = f"group{j}"
        group_names.append(name)
        if "p_group_fail" in g or "p_group_recover" in g:
            rate = c.attempt(lambda g=g, where=where: (
                c.prob(g.get("p_group_fail", p_group_fail), f"{where}p_group_fail"),
                c.prob(g.get("p_group_recover", p_group_recover), f"{where}p_group_recover")), None)
            if rate is not None:
                group_rates.append((jj, *rate))
        spec = c.attempt(lambda g=g, where=where: c.fault(g, where, fault), fault)
        if spec != fault:
            group_faults.append((jj, spec))
        for k in RATE_KEYS:
            if k in g:
                value = c.attempt(lambda g=g, k=k, where=where: c.prob(g[k], f"{where}{k}"), None)
                if value is not None:
                    for i in idx:
                        sensor_defaults.setdefault(i, {})[k] = value
        keys = c.timing(g, where)
        for i in idx:
            timing[i] = (f"groups[{j}]", keys)
    if len(set(group_names)) != len(group_names):
        c.mistakes.append(c.fail("groups", f"group names must be distinct, got {group_names}"))
    rest = tuple(i for i in range(d) if i not in owner)
    if rest:  # sensors in no group have no group layer: one implicit group that never fails
        if UNGROUPED in group_names:
            c.mistakes.append(c.fail("groups", f"{UNGROUPED!r} names the implicit group of the ungrouped sensors; "
                                               "rename it"))
        group_rates.append((len(index_lists), 0.0, 1.0))
        index_lists.append(rest)
        group_names.append(UNGROUPED)
    own_timing = _sensor_tables(c, data, names, d, sensor_defaults)
    sensor_rates = [(i, v.get("p_fail", p_fail), v.get("p_recover", p_recover))
                    for i, v in sorted(sensor_defaults.items())]
    hidden = data.get("hidden", [])
    hidden_idx: list[int] = []
    if not isinstance(hidden, list):
        c.mistakes.append(c.fail("hidden", f"must be a list of sensors (names or indices), got {str(hidden)[:60]}"))
    else:
        hidden_idx = [i for h in hidden if (i := c.attempt(lambda h=h: _index(c, h, names, d, "hidden"), None))
                      is not None]
    timings = _timings(c, d, names, top_timing, timing, own_timing)
    if c.mistakes:
        return None  # build_params reports them
    return FailureParams(p_fail, p_recover, p_group_fail, p_group_recover, groups=tuple(index_lists),
                         hidden=tuple(hidden_idx), fault=fault, sensor_rates=tuple(sensor_rates),
                         group_rates=tuple(group_rates), group_faults=tuple(group_faults), timing=timings,
                         names=names, group_names=tuple(group_names), label=source)


def _sensor_tables(c: _Checker, data: dict[str, Any], names: tuple[str, ...], d: int,
                   sensor_defaults: dict[int, dict[str, float]]) -> dict[int, tuple[str, dict[str, Any]]]:
    """The ``[sensor.X]`` tables: rates into ``sensor_defaults``; returns each sensor's own timing keys."""
    table = data.get("sensor", {})
    if not isinstance(table, dict):
        c.mistakes.append(c.fail("sensor", f"must be tables, one per sensor ([sensor.NAME] or [sensor.INDEX]), "
                                           f"got {str(table)[:60]}"))
        return {}
    out: dict[int, tuple[str, dict[str, Any]]] = {}
    for key, entry in table.items():
        where = f"sensor.{key}"
        i = c.attempt(lambda key=key, where=where: _index(c, key, names, d, where), None)
        entry = c.attempt(lambda entry=entry, where=where: c.keys(entry, SENSOR_KEYS, where), None)
        if i is None or entry is None:
            continue
        for k in RATE_KEYS:
            if k in entry:
                value = c.attempt(lambda entry=entry, k=k, where=where: c.prob(entry[k], f"{where}.{k}"), None)
                if value is not None:
                    sensor_defaults.setdefault(i, {})[k] = value
        out[i] = (where, c.timing(entry, f"{where}."))
    return out


def _timings(c: _Checker, d: int, names: tuple[str, ...], top: dict[str, Any],
             groups: dict[int, tuple[str, dict[str, Any]]], own: dict[int, tuple[str, dict[str, Any]]]
             ) -> tuple[tuple[int, SensorTiming], ...]:
    """Each sensor's timing: its own keys over its group's over the file's; the combination checked."""
    if not (top or any(k for _, k in groups.values()) or any(k for _, k in own.values())):
        return ()
    out = []
    for i in range(d):
        where, merged = "top level", dict(top)
        for table in (groups, own):
            if i in table and table[i][1]:
                where = table[i][0]
                merged.update(table[i][1])
        if not merged:
            continue
        try:
            out.append((i, SensorTiming(**merged)))
        except ValueError as err:
            who = "" if where.startswith("sensor.") else f"sensor {names[i] if names else i}: "
            c.mistakes.append(c.fail(where, f"{who}{err}"))
    return tuple(out)


__all__ = ["MAX_SENSORS", "SUFFIX", "UNGROUPED", "ConditionFile", "build_params", "is_condition_file",
           "read_condition_file"]
