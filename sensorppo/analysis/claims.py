"""The numbers the report shows: evaluation summary, retention, probability of improvement, and the
paper's empirical claims checked one by one on the evaluation tables present.

Each check returns a :class:`Claim` whose verdict is "holds", "does not hold" or "not enough data",
with the paper's words, what exactly was checked, and the numbers behind it. Settings: "full" = trained
and evaluated under failure condition "none"; "partial X" = trained and evaluated under condition X (any
X other than "none"). Every comparison in every claim uses one rule, :func:`beats`: A beats B when A's
stratified-over-seeds 95% CI lies entirely above B's; otherwise they are tied. docs/statistics.md has
the definitions.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import pandas as pd

from sensorppo.analysis import stats
from sensorppo.analysis.names import FULL, condition_order, encoder_label, encoder_order, env_order

CELL = ["env", "encoder", "train_failure", "eval_failure"]
RETENTION_COLUMNS = ["env", "encoder", "condition", "trained", "estimate", "low", "high", "method",
                     "n_seeds_partial", "n_seeds_full"]
HOLDS, FAILS, NO_DATA = "holds", "does not hold", "not enough data"
VERDICTS = (HOLDS, FAILS, NO_DATA)
# "frequently" / "more often" / "most" in the paper: at least this fraction of the cases checked.
OFTEN = 0.5
# The paper's models that carry memory in a latent state, and the paper's models that do not. LSTM,
# Mamba and LinOSS (not in the paper) belong to neither group of the tail claim.
LATENT_MEMORY = ("gru", "lru", "gtrxl")
NON_LATENT = ("mlp", "transformer", "units")
HARDEST_ENV, CHEETAH = "Ant", "HalfCheetah"

TITLE_TRANSFORMER = "Transformer scores the highest median on every env under partial observability"
TITLE_MLP_FULL = "MLP frequently achieves the highest returns under full observability"
TITLE_CHEETAH = "Transformer is strongest on HalfCheetah under full observability"
TITLE_ALL_LOSE = "Every encoder loses return under partial observability"
TITLE_UNITS = "UniTS underperforms across all settings"
TITLE_MLP_DROP = "MLP has the largest drop under partial observability on average"
TITLE_TAILS = "Latent-memory models (GRU, LRU, GTrXL) have heavier low-return tails under partial observability"
TITLE_ANT = "Ant is the hardest env under partial observability"
TITLES = (TITLE_TRANSFORMER, TITLE_MLP_FULL, TITLE_CHEETAH, TITLE_ALL_LOSE, TITLE_UNITS, TITLE_MLP_DROP,
          TITLE_TAILS, TITLE_ANT)

QUOTE_TRANSFORMER = ("The Transformer policy, on the other hand, proves to be the most robust of all models "
                     "under partial observability, scoring the highest evaluation medians across all "
                     "environments and maintaining relatively stable performance.")
QUOTE_MLP_FULL = ("The MLP frequently achieves the highest returns under full observability, benefiting "
                  "from its architectural simplicity and straightforward feature transformations.")
QUOTE_CHEETAH = ("On HalfCheetah, multiple sequence models are competitive: the Transformer achieves the "
                 "strongest performance, and simpler recurrent models like the GRU and LRU also perform "
                 "well")
QUOTE_ALL_LOSE = ("Under the partial observability induced by the sensor failure model, all agents exhibit "
                  "reduced performance relative to the fully observed setting")
QUOTE_UNITS = "A notable exception among the sequence models is UniTS, which underperforms across all settings."
QUOTE_MLP_DROP = ("Without temporal context, the MLP experiences the most significant drops in performance "
                  "on average, particularly in Hopper and Walker2d")
QUOTE_TAILS = ("Agents that rely on memory primarily through latent recurrence -- whether implemented via "
               "RNNs, state space dynamics, or the gated recurrent attention mechanisms seen in GTrXL -- "
               "also demonstrate a substantial lack of robustness. In very few settings, these latent-memory "
               "models do outperform the MLP by a small margin, [...] but more often they exhibit noticeably "
               "heavier low-return tails.")
QUOTE_ANT = ("Of the tasks evaluated, Ant proves comparatively challenging under partial observability, and "
             "most sequence-based agents do not consistently translate memory over the high-dimensional "
             "state into improved returns.")

# An encoder's place among the encoders of one env, by the tie rule.
BEST, TIED_BEST, BELOW_BEST = "best", "tied for best", "below the best"

Interval = tuple[float, float]


@dataclass(frozen=True)
class Claim:
    """One checked claim: its verdict, the paper's words, what exactly was checked, the evidence table."""

    title: str
    verdict: str
    definition: str
    detail: str = ""
    evidence: pd.DataFrame | None = None
    quote: str = ""


