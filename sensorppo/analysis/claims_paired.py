"""The report's own questions beside the paper's claims, judged in the same family.

- *Against each other encoder*: a "best other" effect takes the maximum over the other encoders anew in
  each resample; these cases compare the Transformer (under each partial condition) and the MLP (under
  none) with each other encoder separately, so a reader sees against whom a gap is decided.
- *Mask input*: the same agents evaluated under ``X+unannounced`` (failed features zeroed, mask bits fed as
  all ones) and under ``X`` (mask shown).
- *Zeros or held values*: the same agents under ``X+hold`` (a failed feature keeps its last reading) and
  under ``X`` (zeroed).

The last two are per-seed paired contrasts (:class:`sensorppo.analysis.recipes.SeedRecipe`): each seed's
retention under one condition minus under the other, each over that seed's own median under ``none``,
summarised by the median over seeds, resampled with the seeds' one draw. Beside it the tables keep the
pooled-median retentions and their difference (the ratio of pooled medians, which mixes the seeds'
composition with the loss).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd

from sensorppo.analysis import effects
from sensorppo.analysis.claims_core import Case, Claim, _cell_ranks, _conditions, _encoders, _envs, _matched, _measure
from sensorppo.analysis.conditions import split_unannounced
from sensorppo.analysis.effects import ratio
from sensorppo.analysis.names import FULL, condition_order, encoder_label
from sensorppo.analysis.recipes import SeedRecipe, measure
from sensorppo.analysis.verdicts import ABOVE

KEY_TRANSFORMER_EACH, KEY_MLP_EACH = "transformer-vs-each", "mlp-vs-each"
KEY_MASK, KEY_HOLD = "mask-input", "hold-vs-zero"
TITLE_TRANSFORMER_EACH = "Transformer against each other encoder under partial observability"
TITLE_MLP_EACH = "MLP against each other encoder under full observability"
TITLE_MASK = "Hiding the failures (mask bits fed as all ones) raises the return"
TITLE_HOLD = "Holding a failed reading instead of zeroing it raises the return"
HOLD = "+hold"


def check_against_each(rs: effects.Resampler, target: str, cond: str) -> Claim:
    """Per env and other encoder: ``target``'s median minus that encoder's, under ``cond``."""
    t = encoder_label(target)
    cases = []
    for env in _envs(rs):
        encs = _encoders(rs, env, cond)
        if target not in encs:
            continue
        spec = _matched(rs, env, encs, cond)
        for other in [k for k in spec if k != t]:
            pair = {t: spec[t], other: spec[other]}
            eff = _measure(rs, pair, lambda v, o=other: v[t] - v[o], f"{t} median − {other} median", 0.0, ABOVE,
                           contrast=(t, other))
            cases.append(Case(f"{env}: {t} − {other}", eff, _cell_ranks(rs, spec)))
    full = cond == FULL
    return Claim(
        (TITLE_MLP_EACH if full else TITLE_TRANSFORMER_EACH + f" (partial: {cond})"),
        f"per env and other encoder, the effect is the {t}'s median minus that encoder's (one encoder at a "
        "time, unlike the best other, which is chosen anew in each resample); above 0 = ahead of it.",
        tuple(cases), 1.0, needs=f"runs of the {t} and another encoder trained and evaluated under {cond}",
        key=KEY_MLP_EACH if full else KEY_TRANSFORMER_EACH, condition=cond)


def _retention_pair(v: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Each seed's retention under the condition and under the baseline (over its own median under none)."""
    return ratio(v["condition"], v["none"]), ratio(v["baseline"], v["none"])


def _per_seed_difference(v: Mapping[str, np.ndarray]) -> np.ndarray:
    x, y = _retention_pair(v)
    return x - y


def paired_conditions(rs: effects.Resampler, kind: str) -> list[tuple[tuple, str, str]]:
    """((env, encoder, trained), condition, baseline) for every agent set evaluated under a ``kind``
    ("unannounced" or "hold") condition, under its baseline and under none."""
    out = []
    groups: dict[tuple, set[str]] = {}
    for env, enc, trained, evaluated in rs.keys():
        groups.setdefault((env, enc, trained), set()).add(str(evaluated))
    for agents, labels in groups.items():
        if FULL not in labels:
            continue
        for cond in condition_order(labels):
            if kind == "unannounced":
                try:
                    base, unannounced = split_unannounced(cond)
                except ValueError:
                    continue
                if not unannounced:
                    continue
            else:
                if not cond.endswith(HOLD):
                    continue
                base = cond[: -len(HOLD)]
            if base in labels:
                out.append((agents, cond, base))
    return out


