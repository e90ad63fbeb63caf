"""The report's encoder comparison: per env and condition, the encoders ranked, and the leader's lead over
each other encoder with its interval, p-values and verdict (:mod:`sensorppo.analysis.claims_encoders`)."""

from __future__ import annotations

from collections.abc import Sequence

import pandas as pd

from sensorppo.analysis.claims import Claim
from sensorppo.analysis.names import FULL, encoder_label, env_order, is_paper_env
from sensorppo.analysis.report.claims import _cells, _detectable, _interval, _permutation, _stability, p_text
from sensorppo.analysis.report.render import Block
from sensorppo.analysis.report.retention import interval_text
from sensorppo.analysis.tables import setting

INTRO = ("Per env and condition (trained and evaluated under it), the encoders ranked by pooled median, with the "
         "share of resamples in which each ranks first (a bootstrap frequency, not the probability of being best). "
         "The leader is the encoder with the highest median on the points; each row below is its median minus "
         "another encoder's, in the one stratified bootstrap over seeds of every claim, with a two-sided p-value "
         "(choosing the leader only names the sign), the p-value adjusted in the report's family, the "
         "seed-permutation test and leave-one-seed-out. A decisive word needs {seeds} seeds in every cell and an "
         "adjusted p below α; otherwise the difference is shown and decides nothing, and an inconclusive "
         "difference is not evidence that two encoders are equal. On the paper's envs these cases are descriptive "
         "by default (the paper's claims carry the question there); on any other env they are in the family. "
         "`{key}/CONDITION/CASE` names them in an analysis plan.")


def _medians(summary: pd.DataFrame, env: str, cond: str) -> pd.DataFrame:
    """The encoders of one env under ``cond``, highest median first: median and IQM of run scores with their
    seed-level intervals (none for a one-seed cell), seeds and episodes."""
    rows = setting(summary, cond)
    rows = rows[rows["env"] == env].sort_values("median", ascending=False)
    return pd.DataFrame({
        "rank": range(1, len(rows) + 1), "encoder": rows["encoder"].map(encoder_label).to_list(),
        "median [CI] stratified": [interval_text(m, lo, hi, n) for m, lo, hi, n in
                                   zip(rows["median"], rows["median_strat_low"], rows["median_strat_high"],
                                       rows["n_seeds"], strict=True)],
        "IQM of run scores [CI]": [interval_text(m, lo, hi, n) for m, lo, hi, n in
                                   zip(rows["iqm_runs"], rows["iqm_runs_low"], rows["iqm_runs_high"],
                                       rows["n_seeds"], strict=True)],
        "seeds": rows["n_seeds"].to_list(), "episodes": rows["n_episodes"].to_list()})


def _cases(claim: Claim, env: str) -> pd.DataFrame:
    cases = [c for c in claim.cases if c.name.startswith(f"{env}: ")]
    rows = []
    for c in cases:
        e = c.effect
        rows.append({"leader − other": c.name[len(env) + 2:],  # the env label may hold ": " itself
                     "difference [95% CI, unadjusted]": _interval(e, e.low, e.high),
                     "raw p": p_text(e.p, e.resolution), "adjusted p": p_text(e.p_adjusted, e.resolution),
                     "verdict": e.verdict, "permutation p": _permutation(e), "leave one seed out": _stability(e),
                     "detectable (80% power)": _detectable(e), "seeds × episodes": _cells(e)})
    return pd.DataFrame(rows)


def ordered_envs(envs: Sequence[str]) -> list[str]:
    """Envs outside the paper's design first (the study's own), then the paper's in its order."""
    envs = env_order(envs)
    return [e for e in envs if not is_paper_env(e)] + [e for e in envs if is_paper_env(e)]


def encoder_blocks(claims: Sequence[Claim], summary: pd.DataFrame, decisive_seeds: int, key: str) -> list[Block]:
    """The encoder comparison section: per env (the study's own first) and condition, the ranking and the
    leader's differences; one line for an env x condition with one encoder."""
    out = [Block("h2", "Encoder comparison")]
    if summary.empty:
        return [*out, Block("p", "No evaluation to compare.")]
    out.append(Block("p", INTRO.format(seeds=decisive_seeds, key=key)))
    by_cond = {cl.condition: cl for cl in claims}
    matched = summary[summary["train_failure"] == summary["eval_failure"]]
    for env in ordered_envs(matched["env"].unique()):
        conds = [c for c in by_cond if ((matched["env"] == env) & (matched["eval_failure"] == c)).any()]
        conds += [c for c in matched.loc[matched["env"] == env, "eval_failure"].unique() if c not in conds]
        for cond in conds:
            where = "full observability" if cond == FULL else f"partial observability ({cond})"
            out.append(Block("h3", f"{env}, {where}"))
            medians = _medians(summary, env, cond)
            claim = by_cond.get(cond)
            table = _cases(claim, env) if claim is not None else pd.DataFrame()
            if len(medians) < 2 or table.empty:
                out.append(Block("p", f"One encoder only ({', '.join(medians['encoder'])}): nothing to compare."))
                out.append(Block("table", medians))
                continue
            ranks = next(c.ranks for c in claim.cases if c.name.startswith(f"{env}: "))
            out += [Block("p", f"Ranking: {ranks}."), Block("table", medians), Block("table", table)]
    return out


__all__ = ["encoder_blocks", "ordered_envs"]