# ------------------------------------------------------------------------------------------- tie rule


TIE_RULE = "A beats B when A's stratified-over-seeds 95% CI lies entirely above B's; otherwise tied."


def beats(a: Interval, b: Interval) -> bool:
    """The one comparison rule of every claim: A beats B when A's CI lies entirely above B's.

    ``a`` and ``b`` are (low, high) bounds of stratified-over-seeds 95% CIs. Anything else (overlap,
    touching bounds) is a tie. An undefined (NaN) bound never beats and is never beaten.
    """
    return bool(a[0] > b[1])


def compare(a: Interval, b: Interval) -> str:
    """"above", "tied" or "below": A against B by :func:`beats`."""
    return "above" if beats(a, b) else ("below" if beats(b, a) else "tied")


def place(cis: Mapping[str, Interval], target: str) -> str:
    """``target``'s place among ``cis`` (name -> CI, at least two): best (beats every other), tied for
    best (no other beats it), or below the best (some other beats it)."""
    others = [ci for name, ci in cis.items() if name != target]
    if target not in cis or not others:
        raise ValueError(f"place needs {target!r} and at least one other in {sorted(cis)}")
    if any(beats(ci, cis[target]) for ci in others):
        return BELOW_BEST
    return BEST if all(beats(cis[target], ci) for ci in others) else TIED_BEST


def _median_ci(row: pd.Series) -> Interval:
    return float(row["median_strat_low"]), float(row["median_strat_high"])


def _median_cis(cell: pd.DataFrame) -> dict[str, Interval]:
    """Encoder -> stratified CI of the median, for a summary slice indexed by encoder."""
    return {enc: _median_ci(row) for enc, row in cell.iterrows()}


def _defined(ci: Interval) -> bool:
    return bool(np.all(np.isfinite(ci)))


# ------------------------------------------------------------------------------------------ helpers


def partial_conditions(df: pd.DataFrame) -> list[str]:
    """Failure conditions other than "none" under which some agent was trained and evaluated."""
    matched = df[df["train_failure"] == df["eval_failure"]]
    return [c for c in condition_order(matched["eval_failure"]) if c != FULL]


def setting(summary: pd.DataFrame, condition: str) -> pd.DataFrame:
    """Summary rows of agents trained and evaluated under ``condition``."""
    return summary[(summary["train_failure"] == condition) & (summary["eval_failure"] == condition)]


def _env_base(env: str) -> str:
    """"Ant" for "Ant-v4": the task, whatever the version."""
    return str(env).split("-")[0]


def _med(row: pd.Series) -> str:
    return f"{row['median']:.1f} [{row['median_strat_low']:.1f}, {row['median_strat_high']:.1f}]"


def _fmt(est: float, low: float, high: float, digits: int = 3) -> str:
    return f"{est:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def _matched_retention(retention: pd.DataFrame, cond: str) -> pd.DataFrame:
    """Retention rows of agents trained and evaluated under ``cond``."""
    return retention[(retention["condition"] == cond) & (retention["trained"] == "matched")]


def _yes(flag: bool) -> str:
    return "yes" if flag else "no"


def _verdict(results: list[bool]) -> str:
    return NO_DATA if not results else (HOLDS if all(results) else FAILS)


def _often(hits: int, total: int) -> str:
    """The verdict of a "frequently" claim: holds when ``hits`` is at least OFTEN of ``total``."""
    return NO_DATA if total == 0 else (HOLDS if hits >= OFTEN * total else FAILS)


def _needed(total: int) -> int:
    return math.ceil(OFTEN * total)


def _suffix(cond: str) -> str:
    return f" (partial: {cond})"


def _skipped(envs: list[str], what: str) -> str:
    return f" Skipped envs ({what}): {', '.join(envs)}." if envs else ""



