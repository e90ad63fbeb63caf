"""The report's tables from per-episode evaluation rows: evaluation summary, retention, probability of
improvement; the cells' bootstrap shared with the claims; and the pooling guard.

Settings: "full" = trained and evaluated under failure condition "none"; "partial X" = trained and
evaluated under condition X. A seed is identified by (run directory, seed number). docs/statistics.md has
the definitions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from sensorppo.analysis import effects, stats
from sensorppo.analysis.conditions import split_unannounced
from sensorppo.analysis.names import FULL, condition_order, encoder_label, encoder_order, env_order
from sensorppo.analysis.verdicts import ABOVE, BELOW

CELL = ["env", "encoder", "train_failure", "eval_failure"]
# One trained policy: the same key found in two run directories would pool one seed twice.
AGENT_SEED = ["env", "encoder", "train_failure", "seed"]
RETENTION_COLUMNS = ["env", "encoder", "condition", "trained", "estimate", "low", "high", "method",
                     "n_seeds_partial", "n_seeds_full"]
MASK_INPUT_COLUMNS = ["env", "encoder", "trained", "condition", "announced", "retention_announced",
                      "retention_unannounced", "estimate", "low", "high", "detectable", "verdict",
                      "seeds_hiding_helped", "n_seeds"]
MASK_INPUT_METHOD = ("retention unannounced − retention announced (both over the same full-observability cell), "
                     "stratified bootstrap over seeds, paired (the same agents in both), percentile 95%; verdict "
                     "against 0 for 'hiding the failures raises the return'")
RETENTION_METHOD = ("retention of median (partial / full), stratified bootstrap over seeds (each cell's seeds "
                    "drawn with replacement; cells of the same seeds drawn alike, i.e. paired), percentile 95%")


def partial_conditions(df: pd.DataFrame) -> list[str]:
    """Failure conditions other than "none" under which some agent was trained and evaluated."""
    matched = df[df["train_failure"] == df["eval_failure"]]
    return [c for c in condition_order(matched["eval_failure"]) if c != FULL]


def setting(summary: pd.DataFrame, condition: str) -> pd.DataFrame:
    """Rows of agents trained and evaluated under ``condition``."""
    return summary[(summary["train_failure"] == condition) & (summary["eval_failure"] == condition)]


def seed_groups(df: pd.DataFrame) -> list[np.ndarray]:
    """The returns in ``df``, one array per seed (run, seed)."""
    return [g["return"].to_numpy(float) for _, g in df.groupby(["run", "seed"])]


# ------------------------------------------------------------------------------------------ pooling


def duplicate_seeds(eval_df: pd.DataFrame) -> list[str]:
    """One line per (env, encoder, training condition, seed) found in more than one run directory."""
    if eval_df.empty:
        return []
    runs = eval_df.groupby(AGENT_SEED, sort=True)["run"].unique()
    return [f"{env} {encoder} trained under {cond}, seed {seed}: in {' and '.join(sorted(map(str, where)))}"
            for (env, encoder, cond, seed), where in runs.items() if len(where) > 1]


def check_pooling(eval_df: pd.DataFrame) -> None:
    """Refuse to pool one seed twice: ValueError naming the run directories that share a seed."""
    dups = duplicate_seeds(eval_df)
    if dups:
        raise ValueError("the same seed of one agent is in two run directories, so it would count twice: "
                         + "; ".join(dups) + ". Move one copy out of the report's tree or give it other seeds")


def cell_resampler(eval_df: pd.DataFrame, n_resamples: int = 2000, seed: int = 0) -> effects.Resampler:
    """The one bootstrap of every cell in ``eval_df`` (:class:`sensorppo.analysis.effects.Resampler`)."""
    cells = {}
    for key, cell in eval_df.groupby(CELL, sort=False):
        groups = list(cell.groupby(["run", "seed"]))
        cells[tuple(key)] = ([g["return"].to_numpy(float) for _, g in groups],
                             [(str(run), int(s)) for (run, s), _ in groups])
    return effects.Resampler(cells, n_resamples, seed)


# -------------------------------------------------------------------------------------------- tables


def evaluation_summary(eval_df: pd.DataFrame, n_resamples: int = 2000, seed: int = 0) -> pd.DataFrame:
    """Per env x encoder x train condition x eval condition: pooled median CI, stratified median, IQM,
    mean and tail-ratio (P10 / median) CIs, seeds and episodes. Method labels are in the ``*_method``
    columns."""
    rows = []
    for key, cell in eval_df.groupby(CELL, sort=False):
        groups = seed_groups(cell)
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
    return sort_rows(pd.DataFrame(rows))


def sort_rows(df: pd.DataFrame) -> pd.DataFrame:
    """Rows in the figures' order: env, train condition, eval condition, encoder."""
    if df.empty:
        return df
    ranks = {"env": env_order, "encoder": encoder_order, "train_failure": condition_order,
             "eval_failure": condition_order, "condition": condition_order}
    keys = [k for k in ("env", "train_failure", "eval_failure", "condition", "encoder") if k in df.columns]
    order = {k: {v: i for i, v in enumerate(ranks[k](df[k]))} for k in keys}
    return df.sort_values(keys, key=lambda col: col.map(order[col.name])).reset_index(drop=True)


