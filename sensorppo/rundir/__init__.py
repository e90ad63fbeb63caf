"""The run directory: the unit users copy, share and resume.

One package owns it: its layout and marker (:mod:`~sensorppo.rundir.layout`), the one-writer lock
(:mod:`~sensorppo.rundir.lock`) and its record files, written atomically and read with errors naming
file and key (:mod:`~sensorppo.rundir.records`). Checkpoints are read by :mod:`sensorppo.checkpoint`
(``torch.load(weights_only=True)``: loading a file never runs code from it). docs/security.md.
"""

import importlib

from sensorppo.rundir.layout import (
    BOUND,
    CHECKPOINTS,
    CONFIG,
    EPISODES,
    EVAL,
    EVAL_AT,
    JOB,
    JOB_LOG,
    LAST,
    LEGACY_LOCK,
    LOCK,
    MARKER,
    METRICS,
    MODEL,
    PREVIOUS,
    SNAPSHOTS,
    STATUS,
    TB,
    TRACES,
    Contents,
    RunDirError,
    create,
    describe,
    eval_name,
    inspect,
    is_run_dir,
    links_in,
    mark,
    refuse_links,
    remove_outputs,
    run_owning,
    snapshot_name,
    started,
)
from sensorppo.rundir.lock import RunDirBusy, holder, is_locked, locked, writing
from sensorppo.rundir.records import (
    STATES,
    publish,
    read_json_object,
    read_status,
    read_table,
    write_json,
)

__all__ = [
    "BOUND", "CHECKPOINTS", "CONFIG", "EPISODES", "EVAL", "EVAL_AT", "JOB", "JOB_LOG", "LAST", "LEGACY_LOCK",
    "LOCK", "MARKER", "METRICS", "MODEL", "PREVIOUS", "SNAPSHOTS", "STATES", "STATUS", "TB", "TRACES", "Contents",
    "RunDirBusy", "RunDirError", "create", "describe", "eval_name", "holder", "inspect", "is_locked", "is_run_dir",
    "links_in", "locked", "mark", "publish", "read_json_object", "read_status", "read_table",
    "refuse_links", "remove_outputs", "run_owning", "snapshot_name", "started", "write_json", "writing",
]


def __getattr__(name: str):
    # ``sensorppo.rundir.read_config`` predates the floor plan; the config lives above the run directory,
    # so it is looked up on first use (docs/architecture.md) instead of imported by this package.
    if name == "read_config":
        return importlib.import_module("sensorppo.config").read_config
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