# -------------------------------------------------------------------------------------------- tables


def _seed_groups(df: pd.DataFrame) -> list[np.ndarray]:
    """The returns in ``df``, one array per seed (run, seed)."""
    return [g["return"].to_numpy(float) for _, g in df.groupby(["run", "seed"])]


def evaluation_summary(eval_df: pd.DataFrame, n_resamples: int = 2000, seed: int = 0) -> pd.DataFrame:
    """Per env x encoder x train condition x eval condition: pooled median CI, stratified median, IQM,
    mean and tail-ratio (P10 / median) CIs, seeds and episodes. Method labels are in the ``*_method``
    columns."""
    rows = []
    for key, cell in eval_df.groupby(CELL, sort=False):
        groups = _seed_groups(cell)
        pooled = stats.median_ci_pooled(groups, n_resamples=n_resamples, seed=seed)
        row = dict(zip(CELL, key, strict=True))
        row.update(median=pooled.estimate, median_low=pooled.low, median_high=pooled.high,
                   median_method=pooled.method)
        for name in stats.STATISTICS:
            est = stats.stratified_bootstrap_ci(groups, name, n_resamples=n_resamples, seed=seed)
            prefix = "median_strat" if name == "median" else name
            if name != "median":
                row[name] = est.estimate
            row.update({f"{prefix}_low": est.low, f"{prefix}_high": est.high, f"{prefix}_method": est.method})
        tail = stats.stratified_bootstrap_ci(groups, "tail", n_resamples=n_resamples, seed=seed)
        row.update(tail=tail.estimate, tail_low=tail.low, tail_high=tail.high, tail_method=tail.method,
                   n_seeds=pooled.n_seeds, n_episodes=pooled.n_episodes)
        rows.append(row)
    return _sorted(pd.DataFrame(rows))


def _sorted(df: pd.DataFrame) -> pd.DataFrame:
    """Rows in the figures' order: env, train condition, eval condition, encoder."""
    if df.empty:
        return df
    ranks = {"env": env_order, "encoder": encoder_order, "train_failure": condition_order,
             "eval_failure": condition_order, "condition": condition_order}
    keys = [k for k in ("env", "train_failure", "eval_failure", "condition", "encoder") if k in df.columns]
    order = {k: {v: i for i, v in enumerate(ranks[k](df[k]))} for k in keys}
    return df.sort_values(keys, key=lambda col: col.map(order[col.name])).reset_index(drop=True)


def retention_table(eval_df: pd.DataFrame, n_resamples: int = 2000, seed: int = 0) -> pd.DataFrame:
    """Retention of the median, partial / full, per env x encoder x partial condition.

    ``trained`` says which agents give the partial returns: ``matched`` = trained and evaluated under the
    partial condition (what the paper compares); ``full`` = trained under full observability, evaluated
    under the partial condition. The full returns are always trained and evaluated under "none".
    """
    rows = []
    for (env, enc), g in eval_df.groupby(["env", "encoder"], sort=False):
        full = g[(g["train_failure"] == FULL) & (g["eval_failure"] == FULL)]
        if full.empty:
            continue
        for cond in partial_conditions(g):
            for trained, part in (("matched", g[(g["train_failure"] == cond) & (g["eval_failure"] == cond)]),
                                  ("full", g[(g["train_failure"] == FULL) & (g["eval_failure"] == cond)])):
                if part.empty:
                    continue
                est = stats.retention(_seed_groups(part), _seed_groups(full), n_resamples=n_resamples,
                                      seed=seed)
                rows.append({"env": env, "encoder": enc, "condition": cond, "trained": trained,
                             "estimate": est.estimate, "low": est.low, "high": est.high, "method": est.method,
                             "n_seeds_partial": est.n_seeds[0], "n_seeds_full": est.n_seeds[1]})
    return _sorted(pd.DataFrame(rows, columns=RETENTION_COLUMNS))


# -------------------------------------------------------------------------------------------- checks


def _places(cell: pd.DataFrame, target: str) -> tuple[str, str]:
    """``target``'s place in an env's summary slice (indexed by encoder) and the strongest other encoder
    (highest pooled median)."""
    return place(_median_cis(cell), target), str(cell.drop(index=target)["median"].idxmax())


