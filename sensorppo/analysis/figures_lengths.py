"""The claims along training: each effect with its interval against training steps, beside the curves.

Drawn from stored tables only (``tables/claims_by_length.csv`` and the runs' metrics), like every figure of
:mod:`sensorppo.analysis.figures`.
"""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.ticker import EngFormatter  # noqa: E402

from sensorppo.analysis.figures import _curve, _legend, _require, save_figure  # noqa: E402
from sensorppo.analysis.names import (  # noqa: E402
    condition_order,
    condition_title,
    encoder_color,
    encoder_order,
    env_order,
)
from sensorppo.analysis.verdicts import CONTRADICTED, SUPPORTED  # noqa: E402

COLUMNS = 3


def effects_along_training_figure(table: pd.DataFrame, metrics_df: pd.DataFrame | None, path: Path | str,
                                  max_panels: int = 24) -> list[Path]:
    """First row: the training curves (median and inter-quartile range across seeds) per env and training
    condition. Then one panel per claim case with an estimate at two or more lengths: the effect (dot)
    with its unadjusted 95% interval (bar) at each length, the null dashed; filled dots are decisive
    (supported or contradicted after the family's correction), open dots not."""
    _require(table, ["claim", "case", "steps", "estimate", "low", "high", "null", "verdict"], "claims by length")
    finite = table[np.isfinite(table["estimate"].astype(float))]
    counts = finite.groupby(["claim", "case"], sort=False)["steps"].nunique()
    cases = [k for k, n in counts.items() if n >= 2][:max_panels]
    if not cases:
        raise ValueError("no claim case has an estimate at two training lengths")
    curves = [] if metrics_df is None or metrics_df.empty else [
        (env, cond) for env in env_order(metrics_df["env"]) for cond in condition_order(metrics_df["train_failure"])
        if ((metrics_df["env"] == env) & (metrics_df["train_failure"] == cond)).any()][:COLUMNS]
    n_rows = (1 if curves else 0) + math.ceil(len(cases) / COLUMNS)
    fig, axes = plt.subplots(n_rows, COLUMNS, figsize=(4.4 * COLUMNS, 2.9 * n_rows), squeeze=False)
    for ax in axes.flat:
        ax.set_visible(False)
    if curves:
        df = metrics_df.dropna(subset=["episodic_return"])
        for c, (env, cond) in enumerate(curves):
            ax = axes[0, c]
            ax.set_visible(True)
            cell = df[(df["env"] == env) & (df["train_failure"] == cond)]
            for enc in encoder_order(cell["encoder"]):
                steps, med, q25, q75 = _curve(cell[cell["encoder"] == enc], None)
                ax.plot(steps, med, color=encoder_color(enc), lw=1.5)
                ax.fill_between(steps, q25, q75, color=encoder_color(enc), alpha=0.2, lw=0)
            ax.set_title(f"{env}: {condition_title(cond, 'trained under')}", fontsize=9)
            ax.xaxis.set_major_formatter(EngFormatter(sep=""))
            ax.set_ylabel("episodic return")
            ax.grid(alpha=0.3)
        _legend(fig, encoder_order(df["encoder"]), kind="line")
    for i, (claim, case) in enumerate(cases):
        ax = axes[(1 if curves else 0) + i // COLUMNS, i % COLUMNS]
        ax.set_visible(True)
        rows = finite[(finite["claim"] == claim) & (finite["case"] == case)].sort_values("steps")
        x, est = rows["steps"].to_numpy(float), rows["estimate"].to_numpy(float)
        lo, hi = rows["low"].to_numpy(float), rows["high"].to_numpy(float)
        ok = np.isfinite(lo) & np.isfinite(hi)
        ax.errorbar(x[ok], est[ok], yerr=[est[ok] - lo[ok], hi[ok] - est[ok]], fmt="none", ecolor="black",
                    capsize=3, lw=1)
        decisive = rows["verdict"].isin([SUPPORTED, CONTRADICTED]).to_numpy()
        ax.plot(x[decisive], est[decisive], "o", color="black", ms=5)
        ax.plot(x[~decisive], est[~decisive], "o", mfc="white", color="black", ms=5)
        ax.axhline(float(rows["null"].iloc[0]), color="gray", ls="--", lw=1)
        ax.set_title(textwrap.fill(f"{claim.split(' (partial')[0]} — {case}", 52), fontsize=7.5)
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))
        ax.set_xlabel("training steps per seed")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return save_figure(fig, path)
