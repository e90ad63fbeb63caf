"""The report's robustness sections: return against availability and its area, the fault-mode matrix,
and episode traces, from the rows ``sensorppo evaluate --sweep-availability / --fault-matrix / --trace``
writes.

Sweep rows (eval.csv rows with an ``availability``) are kept apart from every other statistic of the
report (:func:`split_sweep`): they get their own curve and AUC tables. The matrix is read from the
evaluation summary: the cells whose condition is the run's training preset (paper for a run trained
under none) under some fault mode and mask presentation. docs/statistics.md and docs/evaluation.md have
the definitions.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sensorppo.analysis import stats
from sensorppo.analysis.conditions import VISIBILITIES, matrix_cell, matrix_preset, sweep_of
from sensorppo.analysis.names import FULL, condition_order, encoder_order, env_order
from sensorppo.analysis.traces import TRACE_DIR, load_trace
from sensorppo.failure.faults import FAULT_KINDS
from sensorppo.util import counted

CURVE_KEYS = ["env", "train_failure", "swept", "encoder"]
CURVE_COLUMNS = [*CURVE_KEYS, "availability", "median", "low", "high", "n_seeds", "n_episodes", "method",
                 "retention", "retention_low", "retention_high"]
AUC_COLUMNS = [*CURVE_KEYS, "levels", "auc", "low", "high", "n_seeds", "method", "note"]
MATRIX_COLUMNS = ["env", "train_failure", "encoder", "eval_failure", "fault", "visibility", "column", "column_rank",
                  "median", "low", "high", "n_seeds"]
MAX_TRACE_COLUMNS = 4
Section = tuple[str, Any, str]
"""A report block as (kind, content, caption): kinds h2, h3, p, table, img (see report.Block)."""


# ------------------------------------------------------------------------------------------- sweep


def split_sweep(eval_df: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(named-condition rows, sweep rows): sweep rows have an availability; files without the column
    (written before it existed) have none."""
    if "availability" not in eval_df.columns:
        return eval_df, eval_df.iloc[:0]
    swept = pd.to_numeric(eval_df["availability"], errors="coerce").notna()
    return eval_df[~swept].reset_index(drop=True), eval_df[swept].reset_index(drop=True)


def _with_swept(sweep_df: pd.DataFrame) -> pd.DataFrame:
    return sweep_df.assign(swept=sweep_df["eval_failure"].map(lambda s: sweep_of(s) or str(s)),
                           availability=pd.to_numeric(sweep_df["availability"]))


def _seed_keys(df: pd.DataFrame) -> list[str]:
    return ["run", "seed"] if "run" in df.columns else ["seed"]


def curve_table(sweep_df: pd.DataFrame, n_resamples: int = 2000, seed: int = 0,
                full_df: pd.DataFrame | None = None) -> pd.DataFrame:
    """Per env x training condition x swept chains x encoder x availability: the pooled median and its
    stratified-over-seeds CI; with ``full_df`` (eval rows with the runs trained and evaluated under none)
    also the retention of the median against that full cell, level / full, in the claims' paired
    bootstrap (:func:`sensorppo.analysis.tables.retention_effect`), NaN where the encoder has no full cell."""
    if sweep_df.empty:
        return pd.DataFrame(columns=CURVE_COLUMNS)
    rows = []
    retention = _sweep_retention(sweep_df, full_df, n_resamples, seed)
    for key, cell in _with_swept(sweep_df).groupby([*CURVE_KEYS, "availability", "eval_failure"], sort=False):
        groups = [g["return"].to_numpy(float) for _, g in cell.groupby(_seed_keys(cell))]
        est = stats.stratified_bootstrap_ci(groups, "median", n_resamples=n_resamples, seed=seed)
        row = dict(zip([*CURVE_KEYS, "availability"], key[:-1], strict=True))
        ret = retention(row["env"], row["encoder"], row["train_failure"], key[-1])
        rows.append({**row, "median": est.estimate, "low": est.low, "high": est.high, "n_seeds": est.n_seeds,
                     "n_episodes": est.n_episodes, "method": est.method, "retention": ret[0],
                     "retention_low": ret[1], "retention_high": ret[2]})
    return _ordered(pd.DataFrame(rows, columns=CURVE_COLUMNS), ascending_availability=False)


