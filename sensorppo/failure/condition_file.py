"""Failure conditions from a TOML file: named sensors, explicit groups, rates per sensor and per group,
and the fault mode per group (docs/failure-model.md, "Conditions from a file").

A condition whose preset part ends in ``.toml`` (``robot.toml``, ``conds/robot.toml+hidden``) is a file.
:func:`read_condition_file` reads and checks it; the result, a :class:`ConditionFile`, carries the file's
content (not only its path), so a run records what it trained under and is evaluated later without the
file. :meth:`ConditionFile.params` builds the :class:`~sensorppo.failure.model.FailureParams`.

Every error names the file, the key and what is allowed.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sensorppo.failure.faults import DRIFT_KINDS, FAULT_KINDS, FaultSpec
from sensorppo.failure.model import FailureParams

SUFFIX = ".toml"
TOP_KEYS = ("name", "description", "sensors", "hidden", "p_fail", "p_recover", "p_group_fail", "p_group_recover",
            "fault", "fault_scale", "drift_kind", "drift_reset", "groups", "sensor")
GROUP_KEYS = ("name", "sensors", "p_group_fail", "p_group_recover", "p_fail", "p_recover", "fault", "fault_scale",
              "drift_kind", "drift_reset")
SENSOR_KEYS = ("p_fail", "p_recover")
FAULT_KEYS = ("fault", "fault_scale", "drift_kind", "drift_reset")
UNGROUPED = "ungrouped"
"""The name of the implicit group of the sensors no ``[[groups]]`` entry holds; it never fails."""


def is_condition_file(preset: str) -> bool:
    """Whether a condition's preset part names a file (it ends in ``.toml``)."""
    return isinstance(preset, str) and preset.lower().endswith(SUFFIX)


class _Checker:
    """Error messages that name the file and the key."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, key: str, message: str) -> ValueError:
        return ValueError(f"failure condition {self.source}: {key}: {message}")

    def keys(self, table: Any, allowed: tuple[str, ...], where: str) -> dict[str, Any]:
        if not isinstance(table, dict):
            raise self.fail(where, f"must be a table, got {table!r}")
        unknown = sorted(set(table) - set(allowed))
        if unknown:
            raise self.fail(where or "top level", f"unknown key(s) {unknown}; allowed: {', '.join(allowed)}")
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


def _sensor_names(c: _Checker, value: Any) -> tuple[tuple[str, ...], int]:
    """(names, count) from ``sensors``: a list of distinct names, or a count of unnamed sensors."""
    if isinstance(value, int) and not isinstance(value, bool):
        if value < 1:
            raise c.fail("sensors", f"must be >= 1 (the number of sensors), got {value}")
        return (), value
    if not isinstance(value, list) or not value or not all(isinstance(n, str) and n for n in value):
        raise c.fail("sensors", "must be a list of sensor names in observation order, or the number of sensors, "
                     f"got {value!r}")
    dup = sorted({n for n in value if value.count(n) > 1})
    if dup:
        raise c.fail("sensors", f"names must be distinct; repeated: {dup}")
    bad = [n for n in value if n.isdigit()]
    if bad:
        raise c.fail("sensors", f"a name may not be a number (numbers are indices), got {bad}")
    return tuple(value), len(value)


def _index(c: _Checker, item: Any, names: tuple[str, ...], d: int, key: str) -> int:
    """A sensor given by name or by index (an int, or a digit string in a table key)."""
    if isinstance(item, str) and item.isdigit():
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
    """Read and check a condition file; a missing file or bad TOML is an error naming it."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"failure condition file {path} does not exist (a condition ending in {SUFFIX} "
                                "is a file; docs/failure-model.md shows the format)")
    try:
        data = tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"failure condition {path}: not valid TOML: {err}") from None
    out = ConditionFile(str(path), json.dumps(data, sort_keys=True, default=str))
    out.params()
    return out


