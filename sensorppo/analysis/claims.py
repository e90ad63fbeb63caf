"""Checking every claim on the evaluation tables present: the paper's claims (:mod:`sensorppo.analysis.claims_core`,
:mod:`~sensorppo.analysis.claims_more`), the report's own paired questions (:mod:`~sensorppo.analysis.claims_paired`)
and the encoder comparison (:mod:`~sensorppo.analysis.claims_encoders`), under one family-wise control
(:mod:`~sensorppo.analysis.family`). The claim types and helpers are re-exported from claims_core.
"""

from __future__ import annotations

import pandas as pd

from sensorppo.analysis import claims_paired, effects, family
from sensorppo.analysis.claims_core import (  # the claim types, helpers and the paper's claims, re-exported
    ABOVE,
    BELOW,
    CHEETAH,
    DESCRIPTIVE,
    FULL,
    HARDEST_ENV,
    INCONCLUSIVE,
    KEY_ALL_LOSE,
    KEY_ANT,
    KEY_CHEETAH,
    KEY_MLP_DROP,
    KEY_MLP_FULL,
    KEY_TAILS_P10,
    KEY_TAILS_RATIO,
    KEY_TRANSFORMER,
    KEY_UNITS,
    LATENT_MEMORY,
    NON_LATENT,
    NOT_TESTABLE,
    OFTEN,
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
    Callable,
    Case,
    CellRecipe,
    Claim,
    Effect,
    Mapping,
    Spec,
    _base,
    _best_cases,
    _both,
    _cell_ranks,
    _conditions,
    _encoders,
    _envs,
    _matched,
    _mean_retention,
    _measure,
    _ranks,
    _retention_cells,
    _retention_gap,
    _retention_values,
    _skipped,
    _suffix,
    _values,
    best_of,
    check_all_lose,
    check_mlp_drop,
    check_mlp_full,
    check_transformer_best,
    check_transformer_cheetah,
    check_units,
    combine,
    condition_order,
    dataclass,
    encoder_label,
    encoder_order,
    env_order,
    lean,
    measure,
    middle_of,
    needed,
    on_claimed_side,
    ratio,
    retention_effect,
    worst_of,
)
from sensorppo.analysis.claims_encoders import encoder_claims
from sensorppo.analysis.claims_more import check_ant_hardest, check_tails
from sensorppo.analysis.plan import Plan
from sensorppo.analysis.tables import cell_resampler


def check_claims(eval_df: pd.DataFrame, n_resamples: int = 2000, seed: int = 0,
                 resampler: effects.Resampler | None = None, plan: Plan | None = None, extra: bool = True,
                 stability: bool = True) -> list[Claim]:
    """Every claim on the matched cells of ``eval_df`` (per-episode returns); those about partial
    observability once per partial condition present; with ``extra`` the report's own questions
    (:mod:`sensorppo.analysis.claims_paired`) after them. One bootstrap (``resampler``, built from
    ``eval_df`` with ``n_resamples`` and ``seed`` when not given) serves every claim (the encoder
    comparison of :mod:`sensorppo.analysis.claims_encoders` included, with ``extra``), and one family
    (``plan``, default Holm over every judged case) adjusts every case's p-value
    (:func:`sensorppo.analysis.family.control`, with leave-one-seed-out ``stability``)."""
    rs = resampler or cell_resampler(eval_df, n_resamples, seed)
    conds = _conditions(rs)
    none = "runs trained and evaluated under a partial condition (any failure preset other than none)"

    def per_condition(title: str, key: str, check: Callable[[str], Claim]) -> list[Claim]:
        return [check(c) for c in conds] or [Claim(title, "no agent trained and evaluated under a partial "
                                                   "condition", needs=none, key=key)]

    claims = per_condition(TITLE_TRANSFORMER, KEY_TRANSFORMER, lambda c: check_transformer_best(rs, c))
    claims += [check_mlp_full(rs), check_transformer_cheetah(rs)]
    claims += per_condition(TITLE_ALL_LOSE, KEY_ALL_LOSE, lambda c: check_all_lose(rs, c))
    claims.append(check_units(rs))
    claims += per_condition(TITLE_MLP_DROP, KEY_MLP_DROP, lambda c: check_mlp_drop(rs, c))
    claims += per_condition(TITLE_TAILS_P10, KEY_TAILS_P10, lambda c: check_tails(rs, c, "p10"))
    claims += per_condition(TITLE_TAILS_RATIO, KEY_TAILS_RATIO, lambda c: check_tails(rs, c, "tail"))
    claims += per_condition(TITLE_ANT, KEY_ANT, lambda c: check_ant_hardest(rs, c))
    if extra:
        claims += claims_paired.extra_claims(rs) + encoder_claims(rs)
    return family.control(claims, plan, stability=stability)


__all__ = [
    "ABOVE",
    "BELOW",
    "CHEETAH",
    "Callable",
    "Case",
    "CellRecipe",
    "Claim",
    "DESCRIPTIVE",
    "Effect",
    "FULL",
    "HARDEST_ENV",
    "INCONCLUSIVE",
    "KEY_ALL_LOSE",
    "KEY_ANT",
    "KEY_CHEETAH",
    "KEY_MLP_DROP",
    "KEY_MLP_FULL",
    "KEY_TAILS_P10",
    "KEY_TAILS_RATIO",
    "KEY_TRANSFORMER",
    "KEY_UNITS",
    "LATENT_MEMORY",
    "Mapping",
    "NON_LATENT",
    "NOT_TESTABLE",
    "OFTEN",
    "QUOTE_ALL_LOSE",
    "QUOTE_ANT",
    "QUOTE_CHEETAH",
    "QUOTE_MLP_DROP",
    "QUOTE_MLP_FULL",
    "QUOTE_TAILS",
    "QUOTE_TRANSFORMER",
    "QUOTE_UNITS",
    "Spec",
    "TITLES",
    "TITLE_ALL_LOSE",
    "TITLE_ANT",
    "TITLE_CHEETAH",
    "TITLE_MLP_DROP",
    "TITLE_MLP_FULL",
    "TITLE_TAILS",
    "TITLE_TAILS_P10",
    "TITLE_TAILS_RATIO",
    "TITLE_TRANSFORMER",
    "TITLE_UNITS",
    "_base",
    "_best_cases",
    "_both",
    "_cell_ranks",
    "_conditions",
    "_encoders",
    "_envs",
    "_matched",
    "_mean_retention",
    "_measure",
    "_ranks",
    "_retention_cells",
    "_retention_gap",
    "_retention_values",
    "_skipped",
    "_suffix",
    "_values",
    "best_of",
    "check_all_lose",
    "check_mlp_drop",
    "check_mlp_full",
    "check_transformer_best",
    "check_transformer_cheetah",
    "check_units",
    "combine",
    "condition_order",
    "dataclass",
    "encoder_label",
    "encoder_order",
    "env_order",
    "lean",
    "measure",
    "middle_of",
    "needed",
    "on_claimed_side",
    "ratio",
    "retention_effect",
    "worst_of",
    "check_claims",
]