def _sweep_retention(sweep_df: pd.DataFrame, full_df: pd.DataFrame | None, n_resamples: int,
                     seed: int) -> Callable[[str, str, str, str], tuple[float, float, float]]:
    """(env, encoder, trained, level label) -> retention (estimate, low, high) of that sweep cell."""
    from sensorppo.analysis import tables

    nan = (float("nan"),) * 3
    if full_df is None or full_df.empty or "run" not in sweep_df.columns:
        return lambda *_: nan
    full = full_df[(full_df["train_failure"] == FULL) & (full_df["eval_failure"] == FULL)]
    rs = tables.cell_resampler(pd.concat([full, sweep_df], ignore_index=True), n_resamples, seed)

    def retention(env: str, encoder: str, trained: str, label: str) -> tuple[float, float, float]:
        if (env, encoder, FULL, FULL) not in rs:
            return nan
        e = tables.retention_effect(rs, env, encoder, trained, label)
        return e.estimate, e.low, e.high

    return retention


def auc_table(sweep_df: pd.DataFrame, n_resamples: int = 2000, seed: int = 0) -> pd.DataFrame:
    """Per env x training condition x swept chains x encoder: the area under the median-return curve
    (trapezoid over the levels / their range) with a paired stratified-over-seeds CI. Only seeds evaluated
    at every level count; a curve needs two levels."""
    if sweep_df.empty:
        return pd.DataFrame(columns=AUC_COLUMNS)
    rows = []
    for key, curve in _with_swept(sweep_df).groupby(CURVE_KEYS, sort=False):
        row = dict(zip(CURVE_KEYS, key, strict=True))
        levels = sorted(curve["availability"].unique())
        by_level = {lv: dict(list(g.groupby(_seed_keys(g)))) for lv, g in curve.groupby("availability")}
        common = sorted(set.intersection(*(set(d) for d in by_level.values())))
        dropped = len(set().union(*by_level.values())) - len(common)
        note = f"{counted(dropped, 'seed')} not evaluated at every level left out" if dropped else ""
        row["levels"] = f"{levels[0]:g} to {levels[-1]:g}, {len(levels)} levels"
        if len(levels) < 2 or not common:
            rows.append({**row, "auc": np.nan, "low": np.nan, "high": np.nan, "n_seeds": len(common), "method": "",
                         "note": "needs 2 levels with common seeds"})
            continue
        returns = [[by_level[lv][s]["return"].to_numpy(float) for s in common] for lv in levels]
        est = stats.auc_stratified_ci(levels, returns, n_resamples=n_resamples, seed=seed)
        rows.append({**row, "auc": est.estimate, "low": est.low, "high": est.high, "n_seeds": est.n_seeds,
                     "method": est.method, "note": note})
    return _ordered(pd.DataFrame(rows, columns=AUC_COLUMNS))


def _ordered(df: pd.DataFrame, ascending_availability: bool = True) -> pd.DataFrame:
    """Rows in the figures' order: env, training condition, swept chains, encoder (then availability)."""
    if df.empty:
        return df
    ranks = {"env": env_order, "train_failure": condition_order, "swept": condition_order, "encoder": encoder_order}
    maps = {k: {v: i for i, v in enumerate(f(df[k]))} for k, f in ranks.items()}
    keys = list(ranks) + (["availability"] if "availability" in df.columns else [])
    order = [True] * len(ranks) + ([ascending_availability] if "availability" in df.columns else [])
    return df.sort_values(keys, ascending=order,
                          key=lambda col: col.map(maps[col.name]) if col.name in maps else col).reset_index(drop=True)


def curve_retention_view(curves: pd.DataFrame) -> pd.DataFrame:
    """The curves' retention as a table: one row per env x training condition x swept chains x encoder,
    one column per availability level (most available first), each cell ``retention [CI]``; empty when no
    curve has a full-observability reference."""
    if curves.empty or "retention" not in curves.columns or curves["retention"].isna().all():
        return pd.DataFrame()
    c = curves.dropna(subset=["retention"])
    c = c.assign(cell=[f"{v:.2f} [{lo:.2f}, {hi:.2f}]" for v, lo, hi in
                       zip(c["retention"], c["retention_low"], c["retention_high"], strict=True)],
                 level=[f"pi_x {a:g}" for a in c["availability"]])
    order = c.sort_values("availability", ascending=False).drop_duplicates("level")["level"].tolist()
    wide = c.pivot_table(index=CURVE_KEYS, columns="level", values="cell", aggfunc="first")
    wide = _ordered(wide.reindex(columns=order).reset_index())
    wide = wide.rename(columns={"train_failure": "trained"})
    wide.columns.name = None
    return wide.fillna("")


# ------------------------------------------------------------------------------------------- matrix


