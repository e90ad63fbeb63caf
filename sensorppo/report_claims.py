"""The numbers the report shows: evaluation summary, retention, probability of improvement, and the
paper's empirical claims checked one by one on the evaluation tables present.

Each check returns a :class:`Claim` whose verdict is "holds", "does not hold" or "not enough data",
with its definition and the numbers behind it. Settings: "full" = trained and evaluated under failure
condition "none"; "partial X" = trained and evaluated under condition X (any X other than "none").
Medians are the pooled-episode medians the paper reports; where a claim needs uncertainty ("tied",
"clear") it uses the stratified-over-seeds 95% CI of the median. docs/statistics.md has the definitions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from sensorppo import figures, stats
from sensorppo.figures import condition_order, encoder_label, env_order

FULL = "none"
CELL = ["env", "encoder", "train_failure", "eval_failure"]
RETENTION_COLUMNS = ["env", "encoder", "condition", "trained", "estimate", "low", "high", "method",
                     "n_seeds_partial", "n_seeds_full"]
HOLDS, FAILS, NO_DATA = "holds", "does not hold", "not enough data"
VERDICTS = (HOLDS, FAILS, NO_DATA)

TITLE_TRANSFORMER = "Transformer has the highest median under partial observability on each env"
TITLE_MLP_FULL = "MLP is best or tied under full observability"
TITLE_ALL_LOSE = "Every encoder loses return under partial observability"
TITLE_UNITS = "UniTS underperforms"
TITLE_MLP_DROP = "MLP loses the most under partial observability"


@dataclass(frozen=True)
class Claim:
    """One checked claim: its verdict, what exactly was checked, and the evidence table."""

    title: str
    verdict: str
    definition: str
    detail: str = ""
    evidence: pd.DataFrame | None = None


def partial_conditions(df: pd.DataFrame) -> list[str]:
    """Failure conditions other than "none" under which some agent was trained and evaluated."""
    matched = df[df["train_failure"] == df["eval_failure"]]
    return [c for c in condition_order(matched["eval_failure"]) if c != FULL]


def setting(summary: pd.DataFrame, condition: str) -> pd.DataFrame:
    """Summary rows of agents trained and evaluated under ``condition``."""
    return summary[(summary["train_failure"] == condition) & (summary["eval_failure"] == condition)]


def _med(row: pd.Series, strat: bool = True) -> str:
    low, high = ("median_strat_low", "median_strat_high") if strat else ("median_low", "median_high")
    return f"{row['median']:.1f} [{row[low]:.1f}, {row[high]:.1f}]"


def _overlap(a: pd.Series, b: pd.Series) -> bool:
    return a["median_strat_low"] <= b["median_strat_high"] and b["median_strat_low"] <= a["median_strat_high"]


def _matched_retention(retention: pd.DataFrame, cond: str) -> pd.DataFrame:
    """Retention rows of agents trained and evaluated under ``cond``."""
    return retention[(retention["condition"] == cond) & (retention["trained"] == "matched")]


def _yes(flag: bool) -> str:
    return "yes" if flag else "no"


def _verdict(results: list[bool]) -> str:
    return NO_DATA if not results else (HOLDS if all(results) else FAILS)


def _suffix(cond: str) -> str:
    return f" (partial: {cond})"


def _skipped(envs: list[str], what: str) -> str:
    return f" Skipped envs ({what}): {', '.join(envs)}." if envs else ""


# -------------------------------------------------------------------------------------------- tables


def _seed_groups(df: pd.DataFrame) -> list:
    return [g["return"].to_numpy(float) for _, g in df.groupby(["run", "seed"])]


def evaluation_summary(eval_df: pd.DataFrame, n_resamples: int = 2000, seed: int = 0) -> pd.DataFrame:
    """Per env x encoder x train condition x eval condition: pooled median CI, stratified median, IQM and
    mean CIs, seeds and episodes. Method labels are in the ``*_method`` columns."""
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
        row.update(n_seeds=pooled.n_seeds, n_episodes=pooled.n_episodes)
        rows.append(row)
    return _sorted(pd.DataFrame(rows))


def _sorted(df: pd.DataFrame) -> pd.DataFrame:
    """Rows in the figures' order: env, train condition, eval condition, encoder."""
    if df.empty:
        return df
    ranks = {"env": figures.env_order, "encoder": figures.encoder_order,
             "train_failure": figures.condition_order, "eval_failure": figures.condition_order,
             "condition": figures.condition_order}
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


