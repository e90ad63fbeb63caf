"""The paper's claims about low-return tails and about the hardest env (see :mod:`sensorppo.analysis.claims`)."""

from __future__ import annotations

from collections.abc import Mapping

from sensorppo.analysis import effects
from sensorppo.analysis.claims_core import (
    HARDEST_ENV,
    LATENT_MEMORY,
    NON_LATENT,
    OFTEN,
    Case,
    Claim,
    Spec,
    _base,
    _both,
    _cell_ranks,
    _encoders,
    _envs,
    _matched,
    _measure,
    _ranks,
    _suffix,
    _values,
)
from sensorppo.analysis.claims_text import (
    KEY_ANT,
    KEY_TAILS_P10,
    KEY_TAILS_RATIO,
    QUOTE_ANT,
    QUOTE_TAILS,
    TITLE_ANT,
    TITLE_TAILS_P10,
    TITLE_TAILS_RATIO,
)
from sensorppo.analysis.effects import ratio, worst_of
from sensorppo.analysis.names import FULL, encoder_label, encoder_order
from sensorppo.analysis.verdicts import ABOVE, BELOW


def check_tails(rs: effects.Resampler, cond: str, statistic: str) -> Claim:
    """Per (env, latent-memory encoder, other paper encoder): latent's ``statistic`` (p10 or tail) minus
    the other's, below 0, in at least OFTEN of the pairs."""
    absolute = statistic == "p10"
    name = "P10" if absolute else "P10 / median"
    cases, undefined = [], []
    for env in _envs(rs):
        encs = _encoders(rs, env, cond)
        spec = _matched(rs, env, encs, cond, statistic)
        ranks = _cell_ranks(rs, spec, 1 if absolute else 3)
        for lat in [e for e in LATENT_MEMORY if e in encs]:
            for other in [e for e in NON_LATENT if e in encs]:
                a, b = encoder_label(lat), encoder_label(other)
                # Percentile intervals of tail differences under-cover (0.91 at 8 seeds): BCa instead.
                eff = _measure(rs, {a: spec[a], b: spec[b]}, lambda v, a=a, b=b: v[a] - v[b],
                               f"{a} {name} − {b} {name}", 0.0, BELOW, digits=1 if absolute else 3,
                               contrast=(a, b), interval="BCa")
                if not absolute and eff.verdict == "not testable" and not eff.thin_cells:
                    undefined.append(f"{env} {a} vs {b}")
                cases.append(Case(f"{env}: {a} vs {b}", eff, ranks))
    title = TITLE_TAILS_P10 if absolute else TITLE_TAILS_RATIO
    what = ("P10 = the 10th percentile of the pooled episodes, in return units (how low the bad episodes "
            "go, as the paper's violins show)" if absolute else
            "tail ratio = P10 / median of the pooled episodes (how far the bad episodes fall below the "
            "typical one; undefined when a median is not positive)")
    return Claim(
        title + _suffix(cond),
        f"{what}. Per env, each latent-memory model (GRU, LRU, GTrXL) against each other paper model (MLP, "
        f"Transformer, UniTS) present: the effect is the latent model's {name} minus the other's (per "
        f"resample); below 0 = a heavier tail. 'More often' = supported in at least {OFTEN:.0%} of the pairs. "
        "Absolute P10 and P10 / median are judged separately.",
        tuple(cases), OFTEN, QUOTE_TAILS,
        needs=f"a GRU, LRU or GTrXL beside an MLP, Transformer or UniTS, trained and evaluated under {cond}",
        detail=f"Ratio undefined (a median not positive): {'; '.join(undefined)}." if undefined else "",
        key=KEY_TAILS_P10 if absolute else KEY_TAILS_RATIO, condition=cond)


def _env_retention(v: Mapping, env: str, cond: str):
    """The retention on ``env`` from values labelled "<env> <condition>"."""
    return ratio(v[f"{env} {cond}"], v[f"{env} {FULL}"])


def check_ant_hardest(rs: effects.Resampler, cond: str) -> Claim:
    """Per encoder: the lowest other env's retention minus Ant's, above 0, for at least OFTEN of them."""
    cases = []
    for enc in encoder_order({k[1] for k in rs.keys()}):
        envs = [env for env in _envs(rs) if enc in _both(rs, env, cond)]
        ants = [e for e in envs if _base(e) == HARDEST_ENV]
        others = [e for e in envs if _base(e) != HARDEST_ENV]
        if len(ants) != 1 or not others:
            continue
        cells: Spec = {f"{env} {c}": ((env, enc, c, c), "median") for env in envs for c in (cond, FULL)}
        eff = _measure(rs, cells, lambda v, ant=ants[0], others=others: worst_of(
                           [_env_retention(v, e, cond) - _env_retention(v, ant, cond) for e in others]),
                       f"{encoder_label(enc)}: lowest other env's retention − Ant's", 0.0, ABOVE, digits=3)
        values = {env: _values(rs, cells, lambda v, env=env: _env_retention(v, env, cond)) for env in envs}
        ranks = _ranks({k: m[0] for k, m in values.items()}, {k: m[1] for k, m in values.items()}, 3,
                       higher_first=False)
        cases.append(Case(encoder_label(enc), eff, ranks))
    return Claim(
        TITLE_ANT + _suffix(cond),
        "difficulty = the matched retention of the median (partial / full), which compares envs of different "
        "return scales. Per encoder with a retention on Ant and on another env, the effect is the lowest other "
        "env's retention minus Ant's (per resample); above 0 = Ant hardest. 'Most' = supported for at least "
        f"{OFTEN:.0%} of those encoders. Ranks: 1 = lowest retention (hardest).",
        tuple(cases), OFTEN, QUOTE_ANT,
        needs=f"an encoder trained and evaluated under none and {cond} on Ant and on another env",
        key=KEY_ANT, condition=cond)
