"""What the retention table lacks, run by run, with the command that fills each gap.

Retention (partial / full) of an env x encoder needs a run trained under full observability (``none``)
and evaluated under ``none``, and for each partial condition either a run trained and evaluated under it
(``matched``) or the full-trained run evaluated under it (``full``). :func:`missing_evaluations` lists,
for the finished runs under a report's root, which run lacks which evaluation (or which env x encoder lacks
a run trained under none), each with the ``sensorppo`` command that produces it.
"""

from __future__ import annotations

import json
import shlex
from collections.abc import Sequence
from typing import Any

import pandas as pd

from sensorppo.analysis.names import FULL
from sensorppo.envs.custom import EnvSpec, needed_imports, record_fields

MISSING_COLUMNS = ("run", "env", "encoder", "trained under", "lacks", "command")
DEFAULT_PARTIAL = "paper"
"""The partial condition suggested for full-trained runs when no run says which one the study uses."""


def env_flags(config: dict[str, Any] | None, train: bool) -> str:
    """The flags that make a run's env again, exactly as its config.json records it: ``--env ID``
    (``MODULE:ENV_ID`` kept), ``--env-import`` per module and ``--env-kwargs`` as JSON for train; for
    evaluate, ``--env-import`` for every module the env needs (a record alone never imports one)."""
    cfg = config or {}
    env = cfg.get("env")
    if not isinstance(env, str):
        return ""
    spec = EnvSpec(env, tuple(cfg.get("env_imports") or ()), cfg.get("env_kwargs") or {})
    fields = record_fields(spec)
    if train:
        flags = ["--env", shlex.quote(env), *(f"--env-import {shlex.quote(m)}" for m in fields.get("env_imports", ()))]
        if "env_kwargs" in fields:
            flags.append("--env-kwargs " + shlex.quote(json.dumps(fields["env_kwargs"], sort_keys=True)))
        return " ".join(flags)
    return " ".join(f"--env-import {shlex.quote(m)}" for m in needed_imports(spec))


def _evaluate_command(rec: Any, conditions: Sequence[str]) -> str:
    flags = env_flags(rec.config, train=False)
    return (f"sensorppo evaluate {shlex.quote(str(rec.path))}" + (f" {flags}" if flags else "") + " --failure "
            + " ".join(map(shlex.quote, conditions)))


def _evaluated(rec: Any) -> set[str]:
    return set() if rec.eval is None else set(map(str, rec.eval["eval_failure"]))


def missing_evaluations(records: Sequence[Any]) -> pd.DataFrame:
    """One row per gap: a finished run lacking the evaluations retention needs (``lacks``: the conditions),
    or an env x encoder without a run trained under none; ``command`` produces what is missing."""
    done = [r for r in records if r.state == "done" and r.env and r.encoder and r.failure]
    groups: dict[tuple[str, str], list[Any]] = {}
    for rec in done:
        groups.setdefault((rec.env, rec.encoder), []).append(rec)
    rows = []
    for (env, encoder), recs in groups.items():
        full = [r for r in recs if r.failure == FULL]
        partial = list(dict.fromkeys(r.failure for r in recs if r.failure != FULL))
        for rec in recs:
            # A full-trained run is the denominator of every retention and the 'full' row of each partial
            # condition; a partial-trained run is the numerator of its own 'matched' row.
            need = [FULL, *(partial or [DEFAULT_PARTIAL])] if rec.failure == FULL else [rec.failure]
            lacks = [c for c in need if c not in _evaluated(rec)]
            if lacks:
                rows.append({"run": rec.name, "env": env, "encoder": encoder, "trained under": rec.failure,
                             "lacks": "evaluation under " + ", ".join(lacks),
                             "command": _evaluate_command(rec, lacks)})
        if not full:
            cfg = recs[0].config or {}
            preset = cfg.get("preset", "paper")
            base_encoder = cfg.get("encoder", encoder)
            evaluate = env_flags(cfg, train=False)
            rows.append({"run": "", "env": env, "encoder": encoder, "trained under": "",
                         "lacks": "a run trained under none",
                         "command": f"sensorppo train {env_flags(cfg, train=True) or '--env ' + shlex.quote(env)} "
                                    f"--encoder {shlex.quote(base_encoder)}"
                                    + (f" --preset {shlex.quote(preset)}" if preset != "paper" else "")
                                    + " --failure none, then sensorppo evaluate RUN_DIR"
                                    + (f" {evaluate}" if evaluate else "") + " --failure none "
                                    + " ".join(map(shlex.quote, partial))})
    return pd.DataFrame(rows, columns=MISSING_COLUMNS)


def summary_line(missing: pd.DataFrame) -> str:
    """One sentence before the table of gaps."""
    runs = sorted({r for r in missing["run"] if r})
    cells = int((missing["run"] == "").sum())
    parts = []
    if runs:
        parts.append(f"{len(runs)} finished run{'s' if len(runs) != 1 else ''} lack{'s' if len(runs) == 1 else ''} "
                     "the evaluations retention needs")
    if cells:
        parts.append(f"{cells} env x encoder{'s' if cells != 1 else ''} lack{'s' if cells == 1 else ''} a run "
                     "trained under none")
    return ("Retention needs, per env x encoder, a run trained and evaluated under none and, per partial "
            "condition, a run trained and evaluated under it or the none-trained run evaluated under it: "
            + "; ".join(parts) + ". Each row says which, and the command that produces it.")