def build_params(data: dict[str, Any], source: str) -> FailureParams:
    """Check the tables of a condition file and build its :class:`FailureParams`."""
    c = _Checker(source)
    c.keys(data, TOP_KEYS, "")
    if "sensors" not in data:
        raise c.fail("sensors", "missing: give the sensor names in observation order, or their number")
    names, d = _sensor_names(c, data["sensors"])
    shared = {k: c.prob(data[k], k) for k in ("p_fail", "p_recover", "p_group_fail", "p_group_recover")
              if k in data}
    p_fail, p_recover = shared.get("p_fail", 0.0), shared.get("p_recover", 1.0)
    p_group_fail, p_group_recover = shared.get("p_group_fail", 0.0), shared.get("p_group_recover", 1.0)
    fault = c.fault(data, "", FaultSpec())
    groups_table = data.get("groups", [])
    if not isinstance(groups_table, list):
        raise c.fail("groups", "must be an array of tables, [[groups]] entries")
    if not groups_table and ("p_group_fail" in shared or "p_group_recover" in shared):
        raise c.fail("p_group_fail", "group rates need groups: add [[groups]] entries (sensors = [...])")
    owner: dict[int, int] = {}
    index_lists: list[tuple[int, ...]] = []
    group_names: list[str] = []
    group_rates, group_faults, sensor_defaults = [], [], {}
    for j, g in enumerate(groups_table):
        where = f"groups[{j}]."
        c.keys(g, GROUP_KEYS, f"groups[{j}]")
        members = g.get("sensors")
        if not isinstance(members, list) or not members:
            raise c.fail(f"{where}sensors", "missing or empty: list the group's sensors (names or indices)")
        idx = [_index(c, m, names, d, f"{where}sensors") for m in members]
        for i in idx:
            if i in owner:
                raise c.fail(f"{where}sensors", f"sensor {names[i] if names else i} is already in groups"
                             f"[{owner[i]}]; every sensor is in at most one group")
            owner[i] = j
        index_lists.append(tuple(idx))
        name = g.get("name", f"group{j}")
        if not isinstance(name, str) or not name:
            raise c.fail(f"{where}name", f"must be a non-empty string, got {name!r}")
        group_names.append(name)
        if "p_group_fail" in g or "p_group_recover" in g:
            group_rates.append((j, c.prob(g.get("p_group_fail", p_group_fail), f"{where}p_group_fail"),
                                c.prob(g.get("p_group_recover", p_group_recover), f"{where}p_group_recover")))
        spec = c.fault(g, where, fault)
        if spec != fault:
            group_faults.append((j, spec))
        for k in SENSOR_KEYS:
            if k in g:
                for i in idx:
                    sensor_defaults.setdefault(i, {})[k] = c.prob(g[k], f"{where}{k}")
    if len(set(group_names)) != len(group_names):
        raise c.fail("groups", f"group names must be distinct, got {group_names}")
    rest = tuple(i for i in range(d) if i not in owner)
    if rest:  # sensors in no group have no group layer: one implicit group that never fails
        if UNGROUPED in group_names:
            raise c.fail("groups", f"{UNGROUPED!r} names the implicit group of the ungrouped sensors; rename it")
        group_rates.append((len(index_lists), 0.0, 1.0))
        index_lists.append(rest)
        group_names.append(UNGROUPED)
    sensor_table = c.keys(data.get("sensor", {}), tuple(data.get("sensor", {})), "sensor")
    for key, table in sensor_table.items():
        i = _index(c, key, names, d, f"sensor.{key}")
        c.keys(table, SENSOR_KEYS, f"sensor.{key}")
        for k in SENSOR_KEYS:
            if k in table:
                sensor_defaults.setdefault(i, {})[k] = c.prob(table[k], f"sensor.{key}.{k}")
    sensor_rates = [(i, v.get("p_fail", p_fail), v.get("p_recover", p_recover))
                    for i, v in sorted(sensor_defaults.items())]
    hidden = data.get("hidden", [])
    if not isinstance(hidden, list):
        raise c.fail("hidden", f"must be a list of sensors (names or indices), got {hidden!r}")
    hidden_idx = [_index(c, h, names, d, "hidden") for h in hidden]
    return FailureParams(p_fail, p_recover, p_group_fail, p_group_recover, groups=tuple(index_lists),
                         hidden=tuple(hidden_idx), fault=fault, sensor_rates=tuple(sensor_rates),
                         group_rates=tuple(group_rates), group_faults=tuple(group_faults), names=names,
                         group_names=tuple(group_names), label=source)


__all__ = ["SUFFIX", "UNGROUPED", "ConditionFile", "build_params", "is_condition_file", "read_condition_file"]
