"""The report's claims section, its claims table (CSV and JSON), and the ``Scale:`` line that opens it.

Every verdict printed here comes from :mod:`sensorppo.analysis.claims` in the one vocabulary of
:mod:`sensorppo.analysis.verdicts`. Sections are ``(kind, content)`` pairs that the report turns into its
blocks (kind h3/p/table, as :mod:`sensorppo.analysis.report` renders them).
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from sensorppo.analysis.claims import Claim
from sensorppo.analysis.effects import DETECTABLE_METHOD, Effect
from sensorppo.analysis.names import PAPER_ENCODERS, PAPER_TASKS, is_paper_env
from sensorppo.analysis.verdicts import (
    ABOVE,
    CONTRADICTED,
    DECISIVE_SEEDS,
    DESCRIPTIVE,
    INCONCLUSIVE,
    NOT_TESTABLE,
    SUPPORTED,
)
from sensorppo.util import counted

# The paper's design (Section 5): 1M steps per agent, 8 seeds, 4 MuJoCo envs.
PAPER_STEPS, PAPER_SEEDS, PAPER_ENVS = 1_000_000, 8, 4
PAPER_ENCODER_COUNT = len(PAPER_ENCODERS)

INTRO = (
    "Each claim is checked through its own effect (a difference or ratio of cell statistics, or a per-seed "
    "paired contrast summarised over seeds), computed in each resample of one stratified bootstrap over seeds "
    "(seeds are the unit of replication; each cell's seeds drawn with replacement). Each case has a raw "
    "two-sided p-value from that bootstrap (BCa's for the tail cases, whose percentile intervals under-cover) "
    "and a p-value adjusted across the report's family of cases (the correction is named below). Verdicts: "
    "supported = adjusted p < α with the effect on the claimed side of the null (0 for a difference, 1 for "
    "a ratio), and at least {seeds} seeds in every cell; contradicted = the same on the other side; "
    "inconclusive = otherwise (the estimate and its lean are shown, and why it decides nothing); not testable "
    "= the data cannot say (which runs would is said); descriptive = outside the family, shown, not judged. "
    "The interval shown is the unadjusted 95% one. Beside each case: the exact seed-permutation test (all "
    "splits when few enough, Monte Carlo with its standard error otherwise), leave-one-seed-out stability of "
    "each decisive verdict, the detectable effect (" + DETECTABLE_METHOD + "), and the pooled-episode interval "
    "(episodes treated as independent, the paper's statistic: never judged). See docs/statistics.md."
)


# ------------------------------------------------------------------------------------------ scale


def _percent(share: float) -> str:
    pct = 100.0 * share
    return f"{pct:.0f}%" if pct >= 10 else f"{pct:.2g}%"


def _span(values: Sequence[float], fmt) -> str:
    low, high = min(values), max(values)
    return fmt(low) if low == high else f"{fmt(low)}–{fmt(high)}"


def scale_line(total_steps: Sequence[int], seeds_per_agent: Sequence[int], envs: Collection[str],
               encoders: Collection[str] | None = None, custom: Sequence[str] = ()) -> str:
    """"Scale: ...": the runs on the paper's envs against the paper's design (training length, seeds per
    agent, envs, encoders), then "Custom envs: ..." for the rest.

    ``total_steps``: each run's configured steps per seed; ``seeds_per_agent``: the seeds of each env x
    encoder x training condition; ``envs`` and ``encoders`` (None: not counted): those of the paper's envs
    only; ``custom``: one description per other env, which the paper's design says nothing about."""
    tail = f" Custom envs: {'; '.join(custom)}." if custom else ""
    if not total_steps or not seeds_per_agent:
        head = ("Scale: no evaluated run on the paper's envs (" + ", ".join(PAPER_TASKS) + "), so none to compare "
                f"with its {PAPER_STEPS:,} steps, {PAPER_SEEDS} seeds, {PAPER_ENVS} envs and "
                f"{PAPER_ENCODER_COUNT} encoders.")
        return head + tail
    length = _span([s / PAPER_STEPS for s in total_steps], _percent)
    steps = _span(list(total_steps), lambda s: f"{s:,}")
    seeds = _span(list(seeds_per_agent), lambda n: f"{n:d}")
    encs = "" if encoders is None else (f", {len(set(encoders) & set(PAPER_ENCODERS))} of its "
                                        f"{PAPER_ENCODER_COUNT} encoders")
    return (f"Scale: {length} of the paper's training length ({steps} of {PAPER_STEPS:,} steps), {seeds} of its "
            f"{PAPER_SEEDS} seeds, {len(set(envs))} of its {PAPER_ENVS} envs{encs} — verdicts describe these runs."
            + tail)


