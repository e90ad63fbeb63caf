"""The report's tables from per-episode evaluation rows: evaluation summary, retention, probability of
improvement; the cells' bootstrap shared with the claims; and the pooling guard.

Settings: "full" = trained and evaluated under failure condition "none"; "partial X" = trained and
evaluated under condition X. A seed is identified by (run directory, seed number). docs/statistics.md has
the definitions.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from sensorppo.analysis import effects, inference, stats
from sensorppo.analysis.names import FULL, condition_order, encoder_label, encoder_order, env_order
from sensorppo.analysis.recipes import CellRecipe, SeedRecipe, measure
from sensorppo.analysis.verdicts import ABOVE, BELOW

CELL = ["env", "encoder", "train_failure", "eval_failure"]
# One trained policy: the same key found in two run directories would pool one seed twice.
AGENT_SEED = ["env", "encoder", "train_failure", "seed"]
RETENTION_COLUMNS = ["env", "encoder", "condition", "trained", "estimate", "low", "high", "method",
                     "n_seeds_partial", "n_seeds_full", "per_seed_median", "per_seed_low", "per_seed_high",
                     "full_median", "loss", "loss_low", "loss_high", "normalized", "normalized_low",
                     "normalized_high", "reference_median", "measure", "note"]
RATIO, NORMALIZED, LOSS = "ratio", "normalized", "loss"
"""The robustness measures of a retention row; ``measure`` names the one the figure draws."""
LOSS_METHOD = ("return loss = median under none − median under the condition (return units), the cells' one "
               "bootstrap over seeds, percentile 95%")
NORMALIZED_METHOD = ("normalized retention = (partial − random) / (full − random), medians, random = a uniform "
                     "random policy under the same condition on the same episodes (reference.csv), the cells' one "
                     "bootstrap over seeds, percentile 95%")
REFERENCE_KEYS = ["env", "agent", "train_failure", "eval_failure"]
RETENTION_METHOD = ("retention of median (partial / full), stratified bootstrap over seeds (each cell's seeds "
                    "drawn with replacement; cells of the same seeds drawn alike, i.e. paired), percentile 95%")
PER_SEED_RETENTION_METHOD = ("median over seeds of each seed's own retention (its median under the condition / "
                             "under none; the same agents, so defined per seed), bootstrap over seeds, percentile "
                             "95%")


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


def cell_arrays(df: pd.DataFrame, keys: list[str] = CELL, tag: tuple = ()) -> dict[tuple, tuple[list, list]]:
    """Cell key (``tag`` + the values of ``keys``) -> (returns per seed, seed ids (run, seed))."""
    cells = {}
    for key, cell in df.groupby(keys, sort=False):
        groups = list(cell.groupby(["run", "seed"]))
        cells[(*tag, *key)] = ([g["return"].to_numpy(float) for _, g in groups],
                               [(str(run), int(s)) for (run, s), _ in groups])
    return cells


def cell_resampler(eval_df: pd.DataFrame, n_resamples: int = 2000, seed: int = 0) -> effects.Resampler:
    """The one bootstrap of every cell in ``eval_df`` (:class:`sensorppo.analysis.effects.Resampler`)."""
    return effects.Resampler(cell_arrays(eval_df), n_resamples, seed)


# -------------------------------------------------------------------------------------------- tables


def evaluation_summary(eval_df: pd.DataFrame, n_resamples: int = 2000, seed: int = 0) -> pd.DataFrame:
    """Per env x encoder x train condition x eval condition: pooled median CI, stratified median, IQM of
    the pooled episodes, mean and tail-ratio (P10 / median) CIs, rliable's IQM of run scores (``iqm_runs``:
    each seed's mean return) with its stratified bootstrap CI, seeds and episodes. Method labels are in the
    ``*_method`` columns."""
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
        runs = inference.iqm_of_runs(groups, n_resamples=n_resamples, seed=seed)
        row.update(tail=tail.estimate, tail_low=tail.low, tail_high=tail.high, tail_method=tail.method,
                   iqm_runs=runs[0], iqm_runs_low=runs[1], iqm_runs_high=runs[2],
                   iqm_runs_method=inference.IQM_RUNS_METHOD, n_seeds=pooled.n_seeds, n_episodes=pooled.n_episodes)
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
    part = f"{encoder_label(encoder)} {'partial' if trained == cond else 'full-trained'} ({cond})"
    full = f"{encoder_label(encoder)} full"
    recipe = CellRecipe(((part, (env, encoder, trained, cond), "median"), (full, (env, encoder, FULL, FULL), "median")),
                        lambda v: effects.ratio(v[part], v[full]), contrast=(part, full))
    return measure(rs, recipe, f"retention of {encoder_label(encoder)}'s median ({cond} / none)", 1.0, BELOW, digits=3)


def per_seed_retention(rs: effects.Resampler, env: str, encoder: str, cond: str) -> effects.Effect:
    """The median over seeds of each seed's retention (median under ``cond`` / median under none) for the
    agents of ``encoder`` trained under none, with its interval from the seeds' one draw."""
    recipe = SeedRecipe(((cond, (env, encoder, FULL, cond)), (FULL, (env, encoder, FULL, FULL))),
                        lambda v: effects.ratio(v[cond], v[FULL]))
    return measure(rs, recipe, f"median over seeds of {encoder_label(encoder)}'s per-seed retention ({cond} / none)",
                   1.0, BELOW, digits=3)