def check_transformer_best(summary: pd.DataFrame, cond: str) -> Claim:
    """Under ``cond``, on every env the Transformer beats every other encoder."""
    rows, ok, skipped = [], [], []
    part = setting(summary, cond)
    for env in env_order(summary["env"]):
        cell = part[part["env"] == env].set_index("encoder")
        if "transformer" not in cell.index or len(cell) < 2:
            skipped.append(env)
            continue
        where, runner_up = _places(cell, "transformer")
        ok.append(where == BEST)
        rows.append({"env": env, "Transformer median [CI]": _med(cell.loc["transformer"]),
                     "runner-up": encoder_label(runner_up), "its median [CI]": _med(cell.loc[runner_up]),
                     "Transformer is": where})
    return Claim(
        TITLE_TRANSFORMER + _suffix(cond), _verdict(ok),
        "on every env with a Transformer and at least one other encoder trained and evaluated under this "
        "condition, the Transformer beats every other encoder (tie rule): a tie with the runner-up does not "
        "make it 'the most robust of all models'.",
        _skipped(skipped, "no Transformer or no other encoder").strip(), pd.DataFrame(rows), QUOTE_TRANSFORMER)


def check_mlp_full(summary: pd.DataFrame) -> Claim:
    """Under full observability, the MLP is best or tied for best on at least OFTEN of the envs."""
    rows, hits, skipped = [], [], []
    full = setting(summary, FULL)
    for env in env_order(summary["env"]):
        cell = full[full["env"] == env].set_index("encoder")
        if "mlp" not in cell.index or len(cell) < 2:
            skipped.append(env)
            continue
        where, strongest = _places(cell, "mlp")
        hits.append(where != BELOW_BEST)
        rows.append({"env": env, "MLP median [CI]": _med(cell.loc["mlp"]),
                     "strongest other": encoder_label(strongest),
                     "its median [CI]": _med(cell.loc[strongest]), "MLP is": where})
    detail = (f"MLP best or tied for best on {sum(hits)} of {len(hits)} envs; 'frequently' needs "
              f"{_needed(len(hits))}." if hits else "")
    return Claim(
        TITLE_MLP_FULL, _often(sum(hits), len(hits)),
        f"'frequently' = on at least {OFTEN:.0%} of the envs with an MLP and at least one other encoder "
        "under full observability, the MLP is best or tied for best: no other encoder beats it (tie rule).",
        (detail + _skipped(skipped, "no MLP or no other encoder")).strip(), pd.DataFrame(rows), QUOTE_MLP_FULL)


def check_transformer_cheetah(summary: pd.DataFrame) -> Claim:
    """Under full observability on HalfCheetah, no encoder beats the Transformer."""
    full = setting(summary, FULL)
    envs = [e for e in env_order(full["env"]) if _env_base(e) == CHEETAH]
    rows, ok = [], []
    for env in envs:
        cell = full[full["env"] == env].set_index("encoder")
        if "transformer" not in cell.index or len(cell) < 2:
            continue
        where = place(_median_cis(cell), "transformer")
        ok.append(where != BELOW_BEST)
        tr = _median_ci(cell.loc["transformer"])
        for enc in cell.index.drop("transformer"):
            rows.append({"env": env, "Transformer median [CI]": _med(cell.loc["transformer"]),
                         "other": encoder_label(enc), "its median [CI]": _med(cell.loc[enc]),
                         "Transformer vs other": compare(tr, _median_ci(cell.loc[enc])),
                         "Transformer is": where})
    return Claim(
        TITLE_CHEETAH, _verdict(ok),
        "under full observability on HalfCheetah, with a Transformer and at least one other encoder, the "
        "Transformer is best or tied for best: no other encoder beats it (tie rule). Ties count because the "
        "paper calls several sequence models competitive there.",
        "" if ok else "Needs a Transformer and another encoder on HalfCheetah under full observability.",
        pd.DataFrame(rows), QUOTE_CHEETAH)