def _custom_env(env: str, steps: Sequence[int], seeds: Sequence[int], encoders: Collection[str]) -> str:
    """"Arm-v0 (2 encoders, 3 seeds, 20,000 steps)": what was run on an env outside the paper's design."""
    parts = [counted(len(set(encoders)), "encoder")]
    if seeds:
        parts.append(f"{_span(list(seeds), lambda n: f'{n:d}')} seed{'' if max(seeds) == 1 else 's'}")
    if steps:
        parts.append(f"{_span(list(steps), lambda s: f'{s:,}')} steps")
    return f"{env} ({', '.join(parts)})"


def scale_of(records: Sequence[Any], eval_df: pd.DataFrame) -> str:
    """The Scale line of a report: from the evaluated runs (their config's total_steps, the seeds of each
    agent in ``eval_df``, its envs and encoders); from every run's config when nothing is evaluated. Only
    the paper's envs are compared with its design; any other env is listed after "Custom envs:"."""
    evaluated = [r for r in records if r.eval is not None] or list(records)
    by_env: dict[str, dict[str, Any]] = {}
    for r in evaluated:
        if r.env:
            d = by_env.setdefault(r.env, {"steps": [], "seeds": [], "encoders": set()})
            d["steps"] += [int(r.total_steps)] if r.total_steps else []
            d["encoders"].add(r.encoder)
            if eval_df.empty and r.seeds:
                d["seeds"].append(len(r.seeds))
    if not eval_df.empty:
        matched = eval_df[eval_df["train_failure"] == eval_df["eval_failure"]]
        for (env, _, _), g in (matched if not matched.empty else eval_df).groupby(["env", "encoder", "train_failure"]):
            by_env.setdefault(env, {"steps": [], "seeds": [], "encoders": set()})["seeds"].append(
                len(g[["run", "seed"]].drop_duplicates()))
    paper = {e: d for e, d in by_env.items() if is_paper_env(e)}
    custom = [_custom_env(e, d["steps"], d["seeds"], d["encoders"]) for e, d in sorted(by_env.items())
              if not is_paper_env(e)]
    return scale_line([s for d in paper.values() for s in d["steps"]], [n for d in paper.values() for n in d["seeds"]],
                      set(paper), {e for d in paper.values() for e in d["encoders"]}, custom)


# ------------------------------------------------------------------------------------------ claims


def _interval(e: Effect, low: float, high: float) -> str:
    """The estimate with its interval; a cell of one seed gives no interval (it would have zero width)."""
    if not math.isfinite(e.estimate):
        return "undefined"
    if e.cells and e.min_seeds < 2:
        return f"{e.estimate:.{e.digits}f} (one seed in {', '.join(e.thin_cells)}: no interval)"
    if not (math.isfinite(low) and math.isfinite(high)):
        return f"{e.estimate:.{e.digits}f} [undefined]"
    return f"{e.estimate:.{e.digits}f} [{low:.{e.digits}f}, {high:.{e.digits}f}]"


def _detectable(e: Effect) -> str:
    if math.isinf(e.detectable):
        return "none (one seed)"
    return "undefined" if math.isnan(e.detectable) else f"±{e.detectable:.{e.digits}f}"


def _cells(e: Effect) -> str:
    """"MLP 4×100; GRU 4×100": seeds × episodes per seed of each cell (total episodes when uneven)."""
    return "; ".join(f"{label} {n}×{m // n}" if n and m % n == 0
                     else f"{label} {counted(n, 'seed')}, {counted(m, 'episode')}" for label, n, m in e.cells)


def p_text(p: float, resolution: float = float("nan")) -> str:
    """A p-value as printed: three significant digits; zero (no resample reached the null) as "< 1/B"
    with B the number of resamples when known."""
    if not math.isfinite(p):
        return ""
    if p == 0:
        return f"< {resolution:.2g}" if math.isfinite(resolution) else "0"
    return f"{p:.3g}"


def _interval_label(e: Effect) -> str:
    return "BCa 95%" if e.interval == "BCa" else "percentile 95%"