# -------------------------------------------------------------------------------------------- report


# -------------------------------------------------------------------------------------------- checks


def check_transformer_best(summary: pd.DataFrame, cond: str) -> Claim:
    rows, ok, skipped = [], [], []
    part = setting(summary, cond)
    for env in env_order(summary["env"]):
        cell = part[part["env"] == env].set_index("encoder")
        if "transformer" not in cell.index or len(cell) < 2:
            skipped.append(env)
            continue
        tr, others = cell.loc["transformer"], cell.drop(index="transformer")
        best = others["median"].idxmax()
        holds = bool(tr["median"] > others.loc[best, "median"])
        ok.append(holds)
        rows.append({"env": env, "Transformer median [CI]": _med(tr), "best other": encoder_label(best),
                     "its median [CI]": _med(others.loc[best]), "holds": _yes(holds),
                     "CIs apart": _yes(bool(tr["median_strat_low"] > others.loc[best, "median_strat_high"]))})
    return Claim(
        TITLE_TRANSFORMER + _suffix(cond), _verdict(ok),
        "on every env with a Transformer and at least one other encoder under this condition, the "
        "Transformer's pooled median is strictly the highest. 'CIs apart' adds whether its stratified CI "
        "lies above the runner-up's.",
        _skipped(skipped, "no Transformer or no other encoder").strip(), pd.DataFrame(rows))


def check_mlp_full(summary: pd.DataFrame) -> Claim:
    rows, ok, skipped = [], [], []
    full = setting(summary, FULL)
    for env in env_order(summary["env"]):
        cell = full[full["env"] == env].set_index("encoder")
        if "mlp" not in cell.index or len(cell) < 2:
            skipped.append(env)
            continue
        best = cell["median"].idxmax()
        mlp = cell.loc["mlp"]
        status = "best" if best == "mlp" else ("tied" if _overlap(mlp, cell.loc[best]) else "worse")
        ok.append(status != "worse")
        rows.append({"env": env, "MLP median [CI]": _med(mlp), "best encoder": encoder_label(best),
                     "best median [CI]": _med(cell.loc[best]), "MLP is": status})
    return Claim(
        TITLE_MLP_FULL, _verdict(ok),
        "on every env with an MLP and at least one other encoder under full observability, the MLP has the "
        "highest pooled median, or is tied with the best: the stratified-over-seeds 95% CIs of the two "
        "medians overlap.",
        _skipped(skipped, "no MLP or no other encoder").strip(), pd.DataFrame(rows))


def check_all_lose(summary: pd.DataFrame, retention: pd.DataFrame, cond: str) -> Claim:
    rows, ok = [], []
    full, part = setting(summary, FULL), setting(summary, cond)
    ret = _matched_retention(retention, cond)
    for env in env_order(summary["env"]):
        f, p = full[full["env"] == env].set_index("encoder"), part[part["env"] == env].set_index("encoder")
        for enc in [e for e in f.index if e in p.index]:
            loses = bool(p.loc[enc, "median"] < f.loc[enc, "median"])
            ok.append(loses)
            r = ret[(ret["env"] == env) & (ret["encoder"] == enc)]
            rows.append({"env": env, "encoder": encoder_label(enc),
                         "full median": round(f.loc[enc, "median"], 1),
                         "partial median": round(p.loc[enc, "median"], 1),
                         "retention [CI]": (f"{r['estimate'].iloc[0]:.3f} [{r['low'].iloc[0]:.3f}, "
                                            f"{r['high'].iloc[0]:.3f}]") if len(r) else "",
                         "loses": _yes(loses), "CI below 1": _yes(bool(len(r) and r["high"].iloc[0] < 1.0))})
    return Claim(
        TITLE_ALL_LOSE + _suffix(cond), _verdict(ok),
        "for every env x encoder evaluated under both settings, the pooled median under the partial "
        "condition (trained and evaluated there) is below the one under full observability. 'CI below 1' "
        "adds whether the retention CI (stratified over seeds) excludes 1.",
        "" if ok else "Needs an encoder evaluated under both full observability and this condition.",
        pd.DataFrame(rows))


