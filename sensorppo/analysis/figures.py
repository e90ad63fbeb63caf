"""Figures drawn from stored tables only (evaluation returns, training metrics, retention).

Nothing here trains or evaluates: every function reads a pandas table and writes a PNG and a PDF.
Encoders keep one order, name and colour across figures (:mod:`sensorppo.analysis.names`), so a
figure can be read beside another.
"""

from __future__ import annotations

import textwrap
from collections.abc import Iterable
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.ticker import EngFormatter  # noqa: E402

from sensorppo.analysis import stats  # noqa: E402
from sensorppo.analysis.names import (  # noqa: E402
    condition_order,
    condition_title,
    encoder_color,
    encoder_label,
    encoder_order,
    env_order,
)


def save_figure(fig: plt.Figure, path: Path | str) -> list[Path]:
    """Write ``fig`` as PNG and PDF next to each other (``path``'s suffix is replaced) and close it."""
    base = Path(path).with_suffix("")
    base.parent.mkdir(parents=True, exist_ok=True)
    out = []
    for suffix, kwargs in ((".png", {"dpi": 130}), (".pdf", {})):
        target = base.with_suffix(suffix)
        fig.savefig(target, bbox_inches="tight", **kwargs)
        out.append(target)
    plt.close(fig)
    return out


def _require(df: pd.DataFrame, columns: Iterable[str], what: str) -> None:
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise ValueError(f"{what} lacks columns {missing}; it has {list(df.columns)}")
    if df.empty:
        raise ValueError(f"{what} has no rows to plot")


def _grid(n_rows: int, n_cols: int, width: float, height: float) -> tuple[plt.Figure, np.ndarray]:
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(width * n_cols, height * n_rows), squeeze=False,
                             sharey="row")
    return fig, axes


def _seed_key(df: pd.DataFrame) -> list[str]:
    # Two run directories may train the same seed numbers; the run keeps them apart.
    return ["run", "seed"] if "run" in df.columns else ["seed"]


def _legend(fig: plt.Figure, encoders: list[str], kind: str = "patch") -> None:
    if kind == "line":
        handles = [plt.Line2D([], [], color=encoder_color(e), lw=2) for e in encoders]
    else:
        handles = [plt.Rectangle((0, 0), 1, 1, color=encoder_color(e), alpha=0.7) for e in encoders]
    ncol = min(len(encoders), max(2, int(fig.get_figwidth() / 1.4)))  # wrap rather than overhang
    fig.legend(handles, [encoder_label(e) for e in encoders], loc="lower center", ncol=ncol, frameon=False,
               bbox_to_anchor=(0.5, 1.0))


def mark_empty(ax, text: str = "no runs") -> None:
    """An empty panel: a word in its middle and no ticks, so an unused 0-1 range shows no (milli-)ticks.
    ``tick_params`` acts on this panel only, also where the panels of a row share their y axis."""
    ax.tick_params(left=False, bottom=False, labelleft=False, labelbottom=False)
    ax.set_xticks([])
    ax.grid(False)
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", fontsize=9, color="gray")


# ------------------------------------------------------------------------------------------ violins


