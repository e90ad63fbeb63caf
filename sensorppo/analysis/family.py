"""Family-wise control over a report's cases, and leave-one-seed-out stability of each decisive verdict.

:func:`control` gives every case of every claim its role under the report's plan
(:class:`sensorppo.analysis.plan.Plan`: primary, family or descriptive) and its adjusted p-value: the
primary case keeps its raw p (full α), the family's cases get Holm's step-down adjustment among
themselves, descriptive cases none. A case is supported or contradicted only when its adjusted p is below
α (and its cells have enough seeds: :func:`sensorppo.analysis.verdicts.decide`). Then each decisive case
is recomputed with each seed it uses left out in turn, the other cases' p-values as they were, and the
report says whether its verdict survives every drop.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from sensorppo.analysis import inference
from sensorppo.analysis.claims_core import Claim
from sensorppo.analysis.effects import FAMILY, PRIMARY, Effect, Stability
from sensorppo.analysis.plan import Plan
from sensorppo.analysis.recipes import recheck
from sensorppo.analysis.verdicts import CONTRADICTED, DESCRIPTIVE, SUPPORTED, decide


def _seed_label(seed_id: object) -> str:
    """"Hopper-v4/mlp/none/seeds-1-4 seed 3" for the id (run, seed)."""
    if isinstance(seed_id, tuple) and len(seed_id) == 2:
        return f"{seed_id[0]} seed {seed_id[1]}"
    return str(seed_id)


def control(claims: Sequence[Claim], plan: Plan | None = None, stability: bool = True) -> list[Claim]:
    """``claims`` with every case's role, adjusted p-value, level and seed rule set from ``plan`` (default:
    Holm over every judged case at α = 0.05), and, with ``stability``, each decisive case's
    leave-one-seed-out recheck."""
    plan = plan or Plan()
    slots = [(i, j) for i, cl in enumerate(claims) for j in range(len(cl.cases))]
    roles = [plan.role(claims[i].key, claims[i].condition, claims[i].cases[j].name) for i, j in slots]
    raw = np.array([claims[i].cases[j].effect.p for i, j in slots], dtype=float)
    in_family = [k for k, r in enumerate(roles) if r == FAMILY]
    adjusted = np.full(len(slots), np.nan)
    adjusted[in_family] = inference.holm(raw[in_family])
    for k, r in enumerate(roles):
        if r == PRIMARY:
            adjusted[k] = raw[k]
    effects_ = {slot: replace(claims[slot[0]].cases[slot[1]].effect, role=roles[k], p_adjusted=float(adjusted[k]),
                              alpha=plan.alpha, decisive_seeds=plan.decisive_seeds)
                for k, slot in enumerate(slots)}
    if stability:
        for k, slot in enumerate(slots):
            e = effects_[slot]
            if e.verdict in (SUPPORTED, CONTRADICTED) and e.recipe is not None:
                effects_[slot] = replace(e, stability=_stability(e, roles[k], raw, in_family, k))
    out = []
    for i, cl in enumerate(claims):
        cases = tuple(replace(c, effect=effects_[i, j]) for j, c in enumerate(cl.cases))
        out.append(replace(cl, cases=cases))
    return out


def _stability(e: Effect, role: str, raw: np.ndarray, in_family: list[int], k: int) -> Stability:
    """Recheck ``e`` (slot ``k``) without each of its seeds; the seed rule is not reapplied (a cell of 5
    seeds has 4 left), only the p-value rule with the family's correction."""
    changed = []
    ids = e.recipe.ids(e.resampler)
    for seed_id in ids:
        try:
            p, side = recheck(e, frozenset([seed_id]))
        except ValueError:  # a cell with this one seed only: nothing left to judge
            p, side = float("nan"), None
        if role == PRIMARY:
            p_adj = p
        else:
            trial = raw[in_family].copy()
            trial[in_family.index(k)] = p
            p_adj = float(inference.holm(trial)[in_family.index(k)])
        verdict = decide(p_adj, side, e.claimed, min_seeds=max(e.min_seeds, e.decisive_seeds), alpha=e.alpha,
                         decisive_seeds=e.decisive_seeds)
        if verdict != e.verdict:
            changed.append((_seed_label(seed_id), verdict, p_adj))
    return Stability(drops=len(ids), changed=tuple(changed))


def correction(claims: Sequence[Claim], plan: Plan | None = None) -> str:
    """The report's correction in words, with the number of cases each part covers (testable ones)."""
    plan = plan or Plan()
    cases = [c.effect for cl in claims for c in cl.cases if math.isfinite(c.effect.p)]
    n_primary = sum(e.role == PRIMARY for e in cases)
    n_family = sum(e.role == FAMILY for e in cases)
    n_descriptive = sum(e.role == DESCRIPTIVE for e in cases)
    text = plan.describe(n_primary, n_family)
    if n_descriptive:
        text += f"; {n_descriptive} descriptive case{'s' if n_descriptive != 1 else ''} shown, not judged"
    return text