def check_all_lose(summary: pd.DataFrame, retention: pd.DataFrame, cond: str) -> Claim:
    """Every env x encoder: the full-observability median beats the one under ``cond``."""
    rows, ok = [], []
    full, part = setting(summary, FULL), setting(summary, cond)
    ret = _matched_retention(retention, cond)
    for env in env_order(summary["env"]):
        f, p = full[full["env"] == env].set_index("encoder"), part[part["env"] == env].set_index("encoder")
        for enc in [e for e in f.index if e in p.index]:
            loses = beats(_median_ci(f.loc[enc]), _median_ci(p.loc[enc]))
            ok.append(loses)
            r = ret[(ret["env"] == env) & (ret["encoder"] == enc)]
            rows.append({"env": env, "encoder": encoder_label(enc), "full median [CI]": _med(f.loc[enc]),
                         "partial median [CI]": _med(p.loc[enc]),
                         "retention [CI]": _fmt(*r[["estimate", "low", "high"]].iloc[0]) if len(r) else "",
                         "full beats partial": _yes(loses)})
    return Claim(
        TITLE_ALL_LOSE + _suffix(cond), _verdict(ok),
        "for every env x encoder evaluated under both settings, the median under full observability beats "
        "the median under this condition (trained and evaluated there), by the tie rule.",
        "" if ok else "Needs an encoder evaluated under both full observability and this condition.",
        pd.DataFrame(rows), QUOTE_ALL_LOSE)


def check_units(summary: pd.DataFrame) -> Claim:
    """In every setting and env, at least half of the other encoders beat UniTS."""
    rows, ok = [], []
    for cond in [c for c in condition_order(summary["eval_failure"]) if len(setting(summary, c))]:
        sub = setting(summary, cond)
        for env in env_order(sub["env"]):
            cell = sub[sub["env"] == env].set_index("encoder")
            if "units" not in cell.index or len(cell) < 2:
                continue
            units = _median_ci(cell.loc["units"])
            others = cell.drop(index="units")
            beaten_by = [e for e, r in others.iterrows() if beats(_median_ci(r), units)]
            below = len(beaten_by) >= OFTEN * len(others)
            ok.append(below)
            rows.append({"setting": "full" if cond == FULL else f"partial: {cond}", "env": env,
                         "UniTS median [CI]": _med(cell.loc["units"]),
                         "beaten by": ", ".join(map(encoder_label, beaten_by)) or "none",
                         "of others": len(others), "in lower half": _yes(below)})
    return Claim(
        TITLE_UNITS, _verdict(ok),
        "in every setting (full and each partial condition) and env with UniTS and at least one other "
        f"encoder, at least {OFTEN:.0%} of the other encoders beat UniTS (tie rule): it sits in the lower half "
        "of the field.",
        "" if ok else "No UniTS evaluations alongside another encoder.", pd.DataFrame(rows), QUOTE_UNITS)


def _env_groups(eval_df: pd.DataFrame, env: str, encoder: str, cond: str) -> list[np.ndarray]:
    """The returns of ``encoder`` on ``env``, trained and evaluated under ``cond``, one array per seed."""
    return _seed_groups(eval_df[(eval_df["env"] == env) & (eval_df["encoder"] == encoder)
                                & (eval_df["train_failure"] == cond) & (eval_df["eval_failure"] == cond)])


def _mean_retention(eval_df: pd.DataFrame, encoder: str, envs: list[str], cond: str, n_resamples: int,
                    seed: int) -> stats.Estimate:
    """``encoder``'s matched retention under ``cond``, averaged over ``envs``."""
    pairs = [(_env_groups(eval_df, e, encoder, cond), _env_groups(eval_df, e, encoder, FULL)) for e in envs]
    return stats.mean_retention(pairs, n_resamples=n_resamples, seed=seed)