def retention_effect(rs: effects.Resampler, env: str, encoder: str, trained: str, cond: str) -> effects.Effect:
    """Retention of the median, partial / full, of ``encoder`` on ``env``: the partial cell trained under
    ``trained`` and evaluated under ``cond``, the full cell trained and evaluated under none. Judged
    against 1, the claim of a loss being below it."""
    cells = {f"{encoder_label(encoder)} {'partial' if trained == cond else 'full-trained'} ({cond})":
             rs.stat((env, encoder, trained, cond)),
             f"{encoder_label(encoder)} full": rs.stat((env, encoder, FULL, FULL))}
    part, full = cells
    return effects.effect(cells, lambda v: effects.ratio(v[part], v[full]),
                          f"retention of {encoder_label(encoder)}'s median ({cond} / none)", 1.0, BELOW, digits=3)


def retention_table(eval_df: pd.DataFrame, n_resamples: int = 2000, seed: int = 0,
                    resampler: effects.Resampler | None = None) -> pd.DataFrame:
    """Retention of the median, partial / full, per env x encoder x partial condition.

    ``trained`` says which agents give the partial returns: ``matched`` = trained and evaluated under the
    partial condition (what the paper compares); ``full`` = trained under full observability, evaluated
    under the partial condition (the same policies as the full cell: paired). The full returns are always
    trained and evaluated under "none". Intervals come from the cells' one bootstrap (``resampler``, built
    from ``eval_df`` when not given), the claims' own.
    """
    rs = resampler or cell_resampler(eval_df, n_resamples, seed)
    rows = []
    for (env, enc), g in eval_df.groupby(["env", "encoder"], sort=False):
        if (env, enc, FULL, FULL) not in rs:
            continue
        # Every condition some agent was trained under, plus every one the full-trained agents were
        # evaluated under (an unannounced variant, an availability sweep): their retention answers whether
        # the loss comes from missing information or from inputs never seen in training.
        full_evals = g.loc[g["train_failure"] == FULL, "eval_failure"]
        conds = condition_order([*partial_conditions(g), *full_evals[full_evals != FULL]])
        for cond in conds:
            for trained, train_cond in (("matched", cond), ("full", FULL)):
                if (env, enc, train_cond, cond) not in rs:
                    continue
                e = retention_effect(rs, env, enc, train_cond, cond)
                rows.append({"env": env, "encoder": enc, "condition": cond, "trained": trained,
                             "estimate": e.estimate, "low": e.low, "high": e.high, "method": RETENTION_METHOD,
                             "n_seeds_partial": e.cells[0][1], "n_seeds_full": e.cells[1][1]})
    return sort_rows(pd.DataFrame(rows, columns=RETENTION_COLUMNS))


@dataclass(frozen=True)
class RetentionDifference:
    """Retention under one condition minus under a baseline, for the same agents (see
    :func:`paired_retention_difference`)."""

    effect: effects.Effect
    retention: float
    retention_baseline: float
    seeds_higher: int
    n_seeds: int