def loss_effect(rs: effects.Resampler, env: str, encoder: str, trained: str, cond: str) -> effects.Effect:
    """Return loss: the median under none minus the median under ``cond`` (return units; any reward scale)."""
    part, full = f"{encoder_label(encoder)} ({cond})", f"{encoder_label(encoder)} full"
    recipe = CellRecipe(((part, (env, encoder, trained, cond), "median"), (full, (env, encoder, FULL, FULL), "median")),
                        lambda v: v[full] - v[part])
    return measure(rs, recipe, f"return loss of {encoder_label(encoder)} (none − {cond})", 0.0, ABOVE)


def normalized_effect(rs: effects.Resampler, env: str, encoder: str, trained: str, cond: str) -> effects.Effect:
    """(partial − random) / (full − random) of medians, random = the reference cells (``("reference", env,
    encoder, training condition, condition)``, the same seeds); NaN where full − random is not positive."""
    cells = (("p", (env, encoder, trained, cond), "median"), ("f", (env, encoder, FULL, FULL), "median"),
             ("rp", ("reference", env, encoder, trained, cond), "median"),
             ("rf", ("reference", env, encoder, FULL, FULL), "median"))
    recipe = CellRecipe(cells, lambda v: effects.ratio(v["p"] - v["rp"], v["f"] - v["rf"]))
    return measure(rs, recipe, f"normalized retention of {encoder_label(encoder)} ({cond})", 1.0, BELOW, digits=3)


def reference_resampler(eval_df: pd.DataFrame, reference_df: pd.DataFrame | None,
                        rs: effects.Resampler) -> effects.Resampler | None:
    """The cells of ``eval_df`` and the reference cells in one bootstrap with ``rs``'s resamples and seed (a
    cell's draws are keyed by its seeds, so the shared cells resample exactly as in ``rs``); None without
    reference rows."""
    if reference_df is None or reference_df.empty:
        return None
    cells = {**cell_arrays(eval_df), **cell_arrays(reference_df, REFERENCE_KEYS, ("reference",))}
    return effects.Resampler(cells, rs.n_resamples, rs.seed)


def _robustness(rs: effects.Resampler, ref: effects.Resampler | None, env: str, enc: str, trained: str,
                cond: str, ratio_defined: bool) -> dict:
    """A retention row's return loss, normalized retention, the measure the figure draws and why."""
    full = rs.stat((env, enc, FULL, FULL)).point
    loss = loss_effect(rs, env, enc, trained, cond)
    row = {"full_median": full, "loss": loss.estimate, "loss_low": loss.low, "loss_high": loss.high,
           "normalized": np.nan, "normalized_low": np.nan, "normalized_high": np.nan, "reference_median": np.nan}
    keys = [("reference", env, enc, trained, cond), ("reference", env, enc, FULL, FULL)]
    has_ref = ref is not None and all(k in ref for k in keys)
    if has_ref:
        n = normalized_effect(ref, env, enc, trained, cond)
        row.update(normalized=n.estimate, normalized_low=n.low, normalized_high=n.high,
                   reference_median=ref.stat(keys[1]).point)
    notes = []
    if full > 0:
        measure_ = RATIO
        if not ratio_defined:
            notes.append("ratio interval undefined: a resample's full-observability median is not positive")
    else:
        notes.append(f"full-observability median {full:.1f} is not positive: the ratio partial / full is undefined")
        if not has_ref:
            measure_ = LOSS
            notes.append("no reference policy (sensorppo evaluate RUN_DIR --reference random gives the normalized "
                         "retention): the return loss is drawn")
        elif not np.isfinite(row["normalized"]):
            measure_ = LOSS
            notes.append(f"the policy's full-observability median is not above the random policy's "
                         f"({row['reference_median']:.1f}): the normalized retention is undefined, the return loss "
                         "is drawn")
        else:
            measure_ = NORMALIZED
            notes.append(f"normalized against the random policy (full-observability median "
                         f"{row['reference_median']:.1f})")
    return {**row, "measure": measure_, "note": "; ".join(notes)}


def retention_table(eval_df: pd.DataFrame, n_resamples: int = 2000, seed: int = 0,
                    resampler: effects.Resampler | None = None,
                    reference_df: pd.DataFrame | None = None) -> pd.DataFrame:
    """Retention of the median, partial / full, per env x encoder x partial condition, with the return loss
    (full − partial) and, where ``reference_df`` (reference.csv rows with the run's agent in ``agent``) has
    the cells, the normalized retention (partial − random) / (full − random); ``measure`` names the one for
    the figure (the ratio where the full-observability median is positive, else the normalized retention,
    else the loss) and ``note`` why.

    ``trained`` says which agents give the partial returns: ``matched`` = trained and evaluated under the
    partial condition (what the paper compares); ``full`` = trained under full observability, evaluated
    under the partial condition (the same policies as the full cell: paired). The full returns are always
    trained and evaluated under "none". Intervals come from the cells' one bootstrap (``resampler``, built
    from ``eval_df`` when not given), the claims' own.
    """
    rs = resampler or cell_resampler(eval_df, n_resamples, seed)
    ref = reference_resampler(eval_df, reference_df, rs)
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
                # The same agents under both: each seed has its own retention (different agents do not).
                per_seed = per_seed_retention(rs, env, enc, cond) if trained == "full" else None
                rows.append({"env": env, "encoder": enc, "condition": cond, "trained": trained,
                             "estimate": e.estimate, "low": e.low, "high": e.high, "method": RETENTION_METHOD,
                             "n_seeds_partial": e.cells[0][1], "n_seeds_full": e.cells[1][1],
                             "per_seed_median": per_seed.estimate if per_seed else np.nan,
                             "per_seed_low": per_seed.low if per_seed else np.nan,
                             "per_seed_high": per_seed.high if per_seed else np.nan,
                             **_robustness(rs, ref, env, enc, train_cond, cond, bool(np.isfinite(e.low)))})
    return sort_rows(pd.DataFrame(rows, columns=RETENTION_COLUMNS))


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