def check_units(summary: pd.DataFrame) -> Claim:
    rows, ok = [], []
    for cond in [c for c in condition_order(summary["eval_failure"]) if len(setting(summary, c))]:
        sub = setting(summary, cond)
        for env in env_order(sub["env"]):
            cell = sub[sub["env"] == env].set_index("encoder")
            if "units" not in cell.index or len(cell) < 2:
                continue
            others = float(np.median(cell.drop(index="units")["median"]))
            below = bool(cell.loc["units", "median"] < others)
            ok.append(below)
            rows.append({"setting": "full" if cond == FULL else f"partial: {cond}", "env": env,
                         "UniTS median [CI]": _med(cell.loc["units"]),
                         "median of other encoders' medians": round(others, 1), "below": _yes(below)})
    return Claim(
        TITLE_UNITS, _verdict(ok),
        "in every setting (full and each partial condition) and env with UniTS and at least one other "
        "encoder, UniTS's pooled median is below the median of the other encoders' pooled medians.",
        "" if ok else "No UniTS evaluations alongside another encoder.", pd.DataFrame(rows))


def check_mlp_drop(retention: pd.DataFrame, cond: str) -> Claim:
    rows, ok = [], []
    ret = _matched_retention(retention, cond)
    ret = ret[np.isfinite(ret["estimate"].astype(float))]
    mlp = ret[ret["encoder"] == "mlp"].set_index("env")["estimate"]
    for enc, g in ret[ret["encoder"] != "mlp"].groupby("encoder"):
        shared = [e for e in g["env"] if e in mlp.index]
        if not shared:
            continue
        other = g.set_index("env").loc[shared, "estimate"].mean()
        lower = bool(mlp.loc[shared].mean() < other)
        ok.append(lower)
        rows.append({"encoder": encoder_label(enc), "shared envs": len(shared),
                     "MLP mean retention": round(float(mlp.loc[shared].mean()), 3),
                     "encoder mean retention": round(float(other), 3), "MLP lower": _yes(lower)})
    return Claim(
        TITLE_MLP_DROP + _suffix(cond), _verdict(ok),
        "for every other encoder, the MLP's retention of the median (partial / full), averaged over the "
        "envs both were evaluated on, is lower than that encoder's.",
        "" if ok else "Needs the MLP and another encoder with a defined retention on a shared env.",
        pd.DataFrame(rows))


def check_claims(summary: pd.DataFrame, retention: pd.DataFrame) -> list[Claim]:
    """Every claim; those about partial observability once per partial condition present."""
    if summary.empty:
        return [Claim(t, NO_DATA, "no evaluations") for t in
                (TITLE_TRANSFORMER, TITLE_MLP_FULL, TITLE_ALL_LOSE, TITLE_UNITS, TITLE_MLP_DROP)]
    conds = partial_conditions(summary)
    none = "no agent trained and evaluated under a partial condition"
    claims = [check_transformer_best(summary, c) for c in conds] or [Claim(TITLE_TRANSFORMER, NO_DATA, none)]
    claims.append(check_mlp_full(summary))
    claims += [check_all_lose(summary, retention, c) for c in conds] or [Claim(TITLE_ALL_LOSE, NO_DATA, none)]
    claims.append(check_units(summary))
    claims += [check_mlp_drop(retention, c) for c in conds] or [Claim(TITLE_MLP_DROP, NO_DATA, none)]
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