def check_mlp_drop(eval_df: pd.DataFrame, retention: pd.DataFrame, cond: str, n_resamples: int = 2000,
                   seed: int = 0) -> Claim:
    """Every other encoder's mean retention (over the envs shared with the MLP) beats the MLP's."""
    rows, ok = [], []
    ret = _matched_retention(retention, cond)
    ret = ret[np.isfinite(ret["estimate"].astype(float))]
    mlp_envs = set(ret[ret["encoder"] == "mlp"]["env"])
    for enc, g in ret[ret["encoder"] != "mlp"].groupby("encoder"):
        shared = [e for e in env_order(g["env"]) if e in mlp_envs]
        if not shared:
            continue
        m = _mean_retention(eval_df, "mlp", shared, cond, n_resamples, seed)
        o = _mean_retention(eval_df, enc, shared, cond, n_resamples, seed)
        if not (_defined((m.low, m.high)) and _defined((o.low, o.high))):
            continue
        lower = beats((o.low, o.high), (m.low, m.high))
        ok.append(lower)
        rows.append({"encoder": encoder_label(enc), "shared envs": ", ".join(shared),
                     "MLP mean retention [CI]": m.format(3), "encoder mean retention [CI]": o.format(3),
                     "encoder beats MLP": _yes(lower)})
    return Claim(
        TITLE_MLP_DROP + _suffix(cond), _verdict(ok),
        "for every other encoder, its retention of the median (partial / full), averaged over the envs both "
        "it and the MLP were evaluated on, beats the MLP's (tie rule on the stratified CIs of the averages).",
        "" if ok else "Needs the MLP and another encoder with a defined retention on a shared env.",
        pd.DataFrame(rows), QUOTE_MLP_DROP)


def _tail_ci(row: pd.Series) -> Interval:
    return float(row["tail_low"]), float(row["tail_high"])


def check_tails(summary: pd.DataFrame, cond: str) -> Claim:
    """Latent-memory encoders have noticeably heavier low-return tails than the others in at least OFTEN
    of the (env, latent-memory encoder, other encoder) pairs."""
    rows, hits, undefined = [], [], []
    part = setting(summary, cond)
    for env in env_order(part["env"]):
        cell = part[part["env"] == env].set_index("encoder")
        for lat in [e for e in LATENT_MEMORY if e in cell.index]:
            for other in [e for e in NON_LATENT if e in cell.index]:
                a, b = _tail_ci(cell.loc[lat]), _tail_ci(cell.loc[other])
                if not (_defined(a) and _defined(b)):
                    undefined.append(f"{env} {encoder_label(lat)} vs {encoder_label(other)}")
                    continue
                heavier = beats(b, a)  # a higher P10 / median is a lighter tail
                hits.append(heavier)
                rows.append({"env": env, "latent-memory": encoder_label(lat),
                             "its tail ratio [CI]": _fmt(cell.loc[lat, "tail"], *a),
                             "other": encoder_label(other),
                             "other's tail ratio [CI]": _fmt(cell.loc[other, "tail"], *b),
                             "heavier tail": _yes(heavier)})
    detail = (f"Noticeably heavier in {sum(hits)} of {len(hits)} pairs; 'more often' needs "
              f"{_needed(len(hits))}." if hits else "Needs a GRU, LRU or GTrXL beside an MLP, Transformer or "
              "UniTS on one env.")
    if undefined:
        detail += f" Left out (a median not positive, ratio undefined): {'; '.join(undefined)}."
    return Claim(
        TITLE_TAILS + _suffix(cond), _often(sum(hits), len(hits)),
        "tail ratio = 10th percentile / median of the pooled episodes (lower = heavier low-return tail), with "
        "its stratified CI. For each env, each latent-memory model (GRU, LRU, GTrXL) and each other paper "
        "model (MLP, Transformer, UniTS) present, the latent model's tail is noticeably heavier when the "
        f"other's tail ratio beats it (tie rule). 'More often' = in at least {OFTEN:.0%} of those pairs.",
        detail, pd.DataFrame(rows), QUOTE_TAILS)