def _paired_claim(rs: effects.Resampler, kind: str) -> Claim:
    cases = []
    for (env, enc, trained), cond, base in paired_conditions(rs, kind):
        keys = {"condition": (env, enc, trained, cond), "baseline": (env, enc, trained, base),
                "none": (env, enc, trained, FULL)}
        recipe = SeedRecipe(tuple(keys.items()), _per_seed_difference, _retention_pair)
        label = encoder_label(enc)
        eff = measure(rs, recipe, f"{label}: median over seeds of (retention {cond} − retention {base})", 0.0,
                      ABOVE, digits=3)
        cases.append(Case(f"{env} {label} trained under {trained}: {cond} vs {base}", eff))
    if kind == "unannounced":
        return Claim(TITLE_MASK, "for agents evaluated under X and X+unannounced (and under none), the effect is "
                     "the median over seeds of each seed's retention under X+unannounced minus under X, each "
                     "retention over that seed's own median under none; above 0 = the agents do better told "
                     "nothing failed (the 0 bits themselves hurt them).", tuple(cases), 1.0,
                     needs="agents evaluated under none, X and X+unannounced", key=KEY_MASK)
    return Claim(TITLE_HOLD, "for agents evaluated under X and X+hold (and under none), the effect is the median "
                 "over seeds of each seed's retention under X+hold minus under X (zeroed), each over that seed's "
                 "own median under none; above 0 = holding the last reading keeps more return than zeroing.",
                 tuple(cases), 1.0, needs="agents evaluated under none, X and X+hold", key=KEY_HOLD)


def check_mask_input(rs: effects.Resampler) -> Claim:
    """Per agent set: the per-seed retention under X+unannounced minus under X, median over seeds."""
    return _paired_claim(rs, "unannounced")


def check_hold(rs: effects.Resampler) -> Claim:
    """Per agent set: the per-seed retention under X+hold minus under X, median over seeds."""
    return _paired_claim(rs, "hold")


def extra_claims(rs: effects.Resampler) -> list[Claim]:
    """The report's own questions: against each other encoder, mask input, zeros or held values."""
    out = [check_against_each(rs, "transformer", c) for c in _conditions(rs)]
    out += [check_against_each(rs, "mlp", FULL), check_mask_input(rs), check_hold(rs)]
    return out


PAIRED_COLUMNS = ["env", "encoder", "trained", "condition", "baseline", "retention_condition", "retention_baseline",
                  "pooled_difference", "pooled_low", "pooled_high", "estimate", "low", "high", "p", "p_adjusted",
                  "verdict", "permutation_p", "detectable", "seeds_higher", "n_seeds", "stability", "resolution"]


def paired_table(claim: Claim, rs: effects.Resampler) -> pd.DataFrame:
    """A mask-input or hold table from its claim: per agent set, the pooled-median retentions under both
    conditions and their difference with its interval (the same bootstrap, paired), beside the judged
    per-seed effect (median over seeds of the per-seed differences) with its raw and adjusted p, verdict,
    permutation p, detectable effect, the seeds whose own retention is higher under the condition, and
    leave-one-seed-out stability."""
    rows = []
    kind = "unannounced" if claim.key == KEY_MASK else "hold"
    for case, ((env, enc, trained), cond, base) in zip(claim.cases, paired_conditions(rs, kind), strict=True):
        cells = {k: rs.stat(key) for k, key in (("c", (env, enc, trained, cond)), ("b", (env, enc, trained, base)),
                                                ("f", (env, enc, trained, FULL)))}
        pooled = effects.effect(cells, lambda v: ratio(v["c"], v["f"]) - ratio(v["b"], v["f"]), "", 0.0, ABOVE)
        e = case.effect
        _, d = e.recipe.per_seed(rs)
        rows.append({"env": env, "encoder": enc, "trained": trained, "condition": cond, "baseline": base,
                     "retention_condition": float(ratio(cells["c"].point, cells["f"].point)),
                     "retention_baseline": float(ratio(cells["b"].point, cells["f"].point)),
                     "pooled_difference": pooled.estimate, "pooled_low": pooled.low, "pooled_high": pooled.high,
                     "estimate": e.estimate, "low": e.low, "high": e.high, "p": e.p, "p_adjusted": e.p_adjusted,
                     "verdict": e.verdict, "permutation_p": e.permutation.p if e.permutation else np.nan,
                     "detectable": e.detectable, "seeds_higher": int(np.sum(d > 0)), "n_seeds": int(d.size),
                     "stability": e.stability.format() if e.stability else "", "resolution": e.resolution})
    return pd.DataFrame(rows, columns=PAIRED_COLUMNS)