def paired_retention_difference(rs: effects.Resampler, eval_df: pd.DataFrame, agents: tuple[str, str, str],
                                condition: str, baseline: str, what: str) -> RetentionDifference:
    """Retention under ``condition`` minus retention under ``baseline`` for one (env, encoder, trained) set
    of agents, both divided by the same full cell, in one stratified bootstrap; the effect is judged
    against 0, claimed above. ``seeds_higher`` counts the seeds whose own median is higher under
    ``condition`` (``eval_df`` holds those agents' episodes, with a ``run`` column)."""
    env, enc, trained = agents
    cells = {"condition": rs.stat((env, enc, trained, condition)),
             "baseline": rs.stat((env, enc, trained, baseline)),
             "full": rs.stat((env, enc, FULL, FULL))}
    e = effects.effect(cells, lambda v: effects.ratio(v["condition"], v["full"])
                       - effects.ratio(v["baseline"], v["full"]), what, 0.0, ABOVE, digits=3)
    mine = eval_df[(eval_df["env"] == env) & (eval_df["encoder"] == enc) & (eval_df["train_failure"] == trained)]
    per_seed = (mine[mine["eval_failure"].isin([condition, baseline])]
                .groupby(["run", "seed", "eval_failure"])["return"].median().unstack().dropna())
    full_point = cells["full"].point
    return RetentionDifference(effect=e, retention=float(effects.ratio(cells["condition"].point, full_point)),
                               retention_baseline=float(effects.ratio(cells["baseline"].point, full_point)),
                               seeds_higher=int((per_seed[condition] > per_seed[baseline]).sum()),
                               n_seeds=len(per_seed))


def mask_input_table(eval_df: pd.DataFrame, n_resamples: int = 2000, seed: int = 0,
                     resampler: effects.Resampler | None = None) -> pd.DataFrame:
    """Announced against unannounced: for agents evaluated under a condition with the mask bits shown and
    under the same condition with the bits fed as all ones (``X+unannounced``), the difference of their
    retentions, unannounced − announced, per env x encoder x training condition x condition.

    Both retentions divide by the same full cell (trained and evaluated under none), so the difference is
    the return the announcement costs or buys, in units of full-observability return. Above 0 the agents do
    better when told nothing failed: the 0 bits themselves hurt them (for agents trained under none, inputs
    they never saw in training). Below 0 they use the bits. The verdict is judged against 0 for "hiding
    the failures raises the return" (:func:`sensorppo.analysis.verdicts.judge`); ``seeds_hiding_helped``
    counts the seeds whose own median is higher unannounced (the same policy under both).
    """
    rs = resampler or cell_resampler(eval_df, n_resamples, seed)
    rows = []
    for (env, enc, trained), g in eval_df.groupby(["env", "encoder", "train_failure"], sort=False):
        if (env, enc, FULL, FULL) not in rs:
            continue
        labels = set(g["eval_failure"])
        for cond in condition_order(labels):
            try:
                announced, unannounced = split_unannounced(str(cond))
            except ValueError:
                continue
            if not unannounced or announced not in labels:
                continue
            d = paired_retention_difference(rs, g, (env, enc, trained), cond, announced,
                                            f"{encoder_label(enc)}: retention {cond} − retention {announced}")
            e = d.effect
            rows.append({"env": env, "encoder": enc, "trained": trained, "condition": cond, "announced": announced,
                         "retention_announced": d.retention_baseline, "retention_unannounced": d.retention,
                         "estimate": e.estimate, "low": e.low, "high": e.high, "detectable": e.detectable,
                         "verdict": e.verdict, "seeds_hiding_helped": d.seeds_higher, "n_seeds": d.n_seeds})
    df = pd.DataFrame(rows, columns=MASK_INPUT_COLUMNS)
    return sort_rows(df.rename(columns={"trained": "train_failure"})).rename(columns={"train_failure": "trained"})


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
            data = setting(eval_df[eval_df["env"] == env], cond)
            for other in [e for e in cell.index if e != best]:
                est = stats.probability_of_improvement(seed_groups(data[data["encoder"] == best]),
                                                       seed_groups(data[data["encoder"] == other]),
                                                       n_resamples=n_resamples, seed=seed)
                rows.append({"env": env, "condition": cond, "best": encoder_label(best),
                             "other": encoder_label(other), "estimate": est.estimate, "low": est.low,
                             "high": est.high, "method": est.method,
                             "seeds": f"{est.n_seeds[0]}, {est.n_seeds[1]}"})
    return pd.DataFrame(rows)
