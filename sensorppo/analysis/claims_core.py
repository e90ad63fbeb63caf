"""The paper's empirical claims, each checked through its own effect on the evaluation tables present (the
claim types, helpers and the paper's claims; :mod:`sensorppo.analysis.claims` checks them all).

A claim is checked on cases (an env, an encoder, a pair of encoders). Each case has one effect (X minus
the best other, a retention ratio, a difference of retentions or of P10s), computed inside the cells'
one stratified bootstrap over seeds (:mod:`sensorppo.analysis.effects`) and judged from where its
interval lies (:mod:`sensorppo.analysis.verdicts`): supported, contradicted, inconclusive or not
testable, once the report's family has adjusted its p-value (:mod:`sensorppo.analysis.family`). The
claim's verdict counts its cases' adjusted verdicts. Settings: "full" = trained and evaluated
under "none"; "partial X" = trained and evaluated under X. docs/statistics.md defines every effect.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from sensorppo.analysis import effects
from sensorppo.analysis.claims_text import (  # noqa: F401  (re-exported: tests and the report use them)
    KEY_ALL_LOSE,
    KEY_ANT,
    KEY_CHEETAH,
    KEY_MLP_DROP,
    KEY_MLP_FULL,
    KEY_TAILS_P10,
    KEY_TAILS_RATIO,
    KEY_TRANSFORMER,
    KEY_UNITS,
    QUOTE_ALL_LOSE,
    QUOTE_ANT,
    QUOTE_CHEETAH,
    QUOTE_MLP_DROP,
    QUOTE_MLP_FULL,
    QUOTE_TAILS,
    QUOTE_TRANSFORMER,
    QUOTE_UNITS,
    TITLE_ALL_LOSE,
    TITLE_ANT,
    TITLE_CHEETAH,
    TITLE_MLP_DROP,
    TITLE_MLP_FULL,
    TITLE_TAILS,
    TITLE_TAILS_P10,
    TITLE_TAILS_RATIO,
    TITLE_TRANSFORMER,
    TITLE_UNITS,
    TITLES,
)
from sensorppo.analysis.effects import Effect, best_of, middle_of, ratio, worst_of
from sensorppo.analysis.names import FULL, condition_order, encoder_label, encoder_order, env_order
from sensorppo.analysis.recipes import CellRecipe, measure
from sensorppo.analysis.tables import retention_effect
from sensorppo.analysis.verdicts import (
    ABOVE,
    BELOW,
    DESCRIPTIVE,
    INCONCLUSIVE,
    NOT_TESTABLE,
    combine,
    lean,
    needed,
    on_claimed_side,
)

# "frequently" / "more often" / "most" in the paper: at least this fraction of the cases checked.
OFTEN = 0.5
# The paper's models that carry memory in a latent state, and the paper's models that do not. LSTM,
# Mamba and LinOSS (not in the paper) belong to neither group of the tail claim.
LATENT_MEMORY = ("gru", "lru", "gtrxl")
NON_LATENT = ("mlp", "transformer", "units")
HARDEST_ENV, CHEETAH = "Ant", "HalfCheetah"

@dataclass(frozen=True)
class Case:
    """One case of a claim: its name (env, encoder, pair), its effect, and the ranking it sits in."""

    name: str
    effect: Effect
    ranks: str = ""


@dataclass(frozen=True)
class Claim:
    """One checked claim: the paper's words, what is checked, its cases, and the share of cases it needs
    (1 = every case). ``needs`` names the runs that would make it testable."""

    title: str
    definition: str
    cases: tuple[Case, ...] = ()
    fraction: float = 1.0
    quote: str = ""
    needs: str = ""
    detail: str = ""
    key: str = ""
    condition: str = FULL

    @property
    def judged(self) -> list[Case]:
        """The cases inside the report's family (a descriptive case is shown, not counted)."""
        return [c for c in self.cases if c.effect.role != DESCRIPTIVE]

    @property
    def verdict(self) -> str:
        """The claim's verdict from its judged cases' adjusted verdicts; ``descriptive`` when every case
        is descriptive and some case is testable."""
        if self.cases and not self.judged:
            return DESCRIPTIVE if any(c.effect.verdict != NOT_TESTABLE for c in self.cases) else NOT_TESTABLE
        return combine([c.effect.verdict for c in self.judged], self.fraction)

    @property
    def tested(self) -> list[Case]:
        return [c for c in (self.judged or self.cases) if c.effect.verdict != NOT_TESTABLE]

    @property
    def lean(self) -> str:
        """Which way an inconclusive claim leans, from its tested cases' point estimates."""
        toward = sum(on_claimed_side(c.effect.estimate, c.effect.null, c.effect.claimed) for c in self.tested)
        return lean(toward, len(self.tested), self.fraction)

    @property
    def headline(self) -> str:
        """The verdict, with its lean when inconclusive or descriptive."""
        return f"{self.verdict} ({self.lean})" if self.verdict in (INCONCLUSIVE, DESCRIPTIVE) else self.verdict

    @property
    def missing(self) -> str:
        """What would make a claim that is not testable testable: the runs it needs, a second seed of its
        one-seed cells, or cells whose ratios are defined."""
        if not self.cases:
            return self.needs
        thin = sorted({label for c in self.cases for label in c.effect.thin_cells})
        return (f"a second seed of {', '.join(thin)}" if thin
                else "positive medians under full observability (the ratios are undefined)")

    @property
    def count(self) -> str:
        """'k of n cases supported, c contradicted; the claim needs m' (empty for a single case)."""
        n = len(self.tested)
        if len(self.cases) < 2 and n == len(self.cases):
            return ""
        verdicts = [c.effect.verdict for c in self.tested]
        if self.verdict == DESCRIPTIVE:
            return f"{n} descriptive cases (outside the report's family: shown, not judged)."
        return (f"{verdicts.count('supported')} of {n} tested cases supported, "
                f"{verdicts.count('contradicted')} contradicted; the claim needs {needed(n, self.fraction)} "
                f"supported" + (f" ({len(self.cases) - n} not testable)" if n < len(self.cases) else "") + ".")