def matrix_column(fault: str, visibility: str) -> tuple[str, int]:
    """The column label (``hold`` / ``hold\\nunannounced``) and its place: visibility-major, faults in order."""
    rank = VISIBILITIES.index(visibility) * len(FAULT_KINDS) + FAULT_KINDS.index(fault)
    return (fault if visibility == VISIBILITIES[0] else f"{fault}\n{visibility}"), rank


def matrix_table(summary: pd.DataFrame) -> pd.DataFrame:
    """The fault-mode matrix from the evaluation summary: per env x training condition, the encoders'
    pooled median (stratified CI) under the training preset (paper for none) with each fault mode and mask
    presentation present. A training condition with fewer than two such columns is no matrix."""
    rows = []
    for r in summary.itertuples(index=False):
        cell = matrix_cell(r.eval_failure, r.train_failure)
        if cell is None or cell.preset != matrix_preset(r.train_failure):
            continue
        column, rank = matrix_column(cell.fault, cell.visibility)
        rows.append({"env": r.env, "train_failure": r.train_failure, "encoder": r.encoder,
                     "eval_failure": r.eval_failure, "fault": cell.fault, "visibility": cell.visibility,
                     "column": column, "column_rank": rank, "median": r.median, "low": r.median_strat_low,
                     "high": r.median_strat_high, "n_seeds": r.n_seeds})
    df = pd.DataFrame(rows, columns=MATRIX_COLUMNS)
    # 'paper' and 'paper+hidden' are one evaluation of a policy trained under paper+hidden: keep one.
    df = df.drop_duplicates(["env", "train_failure", "encoder", "column"])
    wide = df.groupby(["env", "train_failure"])["column"].transform("nunique") >= 2
    return df[wide].sort_values(["env", "train_failure", "column_rank", "encoder"]).reset_index(drop=True)


def matrix_view(matrix: pd.DataFrame) -> pd.DataFrame:
    """The matrix as a table: one row per env x training condition x encoder, one column per condition,
    each cell ``median [CI]``."""
    m = matrix.assign(cell=[f"{v:.1f} [{lo:.1f}, {hi:.1f}]" for v, lo, hi in
                            zip(matrix["median"], matrix["low"], matrix["high"], strict=True)],
                      header=matrix["column"].str.replace("\n", " ", regex=False))
    order = m.sort_values("column_rank").drop_duplicates("header")["header"].tolist()
    wide = m.pivot_table(index=["env", "train_failure", "encoder"], columns="header", values="cell", aggfunc="first")
    wide = wide.reindex(columns=order).reset_index().rename(columns={"train_failure": "trained"})
    wide.columns.name = None
    return wide.fillna("")


# ------------------------------------------------------------------------------------------- traces


def collect_traces(run_paths: Sequence[tuple[str, Path]]) -> dict[str, list[dict[str, Any]]]:
    """Run name -> its saved traces (RUN_DIR/traces/*.npz), in condition order; unreadable files skipped."""
    out: dict[str, list[dict[str, Any]]] = {}
    for name, path in run_paths:
        loaded = []
        for file in sorted((Path(path) / TRACE_DIR).glob("*.npz")):
            try:
                loaded.append(load_trace(file))
            except (OSError, ValueError, KeyError):
                continue
        if loaded:
            out[name] = sorted(loaded, key=_trace_rank(loaded))
    return out


def _trace_rank(traces: list[dict[str, Any]]) -> Callable[[dict[str, Any]], tuple[int, int]]:
    """Which traces a figure shows first: the training condition, then the other conditions with the
    training fault (the mask unannounced, other presets), then the most severe sweep level, then the rest."""
    labels = [str(t["condition"]) for t in traces]
    order = {c: i for i, c in enumerate(condition_order(labels))}
    swept = [t for t in traces if sweep_of(str(t["condition"])) is not None]
    severest = str(min(swept, key=lambda t: float(t["availability"]))["condition"]) if swept else None

    def rank(t: dict[str, Any]) -> tuple[int, int]:
        label, cell = str(t["condition"]), matrix_cell(str(t["condition"]))
        if label == str(t["train_failure"]):
            group = 0
        elif cell is not None and cell.fault == "zero":
            group = 1
        else:
            group = 2 if label == severest else 3
        return group, order[label]

    return rank


# ------------------------------------------------------------------------------------------ sections