def violin_figure(
    eval_df: pd.DataFrame,
    path: Path | str,
    train_failure: str | None = None,
    summary: pd.DataFrame | None = None,
    n_resamples: int = 2000,
    seed: int = 0,
) -> list[Path]:
    """Evaluation returns as violins (the paper's Figure 3): rows = envs, columns = evaluation condition.

    ``train_failure=None`` shows each agent under the condition it was trained in (eval_failure ==
    train_failure); a name shows the agents trained under that condition, evaluated under every
    condition. Black markers: the median with its 95% stratified bootstrap interval over seeds (seeds are
    the unit of replication; the pooled-episode interval is too narrow when seeds differ), read from
    ``summary`` (columns env, encoder, train_failure, eval_failure, median, median_strat_low,
    median_strat_high) when given, computed with
    :func:`sensorppo.analysis.stats.stratified_bootstrap_ci` otherwise.
    """
    _require(eval_df, ["env", "encoder", "train_failure", "eval_failure", "seed", "return"], "eval table")
    if train_failure is None:
        df = eval_df[eval_df["eval_failure"] == eval_df["train_failure"]]
    else:
        df = eval_df[eval_df["train_failure"] == train_failure]
    if df.empty:
        raise ValueError(f"no evaluation rows for train_failure={train_failure!r}")
    envs, conds = env_order(df["env"]), condition_order(df["eval_failure"])
    encoders = encoder_order(df["encoder"])
    panel_width = max(3.6, 0.75 * len(encoders) + 1.0)
    fig, axes = _grid(len(envs), len(conds), panel_width, 2.6)
    for r, env in enumerate(envs):
        for c, cond in enumerate(conds):
            ax = axes[r, c]
            cell = df[(df["env"] == env) & (df["eval_failure"] == cond)]
            for i, enc in enumerate(encoders):
                rows = cell[cell["encoder"] == enc]
                if rows.empty:
                    continue
                _violin(ax, i, rows, enc, summary, n_resamples, seed)
            if cell.empty:
                mark_empty(ax, "no evaluation")
            else:
                ax.set_xticks(range(len(encoders)), [encoder_label(e) for e in encoders], rotation=30, ha="right")
                ax.set_xlim(-0.6, len(encoders) - 0.4)
                ax.grid(axis="y", alpha=0.3)
            if r == 0:
                # Wrapped to the panel: long conditions (paper+hold+unannounced) would run into the next one.
                ax.set_title(textwrap.fill(condition_title(cond, "evaluated under"), int(11 * panel_width)),
                             fontsize=10)
            if c == 0:
                ax.set_ylabel(f"{env}\nepisodic return")
            if r < len(envs) - 1 and not cell.empty:
                ax.tick_params(labelbottom=False)
    if train_failure is not None:
        fig.suptitle("agents " + condition_title(train_failure, "trained under"), fontsize=11)
    fig.tight_layout()
    return save_figure(fig, path)


def _violin(ax, pos: int, rows: pd.DataFrame, enc: str, summary, n_resamples: int, seed: int) -> None:
    values = rows["return"].to_numpy(float)
    color = encoder_color(enc)
    if np.ptp(values) > 0:  # a violin of a constant sample has no width
        parts = ax.violinplot([values], positions=[pos], widths=0.8, showextrema=False)
        for body in parts["bodies"]:
            body.set_facecolor(color)
            body.set_edgecolor(color)
            body.set_alpha(0.55)
    else:
        ax.hlines(values[0], pos - 0.3, pos + 0.3, color=color, lw=2)
    med, low, high = _median_ci(rows, summary, n_resamples, seed)
    ax.errorbar([pos], [med], yerr=[[med - low], [high - med]], fmt="o", color="black", ms=4, capsize=3,
                lw=1.2)


def _median_ci(rows: pd.DataFrame, summary, n_resamples: int, seed: int) -> tuple[float, float, float]:
    first = rows.iloc[0]
    if summary is not None:
        keys = ["env", "encoder", "train_failure", "eval_failure"]
        hit = summary[np.logical_and.reduce([summary[k] == first[k] for k in keys])]
        if len(hit):
            first_hit = hit.iloc[0]
            return (float(first_hit["median"]), float(first_hit["median_strat_low"]),
                    float(first_hit["median_strat_high"]))
    groups = [g["return"].to_numpy(float) for _, g in rows.groupby(_seed_key(rows))]
    est = stats.stratified_bootstrap_ci(groups, n_resamples=n_resamples, seed=seed)
    return est.estimate, est.low, est.high


# -------------------------------------------------------------------------------- training curves


def training_curves_figure(
    metrics_df: pd.DataFrame, path: Path | str, smooth: int | None = None
) -> list[Path]:
    """Training curves (the paper's Figures 2 and 4): rows = envs, columns = training condition.

    ``metrics_df`` is metrics.csv of each run with its env, encoder and train_failure (and run) added.
    At each global_step the median and quartiles of episodic_return are taken across seeds (seeds share
    iterations, so they align on global_step; seeds without a finished episode there are skipped), then
    smoothed with a trailing rolling mean over ``smooth`` iterations (default: 1/40 of the iterations).
    Lines: median; band: inter-quartile range.
    """
    _require(metrics_df, ["env", "encoder", "train_failure", "seed", "global_step", "episodic_return"],
             "metrics table")
    df = metrics_df.dropna(subset=["episodic_return"])
    if df.empty:
        raise ValueError("metrics table has no finished episodes (episodic_return is empty everywhere)")
    envs, conds = env_order(df["env"]), condition_order(df["train_failure"])
    encoders = encoder_order(df["encoder"])
    fig, axes = _grid(len(envs), len(conds), 4.2, 2.6)
    for r, env in enumerate(envs):
        for c, cond in enumerate(conds):
            ax = axes[r, c]
            cell = df[(df["env"] == env) & (df["train_failure"] == cond)]
            for enc in encoders:
                rows = cell[cell["encoder"] == enc]
                if rows.empty:
                    continue
                steps, med, q25, q75 = _curve(rows, smooth)
                color = encoder_color(enc)
                ax.plot(steps, med, color=color, lw=1.6)
                ax.fill_between(steps, q25, q75, color=color, alpha=0.2, lw=0)
            if cell.empty:  # an EngFormatter on the empty 0-1 range would print milli-steps
                mark_empty(ax)
            else:
                ax.xaxis.set_major_formatter(EngFormatter(sep=""))
                ax.grid(alpha=0.3)
            if r == 0:
                ax.set_title(condition_title(cond, "trained under"), fontsize=10)
            if c == 0:
                ax.set_ylabel(f"{env}\nepisodic return")
            if r == len(envs) - 1:
                ax.set_xlabel("environment steps per seed")
    _legend(fig, encoders, kind="line")
    fig.tight_layout()
    return save_figure(fig, path)


