"""``sensorppo failure --fit LOG.csv [--groups SPEC] [--out PATH.toml] [--json] [--plot FILE]``: the command
around :mod:`sensorppo.failure.fit` (docs/failure-model.md, "Fitting the failure process to logs")."""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, TextIO

from sensorppo.failure.condition_file import SUFFIX, read_condition_file
from sensorppo.failure.fit.data import parse_group_spec, read_log, time_note
from sensorppo.failure.fit.driver import Fit, check_events, fit_log, prepare
from sensorppo.failure.fit.report import condition_text, estimates, goodness, summary_json, summary_text
from sensorppo.failure.fit.select import candidates, recommend


@dataclass(frozen=True)
class FitArgs:
    """Fit the failure process to sensor logs (maximum likelihood, bootstrap intervals): shared and
    per-sensor rates, with and without the group layer, compared by BIC; the recommended model (or the one
    --rates asks for) is written as a condition file that trains as --failure PATH.toml."""

    fit: str
    """The log: a CSV with one row per time step, one 0/1 column per sensor (1 = observed; the header names
    the sensors), an optional 'episode' column (the chains restart where it changes) and an optional time
    column ('t' or 'time', or --time-column; never a sensor)."""
    groups: str | None = None
    """The sensor groups, by name or column index, groups separated by ';', each optionally named:
    "imu=ax,ay,az;bus=v1,v2". Sensors in no group fail on their own (no group layer). Without --groups:
    the one-layer model (every sensor its own chain)."""
    out: str | None = None
    """Write the fitted model as a condition file (.toml); an existing file is kept unless --force."""
    json: bool = False
    """Print the estimates as JSON: per parameter {"estimate", "low", "high"} (per sensor or group with
    per-sensor rates), plus the model comparison, the likelihoods and the goodness of fit."""
    plot: str | None = None
    """Write the goodness-of-fit figure (PNG, PDF, SVG by its suffix): availability per sensor, outage
    lengths and pairwise co-failure, the log against the fitted model and the one-layer fit."""
    rates: Literal["auto", "shared", "per-sensor"] = "auto"
    """auto: fit the model BIC recommends (shared or per-sensor rates, with or without the groups); shared:
    one (p_fail, p_recover) for all sensors and one group pair for all groups; per-sensor: one pair per
    sensor and per group. The comparison is printed either way."""
    per_sensor: bool = False
    """The same as --rates per-sensor."""
    time_column: str | None = None
    """The log's time column, if it is not named 't' or 'time': never a sensor; its values must increase
    within an episode."""
    bootstrap: int = 200
    """Bootstrap resamples of the episodes for the intervals."""
    level: float = 0.95
    """Confidence level of the intervals."""
    seed: int = 0
    """Seed of the bootstrap and of the simulated masks the outage lengths are compared with (>= 0)."""
    blocks: int | None = None
    """Cut a log without an 'episode' column into this many consecutive pieces, treated as episodes (the
    intervals need several)."""
    force: bool = False
    """Overwrite --out if it exists."""
    quiet: bool = False
    """No progress on stderr (it is shown only on a terminal anyway)."""


MAX_BOOTSTRAP = 100_000
MAX_SEED = 2**63 - 1


def check_args(a: FitArgs) -> None:
    """Numbers in range, each error naming its flag."""
    if not 2 <= a.bootstrap <= MAX_BOOTSTRAP:
        raise ValueError(f"--bootstrap must be in 2..{MAX_BOOTSTRAP} (resamples), got {a.bootstrap}")
    if not 0.0 < a.level < 1.0:
        raise ValueError(f"--level must be in (0, 1), got {a.level}")
    if not 0 <= a.seed <= MAX_SEED:
        raise ValueError(f"--seed must be in 0..{MAX_SEED}, got {a.seed}")
    if a.blocks is not None and a.blocks < 1:
        raise ValueError(f"--blocks must be >= 1, got {a.blocks}")
    if a.per_sensor and a.rates == "shared":
        raise ValueError("--per-sensor and --rates shared contradict each other; give one")
    if a.out is not None:
        if not a.out.lower().endswith(SUFFIX):
            raise ValueError(f"--out must end in {SUFFIX} (a condition file), got {a.out}")
        if Path(a.out).exists() and not a.force:
            raise ValueError(f"{a.out} exists; give --force to overwrite it")


