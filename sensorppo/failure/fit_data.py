"""Former home of :mod:`sensorppo.failure.fit.data`: its public names, re-exported for code that
imports them from here."""

from sensorppo.failure.fit.data import (
    END,
    EPISODE,
    KNOWN,
    MAX_CELLS,
    MAX_EPISODE_CELLS,
    MAX_ROWS,
    MAX_SENSORS,
    START,
    TIME_NAMES,
    GroupStats,
    Runs,
    SensorLog,
    blackout_starts,
    chain_stats,
    group_stats,
    outage_starts,
    parse_group_spec,
    read_log,
    time_note,
)

__all__ = ["END", "EPISODE", "KNOWN", "MAX_CELLS", "MAX_EPISODE_CELLS", "MAX_ROWS", "MAX_SENSORS", "START",
           "TIME_NAMES", "GroupStats", "Runs", "SensorLog", "blackout_starts", "chain_stats", "group_stats",
           "outage_starts", "parse_group_spec", "read_log", "time_note"]
