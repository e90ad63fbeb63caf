"""The encoder comparison: on every env and under every condition, which encoder ranks first, and against
whom its lead is decided.

Not a claim of the paper but the question any study of encoders asks, on its own envs as on the paper's.
Per env and condition (trained and evaluated under it, full observability included) with at least two
encoders, the *leader* is the encoder with the highest pooled median on the points; each case is the
leader's median minus one other encoder's, in the cells' one bootstrap, with the two-sided p-value, the
seed-permutation test and the family's correction like every claim case (five seeds per cell for a
decisive word). Choosing the leader on the points only names the sign of each difference: the test is
two-sided. On the paper's envs the cases are descriptive by default (the paper's own claims carry the
question there; :data:`sensorppo.analysis.plan.DEFAULT_DESCRIPTIVE`), on any other env they are in the
family.
"""

from __future__ import annotations

from sensorppo.analysis import effects
from sensorppo.analysis.claims_core import Case, Claim, _cell_ranks, _conditions, _encoders, _envs, _matched, _measure
from sensorppo.analysis.names import FULL
from sensorppo.analysis.verdicts import ABOVE

KEY_ENCODERS = "encoders"
TITLE_ENCODERS = "Encoder comparison: the leader's median against each other encoder's"


def leader_cases(rs: effects.Resampler, env: str, cond: str) -> list[Case]:
    """The cases of one env under ``cond``: leader − each other encoder (empty with fewer than two)."""
    encs = _encoders(rs, env, cond)
    if len(encs) < 2:
        return []
    spec = _matched(rs, env, encs, cond)
    ranks = _cell_ranks(rs, spec)
    leader = max(spec, key=lambda k: rs.stat(*spec[k]).point)
    cases = []
    for other in (k for k in sorted(spec, key=lambda k: -rs.stat(*spec[k]).point) if k != leader):
        pair = {leader: spec[leader], other: spec[other]}
        eff = _measure(rs, pair, lambda v, o=other: v[leader] - v[o], f"{leader} median − {other} median", 0.0,
                       ABOVE, contrast=(leader, other))
        cases.append(Case(f"{env}: {leader} − {other}", eff, ranks))
    return cases


def check_encoders(rs: effects.Resampler, cond: str) -> Claim:
    """The encoder comparison under ``cond`` on every env with two encoders or more."""
    cases = [c for env in _envs(rs) for c in leader_cases(rs, env, cond)]
    where = "full observability" if cond == FULL else f"partial: {cond}"
    return Claim(
        f"{TITLE_ENCODERS} ({where})",
        "per env, the leader is the encoder with the highest pooled median on the points; each case is the "
        "leader's median minus another encoder's (two-sided test; the leader's choice only names the sign).",
        tuple(cases), 1.0, needs=f"two encoders trained and evaluated under {cond} on one env", key=KEY_ENCODERS,
        condition=cond)


def encoder_claims(rs: effects.Resampler) -> list[Claim]:
    """The comparison under none (when present) and under each partial condition."""
    full = [FULL] if any(k[2] == k[3] == FULL for k in rs.keys()) else []
    return [check_encoders(rs, c) for c in [*full, *_conditions(rs)]]


__all__ = ["KEY_ENCODERS", "TITLE_ENCODERS", "check_encoders", "encoder_claims", "leader_cases"]
