"""The report's sections on paired evaluations of the same agents: mask input, and zeros or held values.

Each section renders one table of :func:`sensorppo.analysis.claims_paired.paired_table`: the pooled-median
retentions under the two conditions and their difference (shown), beside the judged effect, the median
over seeds of each seed's own difference, with its raw and adjusted p-value and verdict.
"""

from __future__ import annotations

import math

import pandas as pd

from sensorppo.analysis.claims_paired import KEY_HOLD, KEY_MASK
from sensorppo.analysis.report.claims import p_text
from sensorppo.analysis.report.render import Block

PAIRED_METHOD = ("judged: the median over seeds of each seed's retention under the condition minus under the "
                 "baseline (each over that seed's own median under none), bootstrap over seeds with the seeds' one "
                 "draw (paired), percentile 95% unadjusted, two-sided p from the same bootstrap, adjusted in the "
                 "report's family; shown beside: the difference of the pooled-median retentions (the same "
                 "bootstrap), and the paired sign-flip permutation test of the per-seed differences")

_TEXT = {
    KEY_MASK: ("Mask input: failures announced or unannounced",
               "The same agents evaluated under a condition with the mask bits shown and with the bits fed as all "
               "ones (unannounced: failed features zeroed, the policy told every sensor is healthy). Above 0, they "
               "do better when told nothing failed: the 0 bits themselves hurt them. Below 0, they do better with "
               "the 0 bits shown. For agents trained under none, which only ever saw bits of 1, that is not a "
               "learned use of the bits: an input never seen in training happens to move the policy somewhere "
               "better."),
    KEY_HOLD: ("Zeros or held values",
               "The same agents evaluated with failed features zeroed (in normalized units, a jump to the "
               "feature's running mean) and with failed features holding their last reading (mask bits shown in "
               "both). Above 0, holding keeps more return than zeroing. A held reading also keeps stale "
               "information, so this contrast compares zeros against information, not zeros against the mask "
               "bits."),
}


def _f(v: float, digits: int = 3, sign: bool = False) -> str:
    return "" if not math.isfinite(v) else (f"{v:+.{digits}f}" if sign else f"{v:.{digits}f}")


def paired_view(table: pd.DataFrame) -> pd.DataFrame:
    """The paired table as the report prints it."""
    view = table[["env", "encoder", "trained", "condition", "baseline"]].copy()
    view["retention (pooled medians)"] = [f"{_f(c)} vs {_f(b)}" for c, b in zip(table["retention_condition"],
                                                                                table["retention_baseline"],
                                                                                strict=True)]
    view["pooled difference [CI]"] = [f"{_f(e, sign=True)} [{_f(lo, sign=True)}, {_f(hi, sign=True)}]" for e, lo, hi
                                      in zip(table["pooled_difference"], table["pooled_low"], table["pooled_high"],
                                             strict=True)]
    view["per-seed median difference [95% CI, unadjusted]"] = [
        f"{_f(e, sign=True)} [{_f(lo, sign=True)}, {_f(hi, sign=True)}]"
        for e, lo, hi in zip(table["estimate"], table["low"], table["high"], strict=True)]
    view["raw p"] = [p_text(p, r) for p, r in zip(table["p"], table["resolution"], strict=True)]
    view["adjusted p"] = [p_text(p, r) for p, r in zip(table["p_adjusted"], table["resolution"], strict=True)]
    view["verdict"] = table["verdict"]
    view["permutation p"] = table["permutation_p"].map(p_text)
    view["detectable"] = table["detectable"].map(lambda v: f"±{v:.3f}" if math.isfinite(v) else "")
    view["seeds higher"] = [f"{k} of {n}" for k, n in zip(table["seeds_higher"], table["n_seeds"], strict=True)]
    view["leave one seed out"] = table["stability"]
    return view


def paired_blocks(key: str, table: pd.DataFrame) -> list[Block]:
    """A paired section (``key``: mask input or hold), or nothing when no agent was evaluated both ways."""
    if table.empty:
        return []
    title, text = _TEXT[key]
    return [Block("h2", title), Block("p", f"{text} Method: {PAIRED_METHOD}."), Block("table", paired_view(table))]