def reading(e: Effect) -> str:
    """One sentence on an effect's verdict, naming the effect, its interval, its p-values and, when it
    decides nothing, why."""
    side = f"{'above' if e.claimed == ABOVE else 'below'} {e.null:g}"
    head = f"{e.what} = {_interval(e, e.low, e.high)} ({_interval_label(e)}, unadjusted)"
    ps = f"raw p {p_text(e.p, e.resolution)}" + (f", adjusted p {p_text(e.p_adjusted, e.resolution)}"
                                                 if math.isfinite(e.p_adjusted) else "")
    v = e.verdict
    if v == SUPPORTED:
        return f"Supported: {head}; {ps} < α = {e.alpha:g}, on the claimed side ({side})."
    if v == CONTRADICTED:
        return f"Contradicted: {head}; {ps} < α = {e.alpha:g}, on the other side of {e.null:g} (claimed: {side})."
    if v == NOT_TESTABLE:
        thin = e.thin_cells
        return (f"Not testable: {', '.join(thin)} {'has' if len(thin) == 1 else 'have'} one seed; a second seed "
                "in each would make it testable." if thin else
                f"Not testable: {e.what} is undefined (a median not positive).")
    toward = (e.estimate > e.null) == (e.claimed == ABOVE)
    lean_ = f"leans {'toward' if toward else 'against'} the claim"
    if v == DESCRIPTIVE:
        return f"Descriptive (outside the family: not judged), {lean_}: {head}; {ps}."
    if e.min_seeds < e.decisive_seeds:
        fewest = ", ".join(f"{label} {n}" for label, n, _ in e.cells if n < e.decisive_seeds)
        why = (f"fewer than {e.decisive_seeds} seeds in {fewest}: an interval over so few seeds covers less than "
               "its nominal 95%, so the effect is shown and decides nothing")
    elif math.isfinite(e.p_adjusted) and e.p < e.alpha <= e.p_adjusted:
        why = (f"the raw p is below α = {e.alpha:g}, the adjusted one is not: the effect does not survive the "
               "family's correction")
    elif abs(e.estimate - e.null) < e.detectable:
        why = (f"the estimate is within what these runs can detect ({_detectable(e)} at 80% power): they cannot "
               f"tell it from {e.null:g}; more seeds might")
    else:
        why = f"the estimate exceeds the detectable effect ({_detectable(e)}) but the resamples reach the null"
    return f"Inconclusive, {lean_}: {head}; {ps}; {why}."


def _permutation(e: Effect) -> str:
    return e.permutation.format() if e.permutation is not None else ""


def _stability(e: Effect) -> str:
    return e.stability.format() if e.stability is not None else ""


def evidence(claim: Claim) -> pd.DataFrame:
    """One row per case: effect and interval, raw and adjusted p, verdict, permutation test,
    leave-one-seed-out, detectable effect, pooled-episode interval, ranks, seeds × episodes per seed."""
    return pd.DataFrame([{
        "case": c.name, "effect [95% CI, unadjusted]": _interval(c.effect, c.effect.low, c.effect.high)
        + (" (BCa)" if c.effect.interval == "BCa" else ""),
        "raw p": p_text(c.effect.p, c.effect.resolution),
        "adjusted p": p_text(c.effect.p_adjusted, c.effect.resolution), "verdict": c.effect.verdict,
        "permutation p": _permutation(c.effect), "leave one seed out": _stability(c.effect),
        "detectable (80% power)": _detectable(c.effect),
        "pooled episodes [95% CI], episodes as independent": _interval(c.effect, c.effect.pooled_low,
                                                                       c.effect.pooled_high)
        + (f" ({c.effect.pooled_verdict})" if math.isfinite(c.effect.pooled_low) else ""),
        "ranks (first in % of resamples)": c.ranks, "seeds × episodes": _cells(c.effect)} for c in claim.cases])


