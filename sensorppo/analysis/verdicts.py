"""The one verdict vocabulary of every claim, and the rules that give a verdict.

A claim is judged from the interval of its own effect (a difference, a ratio, X minus the best other;
:mod:`sensorppo.analysis.effects`), never from whether two intervals overlap:

- ``supported``: the effect's interval lies entirely on the side of the null the claim predicts;
- ``contradicted``: it lies entirely on the other side;
- ``inconclusive``: it contains the null; the point estimate and the way it leans are shown;
- ``not testable``: the data cannot say (a cell is missing, has one seed, or the effect is undefined);
  the report says which runs would make it testable. With 2 seeds in a cell an effect is shown but
  judged at most inconclusive (:data:`DECISIVE_SEEDS`).

A claim checked on several cases (envs, encoders, pairs) combines the cases' verdicts by counting
(:func:`combine`). docs/statistics.md states each claim's effect.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

SUPPORTED, CONTRADICTED, INCONCLUSIVE, NOT_TESTABLE = "supported", "contradicted", "inconclusive", "not testable"
VERDICTS = (SUPPORTED, CONTRADICTED, INCONCLUSIVE, NOT_TESTABLE)
ABOVE, BELOW = "above", "below"
# A seed-level interval needs seeds to vary: one seed gives a zero-width interval that says nothing.
MIN_SEEDS = 2
# A decisive verdict needs at least this many seeds in every cell the effect uses: with 2 seeds a bootstrap
# over seeds has only 3 distinct resamples per cell and its interval never reaches past the two seeds' own
# values, so it covers far less often than its nominal 95%; such effects are shown, judged inconclusive.
DECISIVE_SEEDS = 3


def judge(low: float, high: float, null: float, claimed: str, min_seeds: int = DECISIVE_SEEDS) -> str:
    """The verdict of one effect from its interval [low, high] against ``null`` (0 for a difference,
    1 for a ratio). ``claimed`` is the side the claim predicts (``"above"`` or ``"below"`` the null);
    ``min_seeds`` the fewest seeds of a cell the interval resamples (default: enough to decide).
    Not testable when a bound is undefined (NaN) or a cell the effect uses has fewer than
    :data:`MIN_SEEDS` seeds; at most inconclusive with fewer than :data:`DECISIVE_SEEDS`."""
    if claimed not in (ABOVE, BELOW):
        raise ValueError(f"claimed must be {ABOVE!r} or {BELOW!r}, got {claimed!r}")
    if min_seeds < MIN_SEEDS or not (math.isfinite(low) and math.isfinite(high)):
        return NOT_TESTABLE
    if min_seeds < DECISIVE_SEEDS:
        return INCONCLUSIVE
    if low > null:
        return SUPPORTED if claimed == ABOVE else CONTRADICTED
    if high < null:
        return CONTRADICTED if claimed == ABOVE else SUPPORTED
    return INCONCLUSIVE


def on_claimed_side(estimate: float, null: float, claimed: str) -> bool:
    """True when the point estimate lies on the side of the null the claim predicts."""
    return estimate > null if claimed == ABOVE else estimate < null


def needed(n: int, fraction: float) -> int:
    """Cases out of ``n`` a claim about ``fraction`` of them needs (1.0: all; 0.5: "frequently")."""
    return max(1, math.ceil(fraction * n)) if n else 0


def combine(verdicts: Sequence[str], fraction: float = 1.0) -> str:
    """The verdict of a claim about at least ``fraction`` of its cases, from the cases' verdicts.

    ``needed`` counts every case, tested or not: a claim about every encoder is not supported while one
    encoder cannot be tested. Supported when at least ``needed`` cases are supported; contradicted when so
    many are contradicted that the rest could not reach ``needed``; inconclusive otherwise; not testable
    when no case is testable. With ``fraction=1`` ("every env", "all agents") one contradicted case
    contradicts the claim and every case must be tested and supported.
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