def _curve(rows: pd.DataFrame, smooth: int | None) -> tuple[np.ndarray, ...]:
    wide = rows.pivot_table(index="global_step", columns=_seed_key(rows), values="episodic_return",
                            aggfunc="mean").sort_index()
    window = smooth if smooth is not None else max(1, round(len(wide) / 40))
    if window < 1:
        raise ValueError(f"smooth must be >= 1 iteration, got {smooth}")
    q = wide.quantile([0.25, 0.5, 0.75], axis=1).T  # NaN (seed without an episode) is skipped
    q = q.rolling(window, min_periods=1).mean()
    return wide.index.to_numpy(), q[0.5].to_numpy(), q[0.25].to_numpy(), q[0.75].to_numpy()


# ------------------------------------------------------------------------------------------ retention


def retention_figure(table: pd.DataFrame, path: Path | str, ylabel: str = "retention (partial / full)",
                     null: float = 1.0) -> list[Path]:
    """Retention as bars per env and encoder with CI error bars, one panel per condition.

    ``table`` has columns env, encoder, estimate, low, high and optionally condition (the partial
    failure condition) and measure (``normalized`` bars are hatched: (partial − random) / (full − random)
    where the ratio is undefined). NaN estimates (undefined) are left out, and so is a condition with none
    defined: no panel is drawn empty. ``ylabel`` and ``null`` (the dashed line) serve another measure
    (the return loss: null 0).
    """
    _require(table, ["env", "encoder", "estimate", "low", "high"], "retention table")
    table = table if "condition" in table.columns else table.assign(condition="partial")
    table = table if "measure" in table.columns else table.assign(measure="ratio")
    table = table[np.isfinite(table["estimate"].to_numpy(float))]
    if table.empty:
        raise ValueError("no defined retention to draw (every estimate is undefined)")
    conds = condition_order(table["condition"])
    envs, encoders = env_order(table["env"]), encoder_order(table["encoder"])
    width = 0.8 / len(encoders)
    panel_width = max(4.0, 0.3 * len(envs) * len(encoders) + 1.5)
    fig, axes = plt.subplots(1, len(conds), figsize=(panel_width * len(conds), 3.2), squeeze=False,
                             sharey=True)
    for c, cond in enumerate(conds):
        ax = axes[0, c]
        sub = table[table["condition"] == cond]
        for i, enc in enumerate(encoders):
            rows = sub[sub["encoder"] == enc].set_index("env").reindex(envs)
            x = np.arange(len(envs)) + (i - (len(encoders) - 1) / 2) * width
            est, low, high = (rows[k].to_numpy(float) for k in ("estimate", "low", "high"))
            ok = np.isfinite(est)
            hatch = (rows["measure"] == "normalized").to_numpy()
            for sel, pattern in ((ok & ~hatch, None), (ok & hatch, "//")):
                ax.bar(x[sel], est[sel], width * 0.9, color=encoder_color(enc), alpha=0.8, hatch=pattern,
                       edgecolor="white" if pattern else None)
            err = np.isfinite(low) & np.isfinite(high) & ok
            ax.errorbar(x[err], est[err], yerr=[est[err] - low[err], high[err] - est[err]], fmt="none",
                        ecolor="black", capsize=2, lw=1)
        ax.axhline(null, color="gray", ls="--", lw=1)
        ax.set_xticks(range(len(envs)), envs)
        ax.set_title(textwrap.fill(condition_title(cond), int(11 * panel_width)), fontsize=10)
        ax.grid(axis="y", alpha=0.3)
        if c == 0:
            ax.set_ylabel(ylabel)
    _legend(fig, encoders)
    fig.tight_layout()
    return save_figure(fig, path)