def claims_table(claims: Sequence[Claim]) -> pd.DataFrame:
    """The claims as data: one row per case (one row for a claim without cases), with the claim's and
    the case's verdicts, the effect, its intervals, raw and adjusted p, role in the family, the
    permutation test, leave-one-seed-out stability, the detectable effect and the cells."""
    rows = []
    for cl in claims:
        base = {"claim": cl.title, "key": cl.key, "condition": cl.condition, "claim_verdict": cl.verdict,
                "lean": cl.lean if cl.verdict in (INCONCLUSIVE, DESCRIPTIVE) else "",
                "needs": cl.missing if cl.verdict == NOT_TESTABLE else ""}
        if not cl.cases:
            rows.append(base)
        for c in cl.cases:
            e = c.effect
            perm = e.permutation
            rows.append({**base, "case": c.name, "verdict": e.verdict, "raw_verdict": e.raw_verdict, "role": e.role,
                         "effect": e.what, "estimate": e.estimate, "low": e.low, "high": e.high,
                         "interval": e.interval, "percentile_low": e.percentile_low,
                         "percentile_high": e.percentile_high, "null": e.null, "claimed": e.claimed, "p": e.p,
                         "p_adjusted": e.p_adjusted, "alpha": e.alpha, "min_seeds": e.min_seeds,
                         "permutation_p": perm.p if perm else float("nan"),
                         "permutation_exact": perm.exact if perm else "", "permutation_n": perm.n if perm else "",
                         "permutation_se": perm.se if perm else float("nan"),
                         "stability": _stability(e), "survives_leave_one_out": (e.stability.survives
                                                                                 if e.stability else ""),
                         "detectable": e.detectable, "pooled_low": e.pooled_low, "pooled_high": e.pooled_high,
                         "pooled_verdict": e.pooled_verdict, "cells": _cells(e), "ranks": c.ranks})
    return pd.DataFrame(rows)


def summary_view(claims: Sequence[Claim]) -> pd.DataFrame:
    """The claims at a glance: one row per case."""
    rows = []
    for cl in claims:
        for i, c in enumerate(cl.cases or [None]):
            row = {"claim": cl.title if i == 0 else "", "verdict": cl.headline if i == 0 else ""}
            if c is None:
                row.update({"case": "", "effect [95% CI]": f"needs {cl.needs}", "raw p": "", "adjusted p": "",
                            "leave one seed out": "", "detectable": ""})
            else:
                e = c.effect
                row.update({"case": f"{c.name}: {e.verdict}", "effect [95% CI]": f"{e.what} = "
                            + _interval(e, e.low, e.high) + (" (BCa)" if e.interval == "BCa" else ""),
                            "raw p": p_text(e.p, e.resolution), "adjusted p": p_text(e.p_adjusted, e.resolution),
                            "leave one seed out": e.stability.short() if e.stability else "",
                            "detectable": _detectable(e)})
            rows.append(row)
    return pd.DataFrame(rows)


def claim_sections(claims: Sequence[Claim], correction: str = "",
                   decisive_seeds: int = DECISIVE_SEEDS) -> list[tuple[str, Any]]:
    """The claims section: the rules and the correction, the summary table, then each claim with its
    evidence. Only claims with a testable case are shown; the rest are named in one line (what each
    needs is in tables/claims.csv)."""
    shown = [cl for cl in claims if cl.tested]
    untestable = [cl.title for cl in claims if not cl.tested]
    out: list[tuple[str, Any]] = []
    if not shown:
        out.append(("p", "No claim has a testable case on these runs."))
    else:
        out.append(("p", INTRO.format(seeds=decisive_seeds)))
        if correction:
            out.append(("p", f"Correction: {correction}."))
        out.append(("table", summary_view(shown)))
    if untestable:
        out.append(("p", f"Not testable here: {'; '.join(untestable)} (tables/claims.csv names the runs each "
                         "needs)."))
    for cl in shown:
        out.append(("h3", f"{cl.title}: {cl.headline}"))
        if cl.quote:
            out.append(("p", f"Paper: \u201c{cl.quote}\u201d"))
        out.append(("p", f"Checked: {cl.definition}"))
        if not cl.cases:
            out.append(("p", f"Not testable: needs {cl.needs}."))
        elif len(cl.cases) == 1:
            out.append(("p", reading(cl.cases[0].effect)))
        else:
            out.append(("p", cl.count))
        if cl.detail:
            out.append(("p", cl.detail))
        if cl.cases:
            out.append(("table", evidence(cl)))
    return out


def verdict_lines(out_dir: Path | str) -> list[str]:
    """What ``sensorppo report`` prints: the report's Scale line and one "verdict: claim" line per claim,
    read back from report.md and tables/claims.csv under ``out_dir``."""
    out = Path(out_dir)
    lines = [ln for ln in (out / "report.md").read_text().splitlines() if ln.startswith("Scale:")][:1]
    table = pd.read_csv(out / "tables" / "claims.csv", keep_default_na=False)
    for (title, verdict, leaning), _ in table.groupby(["claim", "claim_verdict", "lean"], sort=False):
        lines.append(f"  {verdict}{f' ({leaning})' if leaning else ''}: {title}")
    return lines