# ------------------------------------------------------------------------------------------ helpers


def _base(env: str) -> str:
    """"Ant" for "Ant-v4": the task, whatever the version."""
    return str(env).split("-")[0]


def _encoders(rs: effects.Resampler, env: str, train: str, evaluated: str | None = None) -> list[str]:
    """Encoders with a cell on ``env`` trained under ``train`` and evaluated under ``evaluated``."""
    evaluated = train if evaluated is None else evaluated
    return encoder_order([k[1] for k in rs.keys() if (k[0], k[2], k[3]) == (env, train, evaluated)])


def _envs(rs: effects.Resampler) -> list[str]:
    return env_order({k[0] for k in rs.keys()})


def _conditions(rs: effects.Resampler) -> list[str]:
    """Partial conditions some agent was trained and evaluated under."""
    return [c for c in condition_order({k[2] for k in rs.keys() if k[2] == k[3]}) if c != FULL]


def _ranks(points: Mapping[str, float], reps: Mapping[str, np.ndarray], digits: int = 1,
           higher_first: bool = True) -> str:
    """"1 MLP 691.7 (first in 62% of resamples); 2 GRU ..." from effects.ranking: the share is a bootstrap
    frequency, not the probability that the item is best."""
    return "; ".join(f"{rank} {label} {point:.{digits}f} (first in {100 * p:.0f}% of resamples)"
                     for label, rank, point, p in effects.ranking(points, reps, higher_first))


Spec = dict[str, tuple[tuple, str]]
"""label -> (cell key, statistic): the cells an effect is made of."""


def _cell_ranks(rs: effects.Resampler, spec: Spec, digits: int = 1) -> str:
    cells = {label: rs.stat(key, st) for label, (key, st) in spec.items()}
    return _ranks({k: c.point for k, c in cells.items()}, {k: c.seeds for k, c in cells.items()}, digits)


def _matched(rs: effects.Resampler, env: str, encs: list[str], cond: str, statistic: str = "median") -> Spec:
    return {encoder_label(e): ((env, e, cond, cond), statistic) for e in encs}


def _measure(rs: effects.Resampler, spec: Spec, fn: Callable, what: str, null: float, claimed: str,
             digits: int = 1, contrast: tuple[str, str] | None = None, interval: str = "percentile") -> Effect:
    """The effect ``fn`` of the cells ``spec`` in the claims' bootstrap (:func:`recipes.measure`)."""
    recipe = CellRecipe(tuple((label, key, st) for label, (key, st) in spec.items()), fn, contrast)
    return measure(rs, recipe, what, null, claimed, digits, interval)


def _skipped(envs: list[str], what: str) -> str:
    return f" Skipped ({what}): {', '.join(envs)}." if envs else ""


def _suffix(cond: str) -> str:
    return f" (partial: {cond})"


# -------------------------------------------------------------------------------------------- checks


def _best_cases(rs: effects.Resampler, target: str, cond: str, envs: list[str]) -> tuple[list[Case], list[str]]:
    """Per env: ``target``'s median minus the best other's (per resample), under ``cond``."""
    cases, skipped = [], []
    for env in envs:
        encs = _encoders(rs, env, cond)
        if target not in encs or len(encs) < 2:
            skipped.append(env)
            continue
        spec = _matched(rs, env, encs, cond)
        t = encoder_label(target)
        others = [k for k in spec if k != t]
        strongest = max(others, key=lambda k: rs.stat(*spec[k]).point)
        eff = _measure(rs, spec, lambda v, t=t, others=others: v[t] - best_of([v[k] for k in others]),
                       f"{t} median − best other's median ({strongest} on the points)", 0.0, ABOVE,
                       contrast=(t, strongest))
        cases.append(Case(env, eff, _cell_ranks(rs, spec)))
    return cases, skipped