def check_ant_hardest(retention: pd.DataFrame, cond: str) -> Claim:
    """For at least OFTEN of the encoders, every other env's retention beats Ant's."""
    rows, hits = [], []
    ret = _matched_retention(retention, cond)
    ret = ret[np.isfinite(ret["low"].astype(float)) & np.isfinite(ret["high"].astype(float))]
    for enc in encoder_order(ret["encoder"]):
        g = ret[ret["encoder"] == enc].set_index("env")
        ants = [e for e in g.index if _env_base(e) == HARDEST_ENV]
        others = [e for e in g.index if _env_base(e) != HARDEST_ENV]
        if len(ants) != 1 or not others:
            continue
        ant = (float(g.loc[ants[0], "low"]), float(g.loc[ants[0], "high"]))
        easier = [e for e in others if beats((float(g.loc[e, "low"]), float(g.loc[e, "high"])), ant)]
        hardest = len(easier) == len(others)
        hits.append(hardest)
        rows.append({"encoder": encoder_label(enc),
                     "Ant retention [CI]": _fmt(*g.loc[ants[0], ["estimate", "low", "high"]]),
                     "other envs' retention [CI]": "; ".join(
                         f"{e} {_fmt(*g.loc[e, ['estimate', 'low', 'high']])}" for e in env_order(others)),
                     "envs that beat Ant": f"{len(easier)} of {len(others)}", "Ant hardest": _yes(hardest)})
    detail = (f"Ant hardest for {sum(hits)} of {len(hits)} encoders; 'most' needs {_needed(len(hits))}."
              if hits else "Needs an encoder with a defined retention on Ant and on another env.")
    return Claim(
        TITLE_ANT + _suffix(cond), _often(sum(hits), len(hits)),
        "difficulty = the matched retention of the median (partial / full), which compares envs whose "
        "returns have different scales. For an encoder with a defined retention CI on Ant and on at least one "
        "other env, Ant is the hardest when every other env's retention beats Ant's (tie rule). Holds when "
        f"Ant is the hardest for at least {OFTEN:.0%} of those encoders.",
        detail, pd.DataFrame(rows), QUOTE_ANT)


def check_claims(summary: pd.DataFrame, retention: pd.DataFrame, eval_df: pd.DataFrame,
                 n_resamples: int = 2000, seed: int = 0) -> list[Claim]:
    """Every claim; those about partial observability once per partial condition present.

    ``eval_df`` (per-episode returns) feeds the bootstraps a claim needs beyond the tables, with
    ``n_resamples`` and ``seed``.
    """
    if summary.empty:
        return [Claim(t, NO_DATA, "no evaluations") for t in TITLES]
    conds = partial_conditions(summary)
    none = "no agent trained and evaluated under a partial condition"

    def per_condition(title: str, check: Callable[[str], Claim]) -> list[Claim]:
        return [check(c) for c in conds] or [Claim(title, NO_DATA, none)]

    claims = per_condition(TITLE_TRANSFORMER, lambda c: check_transformer_best(summary, c))
    claims += [check_mlp_full(summary), check_transformer_cheetah(summary)]
    claims += per_condition(TITLE_ALL_LOSE, lambda c: check_all_lose(summary, retention, c))
    claims.append(check_units(summary))
    claims += per_condition(TITLE_MLP_DROP,
                            lambda c: check_mlp_drop(eval_df, retention, c, n_resamples, seed))
    claims += per_condition(TITLE_TAILS, lambda c: check_tails(summary, c))
    claims += per_condition(TITLE_ANT, lambda c: check_ant_hardest(retention, c))
    return claims


# ------------------------------------------------------------------------------ probability of improvement


def probability_of_improvement_table(eval_df: pd.DataFrame, summary: pd.DataFrame, n_resamples: int = 2000,
                                     seed: int = 0) -> pd.DataFrame:
    """P(best > other) over seeds for the encoder with the highest pooled median against each other
    encoder, per env and partial condition (trained and evaluated under it)."""
    rows = []
    if summary.empty:
        return pd.DataFrame(rows)
    for cond in partial_conditions(summary):
        part = setting(summary, cond)
        for env in env_order(part["env"]):
            cell = part[part["env"] == env].set_index("encoder")
            if len(cell) < 2:
                continue
            best = cell["median"].idxmax()
            data = eval_df[(eval_df["env"] == env) & (eval_df["train_failure"] == cond)
                           & (eval_df["eval_failure"] == cond)]
            for other in [e for e in cell.index if e != best]:
                est = stats.probability_of_improvement(_groups(data, best), _groups(data, other),
                                                       n_resamples=n_resamples, seed=seed)
                rows.append({"env": env, "condition": cond, "best": encoder_label(best),
                             "other": encoder_label(other), "estimate": est.estimate, "low": est.low,
                             "high": est.high, "method": est.method,
                             "seeds": f"{est.n_seeds[0]}, {est.n_seeds[1]}"})
    return pd.DataFrame(rows)


def _groups(data: pd.DataFrame, encoder: str) -> list[np.ndarray]:
    """The returns of ``encoder`` in ``data``, one array per (run, seed)."""
    d = data[data["encoder"] == encoder]
    return [g["return"].to_numpy(float) for _, g in d.groupby(["run", "seed"])]