class Progress:
    """One updating line on stderr: the stage, resamples done and time left. Silent unless enabled."""

    def __init__(self, enabled: bool, stream: TextIO | None = None) -> None:
        self.enabled, self.stream = enabled, stream or sys.stderr
        self.t0 = time.monotonic()
        self.shown = False

    def stage(self, what: str) -> None:
        self._write(f"fitting {what}")

    def resample(self, done: int, total: int) -> None:
        if done == 1:
            self.t0 = time.monotonic()  # time left from the resamples alone
        left = (time.monotonic() - self.t0) / done * (total - done)
        self._write(f"bootstrap {done}/{total} resamples, about {left:.0f} s left")

    def _write(self, text: str) -> None:
        if self.enabled:
            self.stream.write(f"\rsensorppo failure --fit: {text:<60}")
            self.stream.flush()
            self.shown = True

    def close(self) -> None:
        if self.shown:
            self.stream.write("\n")
            self.stream.flush()


def _header(a: FitArgs, fit) -> str:
    p = fit.problem
    c = fit.comparison()
    flags = (f" --groups \"{a.groups}\"" if a.groups else "") + ("" if a.rates == "auto" else f" --rates {a.rates}")
    lines = [f"Fitted by: sensorppo failure --fit {a.fit}{flags}" + (" --per-sensor" if a.per_sensor else ""),
             f"{fit.name}; {p.n_episodes} episodes, {p.n_steps} steps; log-likelihood {c['loglik_two_layer']:.3f}"
             + (f" (one-layer, independent sensors: {c['loglik_one_layer']:.3f})" if p.groups else ""),
             f"recommended by BIC: {fit.recommendation}",
             f"{round(100 * fit.level)}% intervals, percentile bootstrap over episodes ({fit.n_boot} resamples):"]
    for name, value in estimates(fit).items():
        items = value.items() if fit.per_sensor else [("", value)]
        for label, e in items:
            lines.append(f"  {name}{'[' + label + ']' if label else ''} = {e['estimate']:.6g} "
                         f"[{e['low']:.6g}, {e['high']:.6g}]")
    return "\n".join(lines)


def run_fit(a: FitArgs, progress: Progress) -> Fit:
    """Read, compare the candidate models, and fit the chosen one with its intervals."""
    log = read_log(a.fit, a.blocks, a.time_column)
    groups, names = parse_group_spec(a.groups, log.names) if a.groups is not None else ((), ())
    one = prepare(log)
    check_events(one, per_sensor=False)  # too few events for any model: said once, plainly
    grouped = prepare(log, groups, names) if groups else None
    models = candidates(log, grouped, one, progress.stage)
    best, why = recommend(models)
    if a.rates == "auto" and not a.per_sensor:
        chosen = best
    else:
        per = a.per_sensor or a.rates == "per-sensor"
        chosen = next(m for m in models if m.per_sensor == per and m.two_layer == bool(groups))
    fit = fit_log(grouped if chosen.two_layer else one, chosen.per_sensor, n_boot=a.bootstrap, level=a.level,
                  seed=a.seed, estimate=chosen.estimate, progress=progress.resample)
    fit.models, fit.recommended, fit.recommendation = models, best.name, why
    if chosen.name != best.name:
        fit.notes.append(f"BIC recommends {best.name}; this fit is {chosen.name}, as asked")
    if (note := time_note(log)) is not None:
        fit.notes.append(note)
    return fit


def main_fit(a: FitArgs) -> int:
    """Fit, then write the file and the figure and print the summary (JSON with --json)."""
    check_args(a)
    progress = Progress(not a.quiet and sys.stderr.isatty())
    try:
        fit = run_fit(a, progress)
    finally:
        progress.close()
    log, groups = fit.problem.log, fit.problem.groups
    gof = goodness(fit, seed=a.seed)
    written: dict[str, str] = {}
    if a.out is not None:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(condition_text(fit, header=_header(a, fit)))
        read_condition_file(a.out)  # what was written trains as --failure PATH.toml
        written["out"] = str(Path(a.out).resolve())
    if a.plot is not None:
        from sensorppo.failure.fit.plot import plot_fit

        title = f"{a.fit}: {fit.problem.n_episodes} episodes, {fit.problem.n_steps} steps; {fit.name}"
        written["figure"] = str(plot_fit(gof, log.names, groups, a.plot, title=title).resolve())
    if a.json:
        print(json.dumps({**summary_json(fit, gof), **written}, indent=2))
    else:
        print(summary_text(fit, gof))
        for key, path in written.items():
            print(f"{'condition file' if key == 'out' else 'figure'}: {path}")
    return 0


__all__ = ["MAX_BOOTSTRAP", "MAX_SEED", "FitArgs", "Progress", "check_args", "main_fit", "run_fit"]