def check_transformer_best(rs: effects.Resampler, cond: str) -> Claim:
    """Under ``cond``, on every env the Transformer's median exceeds the best other encoder's."""
    cases, skipped = _best_cases(rs, "transformer", cond, _envs(rs))
    return Claim(
        TITLE_TRANSFORMER + _suffix(cond),
        "per env with a Transformer and another encoder trained and evaluated under this condition, the "
        "effect is the Transformer's median minus the best other encoder's median, the best taken in each "
        "resample; supported when its interval lies above 0 on every env, contradicted when it lies below 0 "
        "on some env.",
        tuple(cases), 1.0, QUOTE_TRANSFORMER,
        needs=f"runs of the Transformer and another encoder, trained and evaluated under {cond}, on one env",
        detail=_skipped(skipped, "no Transformer or no other encoder").strip(), key=KEY_TRANSFORMER, condition=cond)


def check_mlp_full(rs: effects.Resampler) -> Claim:
    """Under full observability, the MLP's median exceeds the best other's on at least OFTEN of the envs."""
    cases, skipped = _best_cases(rs, "mlp", FULL, _envs(rs))
    return Claim(
        TITLE_MLP_FULL,
        "per env with an MLP and another encoder under full observability, the effect is the MLP's median "
        "minus the best other encoder's median (the best taken in each resample); 'frequently' = supported "
        f"on at least {OFTEN:.0%} of those envs. Not being beaten is not enough: the MLP has to be ahead.",
        tuple(cases), OFTEN, QUOTE_MLP_FULL,
        needs="runs of the MLP and another encoder trained and evaluated under none on one env",
        detail=_skipped(skipped, "no MLP or no other encoder").strip(), key=KEY_MLP_FULL)


def check_transformer_cheetah(rs: effects.Resampler) -> Claim:
    """Under full observability on HalfCheetah, the Transformer's median exceeds the best other's."""
    envs = [e for e in _envs(rs) if _base(e) == CHEETAH]
    cases, _ = _best_cases(rs, "transformer", FULL, envs)
    return Claim(
        TITLE_CHEETAH,
        "on HalfCheetah (any version) under full observability, the effect is the Transformer's median minus "
        "the best other encoder's (per resample). The paper's 'competitive' others are not tested.",
        tuple(cases), 1.0, QUOTE_CHEETAH,
        needs="runs of the Transformer and another encoder on HalfCheetah trained and evaluated under none",
        key=KEY_CHEETAH)


def _retention_values(rs: effects.Resampler, env: str, enc: str, cond: str) -> tuple[float, np.ndarray]:
    e = effects.evaluate({"p": rs.stat((env, enc, cond, cond)), "f": rs.stat((env, enc, FULL, FULL))},
                         lambda v: ratio(v["p"], v["f"]))
    return e[0], e[1]


def _both(rs: effects.Resampler, env: str, cond: str) -> list[str]:
    """Encoders on ``env`` trained and evaluated under both none and ``cond``."""
    return [e for e in _encoders(rs, env, cond) if (env, e, FULL, FULL) in rs]


def check_all_lose(rs: effects.Resampler, cond: str) -> Claim:
    """Every env x encoder: retention (``cond`` / none) of the median below 1."""
    cases = []
    for env in _envs(rs):
        encs = _both(rs, env, cond)
        values = {encoder_label(e): _retention_values(rs, env, e, cond) for e in encs}
        ranks = _ranks({k: v[0] for k, v in values.items()}, {k: v[1] for k, v in values.items()}, 3)
        cases += [Case(f"{env} {encoder_label(e)}", retention_effect(rs, env, e, cond, cond), ranks) for e in encs]
    return Claim(
        TITLE_ALL_LOSE + _suffix(cond),
        "per env x encoder trained and evaluated under both none and this condition, the effect is the "
        "retention of the median (partial / full), the ratio taken in each resample; an encoder loses return "
        "when its interval lies below 1. Supported when every encoder loses; contradicted when one gains "
        "(interval above 1).",
        tuple(cases), 1.0, QUOTE_ALL_LOSE,
        needs=f"an encoder trained and evaluated under none and under {cond} on one env", key=KEY_ALL_LOSE,
        condition=cond)


