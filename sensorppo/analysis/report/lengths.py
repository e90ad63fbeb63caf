"""The report's section on claims along training and on whether each training curve has flattened."""

from __future__ import annotations

import math
from pathlib import Path

import pandas as pd

from sensorppo.analysis.lengths import CURVE_METHOD
from sensorppo.analysis.report.render import Block


def _cell(r: pd.Series) -> str:
    if not math.isfinite(r["estimate"]):
        return r["verdict"]
    digits = 1 if abs(r["estimate"]) >= 10 else 3
    bounds = (f"[{r['low']:.{digits}f}, {r['high']:.{digits}f}]" if math.isfinite(r["low"]) and math.isfinite(r["high"])
              else "[undefined]")
    p = f", p_adj {r['p_adjusted']:.3g}" if math.isfinite(r["p_adjusted"]) else ""
    return f"{r['verdict']}: {r['estimate']:.{digits}f} {bounds}{p}"


def lengths_view(table: pd.DataFrame) -> pd.DataFrame:
    """One row per claim case, one column per training length: verdict, effect [CI], adjusted p."""
    t = table.assign(text=table.apply(_cell, axis=1), label=table["claim"].str.split(" \\(partial").str[0]
                     + table["condition"].map(lambda c: "" if c == "none" else f" ({c})"))
    wide = t.pivot_table(index=["label", "case"], columns="steps", values="text", aggfunc="first", sort=False)
    wide.columns = [f"{int(c):,} steps" for c in wide.columns]
    return wide.reset_index().rename(columns={"label": "claim"}).fillna("")


def curves_view(table: pd.DataFrame) -> pd.DataFrame:
    view = table[["env", "encoder", "train_failure", "window", "seeds"]].rename(columns={"train_failure": "trained"})
    view["slope per 100k steps [CI]"] = [
        "" if not math.isfinite(s) else f"{s:+.1f} [{lo:+.1f}, {hi:+.1f}]" if math.isfinite(lo) and math.isfinite(hi)
        else f"{s:+.1f} (no interval)"
        for s, lo, hi in zip(table["slope_per_100k"], table["low"], table["high"], strict=True)]
    view["level"] = table["level"].map(lambda v: "" if not math.isfinite(v) else f"{v:.1f}")
    view["reading"] = table["reading"]
    return view


def length_sections(fig_dir: Path, by_length: pd.DataFrame, learning: pd.DataFrame,
                    metrics_df: pd.DataFrame | None) -> list[Block]:
    """Claims along training (a table of verdicts per length and, with two lengths or more, the figure
    of each effect against steps beside the training curves), then the learning-curve diagnostic."""
    from sensorppo.analysis import figures_lengths

    out = [Block("h2", "Claims along training")]
    steps = sorted(by_length["steps"].unique()) if not by_length.empty else []
    if not steps:
        out.append(Block("p", "No evaluations to judge at a training length."))
    else:
        listed = ", ".join(f"{s:,}" for s in steps)
        out += [Block("p", f"Every claim judged at each training length with evaluations ({listed} "
                           "steps): eval.csv is the final model, eval-at-STEP.csv the model kept at STEP. Each length "
                           "is its own bootstrap and its own family (the report's plan within the length); the "
                           "interval is the unadjusted 95% one. At a length short of the full training, a verdict "
                           "mixes robustness with learning speed: read it as how the effect moves, beside the "
                           "learning curves below. tables/claims_by_length.csv holds every row."),
                Block("table", lengths_view(by_length))]
        if len(steps) >= 2:
            try:
                png = figures_lengths.effects_along_training_figure(by_length, metrics_df,
                                                                    fig_dir / "claims_by_length")[0]
                out.append(Block("img", png, "Each claim case's effect (dot; filled = decisive after the family's "
                                 "correction) with its unadjusted 95% interval against training steps, the null "
                                 "dashed; first row: the training curves (median and inter-quartile range across "
                                 "seeds)."))
            except ValueError as exc:
                out.append(Block("p", f"Effects along training: not drawn ({exc})."))
    out.append(Block("h3", "Learning curves: has training flattened?"))
    if learning.empty:
        out.append(Block("p", "No metrics.csv with finished episodes."))
    else:
        out += [Block("p", f"Method: {CURVE_METHOD}."), Block("table", curves_view(learning))]
    return out
