"""The one verdict vocabulary of every claim, and the rules that give a verdict.

A claim is judged through its own effect (a difference, a ratio, X minus the best other;
:mod:`sensorppo.analysis.effects`), never from whether two intervals overlap. Each effect has a two-sided
p-value from the same stratified bootstrap that gives its interval, and the report adjusts the p-values
across its family of cases (:mod:`sensorppo.analysis.family`: Holm, or a declared primary effect at full
α with Holm over the rest). With the adjusted p-value ``p``:

- ``supported``: p < α, the estimate and the bootstrap mass lie on the side of the null the claim
  predicts, and every cell has at least :data:`DECISIVE_SEEDS` seeds;
- ``contradicted``: the same on the other side;
- ``inconclusive``: p ≥ α, or a cell has fewer than :data:`DECISIVE_SEEDS` seeds (the effect is shown;
  the report says why it decides nothing);
- ``not testable``: the data cannot say (a cell is missing, has one seed, or the effect is undefined).

A case outside the family (a descriptive one, e.g. the tail cases of a preregistration that declares
them so) gets no verdict: it reads :data:`DESCRIPTIVE`. A claim checked on several cases combines the
cases' verdicts by counting (:func:`combine`). docs/statistics.md states each claim's effect.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

SUPPORTED, CONTRADICTED, INCONCLUSIVE, NOT_TESTABLE = "supported", "contradicted", "inconclusive", "not testable"
VERDICTS = (SUPPORTED, CONTRADICTED, INCONCLUSIVE, NOT_TESTABLE)
DESCRIPTIVE = "descriptive"
"""What a case outside the report's family reads instead of a verdict: shown, never judged."""
ABOVE, BELOW = "above", "below"
ALPHA = 0.05
"""The family-wise level of a report (a preregistration may set another)."""
# A seed-level interval needs seeds to vary: one seed gives a zero-width interval that says nothing.
MIN_SEEDS = 2
# A decisive verdict needs at least this many seeds in every cell the effect uses. A coverage simulation
# built from the 8-seed Hopper study's own seeds gave 95% percentile intervals of medians and ratios a
# coverage of 0.82-0.85 at 3 seeds, 0.90-0.92 at 4 and 0.93-0.95 at 8 (docs/statistics.md): below 5 seeds
# an interval that excludes the null says too little; such effects are shown, judged inconclusive.
DECISIVE_SEEDS = 5


def judge(low: float, high: float, null: float, claimed: str, min_seeds: int = DECISIVE_SEEDS,
          decisive_seeds: int = DECISIVE_SEEDS) -> str:
    """What an interval [low, high] alone reads against ``null`` (0 for a difference, 1 for a ratio):
    the side it lies on, or inconclusive when it contains the null (touching included). ``claimed`` is the
    side the claim predicts; ``min_seeds`` the fewest seeds of a cell the interval resamples. Not testable
    when a bound is undefined or a cell has fewer than :data:`MIN_SEEDS` seeds; at most inconclusive with
    fewer than ``decisive_seeds``. Used for readings shown beside a verdict (the pooled-episode interval),
    not for the verdict itself (:func:`decide`)."""
    _check_side(claimed)
    if min_seeds < MIN_SEEDS or not (math.isfinite(low) and math.isfinite(high)):
        return NOT_TESTABLE
    if min_seeds < decisive_seeds:
        return INCONCLUSIVE
    if low > null:
        return SUPPORTED if claimed == ABOVE else CONTRADICTED
    if high < null:
        return CONTRADICTED if claimed == ABOVE else SUPPORTED
    return INCONCLUSIVE


def decide(p: float, side: str | None, claimed: str, min_seeds: int, alpha: float = ALPHA,
           decisive_seeds: int = DECISIVE_SEEDS) -> str:
    """The verdict of one case from its (adjusted) two-sided p-value ``p`` and ``side``, the side of the
    null on which both the estimate and the bulk of the bootstrap lie (None when they disagree or the
    estimate is the null). ``min_seeds`` is the fewest seeds of a cell the effect uses."""
    _check_side(claimed)
    if min_seeds < MIN_SEEDS or not math.isfinite(p):
        return NOT_TESTABLE
    if side is None or p >= alpha or min_seeds < decisive_seeds:
        return INCONCLUSIVE
    return SUPPORTED if side == claimed else CONTRADICTED


def _check_side(claimed: str) -> None:
    if claimed not in (ABOVE, BELOW):
        raise ValueError(f"claimed must be {ABOVE!r} or {BELOW!r}, got {claimed!r}")


def on_claimed_side(estimate: float, null: float, claimed: str) -> bool:
    """True when the point estimate lies on the side of the null the claim predicts."""
    return estimate > null if claimed == ABOVE else estimate < null


def needed(n: int, fraction: float) -> int:
    """Cases out of ``n`` a claim about ``fraction`` of them needs (1.0: all; 0.5: "frequently")."""
    return max(1, math.ceil(fraction * n)) if n else 0


def combine(verdicts: Sequence[str], fraction: float = 1.0) -> str:
    """The verdict of a claim about at least ``fraction`` of its cases, from the cases' (adjusted) verdicts.

    ``needed`` counts every case, tested or not: a claim about every encoder is not supported while one
    encoder cannot be tested. Supported when at least ``needed`` cases are supported; contradicted when so
    many are contradicted that the rest could not reach ``needed``; inconclusive otherwise; not testable
    when no case is testable. With ``fraction=1`` ("every env", "all agents") one contradicted case
    contradicts the claim and every case must be tested and supported. The case verdicts are the
    family-adjusted ones, so one case among k does not decide a claim at an uncorrected level.
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    tested = [v for v in verdicts if v != NOT_TESTABLE]
    if not tested:
        return NOT_TESTABLE
    need = needed(len(verdicts), fraction)
    if tested.count(SUPPORTED) >= need:
        return SUPPORTED
    if tested.count(CONTRADICTED) > len(verdicts) - need:
        return CONTRADICTED
    return INCONCLUSIVE


def lean(toward: int, tested: int, fraction: float = 1.0) -> str:
    """Which way an inconclusive claim leans: ``toward`` of its ``tested`` cases have their point
    estimate on the claimed side; it leans toward the claim when that count would meet :func:`needed`."""
    return "leans toward the claim" if tested and toward >= needed(tested, fraction) else "leans against the claim"