def sections(fig_dir: Path, curves: pd.DataFrame, auc: pd.DataFrame, matrix: pd.DataFrame,
             traces: dict[str, list[dict[str, Any]]]) -> list[Section]:
    """The report blocks of the robustness sections, drawing their figures into ``fig_dir``."""
    from sensorppo.analysis import figures_robustness as fr

    out: list[Section] = [("h2", "Robustness: return against sensor availability", "")]
    if curves.empty:
        out.append(("p", "No availability sweep: run `sensorppo evaluate RUN_DIR --sweep-availability 1.0 0.9 "
                         "0.8 0.7 0.6 0.5`.", ""))
    else:
        out += [("p", "Each run is evaluated under its training condition's chains (a run trained under none: the "
                      "paper chains) with p_fail and p_group_fail scaled together to reach each stationary "
                      f"availability pi_x. Line: pooled median; band and CI: {curves['method'].iloc[0]}.", ""),
                _figure(lambda p: fr.robustness_curves_figure(curves, p), fig_dir / "robustness_curves",
                        "Median return against sensor availability pi_x, one line per encoder; band: stratified "
                        "bootstrap over seeds, 95%. Columns: training condition and the chains swept.")]
        retention = curve_retention_view(curves)
        if not retention.empty:
            out += [("h3", "Retention along the sweep", ""),
                    ("p", "Median at each level / median of the same encoder trained and evaluated under none, in "
                          "the claims' one bootstrap (a run trained under none: the same agents, paired); "
                          "percentile 95% interval.", ""),
                    ("table", retention, "")]
        view = auc[["env", "train_failure", "swept", "encoder", "levels"]].rename(columns={"train_failure": "trained"})
        view["AUC [CI]"] = [f"{a:.1f} [{lo:.1f}, {hi:.1f}]" for a, lo, hi in zip(auc["auc"], auc["low"], auc["high"],
                                                                                    strict=True)]
        view["seeds"], view["note"] = auc["n_seeds"], auc["note"]
        method = next((m for m in auc["method"] if m), "")
        out += [("h3", "Area under the curve", ""),
                ("p", "AUC = trapezoid area under the median-return curve over the availability levels, divided by "
                      f"their range: the curve's mean height, in return units. Method: {method}.", ""),
                ("table", view, "")]
    out.append(("h2", "Robustness: fault-mode matrix", ""))
    if matrix.empty:
        out.append(("p", "No fault-mode matrix: run `sensorppo evaluate RUN_DIR --fault-matrix`.", ""))
    else:
        out += [("p", "The training preset (paper for a run trained under none) with each fault mode; 'unannounced': "
                      "the mask bits fed as all ones (the policy is told every sensor is healthy); 'hidden': a "
                      "policy trained without the mask. Cells: pooled median [stratified-over-seeds 95% CI].", ""),
                _figure(lambda p: fr.fault_matrix_figure(matrix, p), fig_dir / "fault_matrix",
                        "Median return per encoder (rows) under each fault mode and mask presentation (columns); "
                        "colours scaled per panel."),
                ("table", matrix_view(matrix), "")]
    out += _trace_sections(fig_dir, traces)
    return out


def _trace_sections(fig_dir: Path, traces: dict[str, list[dict[str, Any]]]) -> list[Section]:
    from sensorppo.analysis import figures_robustness as fr

    out: list[Section] = [("h2", "Episode traces", "")]
    if not traces:
        return [*out, ("p", "No traces: run `sensorppo evaluate RUN_DIR --trace`.", "")]
    for name, run_traces in traces.items():
        shown, rest = run_traces[:MAX_TRACE_COLUMNS], run_traces[MAX_TRACE_COLUMNS:]
        first = shown[0]
        title = (f"{name}: {first['env']}, {first['encoder']}, trained under {first['train_failure']}, "
                 f"seed {first['seed']}")
        caption = (f"{title}. First evaluation episode: reward (share of sensors observed in red), then features as "
                   "the policy saw them (solid) and their true normalized values (dashed); failed steps shaded.")
        if rest:
            caption += f" Also saved: {', '.join(str(t['condition']) for t in rest)}."
        stem = re.sub(r"[^A-Za-z0-9_-]+", "_", name)  # no dots: save_figure replaces the suffix
        out.append(_figure(lambda p, shown=shown, title=title: fr.trace_figure(shown, p, title=title),
                           fig_dir / f"trace_{stem}", caption))
    return out


def _figure(draw: Callable[[Path], list[Path]], path: Path, caption: str) -> Section:
    """An img block, or a paragraph saying why the figure was not drawn (a table it cannot plot)."""
    try:
        return ("img", draw(path)[0], caption)
    except ValueError as exc:
        return ("p", f"{caption.split(';')[0]}: not drawn ({exc}).", "")


__all__ = ["AUC_COLUMNS", "CURVE_COLUMNS", "MATRIX_COLUMNS", "auc_table", "collect_traces", "curve_retention_view",
           "curve_table", "matrix_column", "matrix_table", "matrix_view", "sections", "split_sweep"]