def check_units(rs: effects.Resampler) -> Claim:
    """In every setting and env: UniTS's median minus the median of the others' medians, below 0."""
    cases = []
    conds = [FULL, *_conditions(rs)] if any(k[2] == k[3] == FULL for k in rs.keys()) else _conditions(rs)
    for cond in conds:
        for env in _envs(rs):
            encs = _encoders(rs, env, cond)
            if "units" not in encs or len(encs) < 2:
                continue
            spec = _matched(rs, env, encs, cond)
            others = [k for k in spec if k != "UniTS"]
            eff = _measure(rs, spec, lambda v, others=others: v["UniTS"] - middle_of([v[k] for k in others]),
                           "UniTS median − median of the other encoders' medians", 0.0, BELOW)
            where = "full" if cond == FULL else f"partial: {cond}"
            cases.append(Case(f"{where}, {env}", eff, _cell_ranks(rs, spec)))
    return Claim(
        TITLE_UNITS,
        "per setting (full and each partial condition) and env with UniTS and another encoder, the effect is "
        "UniTS's median minus the median over the other encoders of their medians (per resample): below 0 = "
        "UniTS in the lower half of the field. Supported when so in every setting and env.",
        tuple(cases), 1.0, QUOTE_UNITS, needs="runs of UniTS beside another encoder in one setting and env",
        key=KEY_UNITS)


def _retention_cells(enc: str, envs: list[str], cond: str) -> Spec:
    """``enc``'s partial and full cells on ``envs``, labelled "<Encoder> <env> <condition>"."""
    label = encoder_label(enc)
    return {f"{label} {env} {c}": ((env, enc, c, c), "median") for env in envs for c in (cond, FULL)}


def _values(rs: effects.Resampler, spec: Spec, fn: Callable) -> tuple[float, np.ndarray]:
    """``fn`` of the cells' points and of their seed replicates (for ranks and definedness checks)."""
    cells = {label: rs.stat(key, st) for label, (key, st) in spec.items()}
    return effects.evaluate(cells, fn)[:2]


def _mean_retention(enc: str, envs: list[str], cond: str) -> Callable:
    """v -> the mean over ``envs`` of ``enc``'s retention (``cond`` / none), on :func:`_retention_cells`."""
    label = encoder_label(enc)
    return lambda v: np.mean(np.stack([ratio(v[f"{label} {env} {cond}"], v[f"{label} {env} {FULL}"])
                                       for env in envs]), axis=0)


def _retention_gap(other: str, envs: list[str], cond: str) -> Callable:
    """v -> ``other``'s mean retention minus the MLP's, over ``envs``."""
    theirs, mlp = _mean_retention(other, envs, cond), _mean_retention("mlp", envs, cond)
    return lambda v: theirs(v) - mlp(v)


def check_mlp_drop(rs: effects.Resampler, cond: str) -> Claim:
    """The lowest other encoder's mean retention minus the MLP's, above 0 (per resample)."""
    envs_of = {e: [env for env in _envs(rs) if e in _both(rs, env, cond)]
               for e in encoder_order({k[1] for k in rs.keys()})}
    shared = {o: [env for env in envs if env in envs_of.get("mlp", [])] for o, envs in envs_of.items() if o != "mlp"}
    cells: Spec = {}
    gaps: dict[str, Callable] = {}
    undefined = []
    for other, envs in ((o, s) for o, s in shared.items() if s):
        pair = {**_retention_cells("mlp", envs, cond), **_retention_cells(other, envs, cond)}
        gap = _retention_gap(other, envs, cond)
        if np.isnan(_values(rs, pair, gap)[1]).any():  # a full median not positive: ratio undefined
            undefined.append(encoder_label(other))
            continue
        cells.update(pair)
        gaps[other] = gap
    cases = []
    if gaps:
        eff = _measure(rs, cells, lambda v: worst_of([g(v) for g in gaps.values()]),
                       "lowest other's mean retention − MLP's (each over the envs it shares with the MLP)",
                       0.0, ABOVE, digits=3)
        means = {encoder_label(e): _values(rs, cells, _mean_retention(e, s, cond))
                 for e, s in [("mlp", sorted({env for o in gaps for env in shared[o]}, key=_envs(rs).index)),
                              *((o, shared[o]) for o in gaps)]}
        ranks = _ranks({k: m[0] for k, m in means.items()}, {k: m[1] for k, m in means.items()}, 3)
        cases.append(Case("MLP vs " + ", ".join(encoder_label(o) for o in gaps), eff, ranks))
    return Claim(
        TITLE_MLP_DROP + _suffix(cond),
        "retention = median partial / full, per env; each encoder's mean over the envs it shares with the "
        "MLP. The effect is the lowest other encoder's mean retention minus the MLP's (each difference and "
        "the lowest taken in each resample); above 0 = the MLP drops most.",
        tuple(cases), 1.0, QUOTE_MLP_DROP,
        needs=f"the MLP and another encoder, each trained and evaluated under none and {cond}, on a shared env",
        detail=f"Left out (a full-observability median not positive): {', '.join(undefined)}." if undefined else "",
        key=KEY_MLP_DROP, condition=cond)
