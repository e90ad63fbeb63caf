"""``sensorppo failure --fit LOG.csv --groups SPEC --out PATH.toml [--json] [--plot FILE]``: the command
around :mod:`sensorppo.failure.fit` (docs/failure-model.md, "Fitting the failure process to logs")."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from sensorppo.failure.condition_file import SUFFIX, read_condition_file
from sensorppo.failure.fit import fit_log, prepare
from sensorppo.failure.fit_data import parse_group_spec, read_log
from sensorppo.failure.fit_report import condition_text, estimates, goodness, summary_json, summary_text


@dataclass(frozen=True)
class FitArgs:
    """Fit the two-layer failure process to sensor logs (maximum likelihood, bootstrap intervals) and write
    it as a condition file that trains as --failure PATH.toml."""

    fit: str
    """The log: a CSV with one row per time step, one 0/1 column per sensor (1 = observed; the header names
    the sensors) and an optional 'episode' column (the chains restart where it changes)."""
    groups: str
    """The sensor groups, by name or column index, groups separated by ';', each optionally named:
    "imu=ax,ay,az;bus=v1,v2". Sensors in no group fail on their own (no group layer)."""
    out: str | None = None
    """Write the fitted model as a condition file (.toml); an existing file is kept unless --force."""
    json: bool = False
    """Print the estimates as JSON: per parameter {"estimate", "low", "high"} (per sensor or group with
    --per-sensor), plus the likelihood comparison and the goodness of fit."""
    plot: str | None = None
    """Write the goodness-of-fit figure (PNG, PDF, SVG by its suffix): availability per sensor, outage
    lengths and pairwise co-failure, the log against the two-layer and the one-layer fit."""
    per_sensor: bool = False
    """Fit one (p_fail, p_recover) per sensor and one (p_group_fail, p_group_recover) per group (default:
    shared by all sensors and by all groups)."""
    bootstrap: int = 200
    """Bootstrap resamples of the episodes for the intervals."""
    level: float = 0.95
    """Confidence level of the intervals."""
    seed: int = 0
    """Seed of the bootstrap and of the simulated masks the outage lengths are compared with."""
    blocks: int | None = None
    """Cut a log without an 'episode' column into this many consecutive pieces, treated as episodes (the
    intervals need several)."""
    force: bool = False
    """Overwrite --out if it exists."""


def _header(a: FitArgs, fit) -> str:
    p = fit.problem
    c = fit.comparison()
    lines = [f"Fitted by: sensorppo failure --fit {a.fit} --groups \"{a.groups}\"" + (" --per-sensor" if a.per_sensor
                                                                                     else ""),
             f"{p.n_episodes} episodes, {p.n_steps} steps; log-likelihood {c['loglik_two_layer']:.3f} (one-layer, "
             f"independent sensors: {c['loglik_one_layer']:.3f})",
             f"{round(100 * fit.level)}% intervals, percentile bootstrap over episodes ({fit.n_boot} resamples):"]
    for name, value in estimates(fit).items():
        items = value.items() if fit.per_sensor else [("", value)]
        for label, e in items:
            lines.append(f"  {name}{'[' + label + ']' if label else ''} = {e['estimate']:.6g} "
                         f"[{e['low']:.6g}, {e['high']:.6g}]")
    return "\n".join(lines)


def main_fit(a: FitArgs) -> int:
    """Fit, then write the file and the figure and print the summary (JSON with --json)."""
    if a.out is not None:
        if not a.out.lower().endswith(SUFFIX):
            raise ValueError(f"--out must end in {SUFFIX} (a condition file), got {a.out}")
        if Path(a.out).exists() and not a.force:
            raise ValueError(f"{a.out} exists; give --force to overwrite it")
    log = read_log(a.fit, a.blocks)
    groups, names = parse_group_spec(a.groups, log.names)
    fit = fit_log(prepare(log, groups, names), per_sensor=a.per_sensor, n_boot=a.bootstrap, level=a.level,
                  seed=a.seed)
    gof = goodness(fit, seed=a.seed)
    written: dict[str, str] = {}
    if a.out is not None:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(condition_text(fit, header=_header(a, fit)))
        read_condition_file(a.out)  # what was written trains as --failure PATH.toml
        written["out"] = str(Path(a.out).resolve())
    if a.plot is not None:
        from sensorppo.failure.fit_plot import plot_fit

        title = (f"{a.fit}: {fit.problem.n_episodes} episodes, {fit.problem.n_steps} steps; "
                 f"rates {'per sensor and group' if a.per_sensor else 'shared'}")
        written["figure"] = str(plot_fit(gof, log.names, groups, a.plot, title=title).resolve())
    if a.json:
        print(json.dumps({**summary_json(fit, gof), **written}, indent=2))
    else:
        print(summary_text(fit, gof))
        for key, path in written.items():
            print(f"{'condition file' if key == 'out' else 'figure'}: {path}")
    return 0


__all__ = ["FitArgs", "main_fit"]
