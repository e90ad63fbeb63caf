"""Robustness figures drawn from stored tables: return against availability, the fault-mode matrix as a
heatmap, and episode traces.

Like :mod:`sensorppo.analysis.figures`, nothing here evaluates: each function reads a table (or saved
traces) and writes a PNG and a PDF, with the encoders' shared order and colours.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only, no display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from sensorppo.analysis.figures import _legend, _require, save_figure  # noqa: E402
from sensorppo.analysis.names import (  # noqa: E402
    condition_order,
    condition_title,
    encoder_color,
    encoder_label,
    encoder_order,
    env_order,
)

OUTAGE_COLOR = "#d62728"


# ---------------------------------------------------------------------------------- robustness curves


def robustness_curves_figure(curves: pd.DataFrame, path: Path | str) -> list[Path]:
    """Return against availability: rows = envs, columns = training condition (and the chains swept),
    one line per encoder through the median at each level, the band its CI (``low``, ``high``).

    ``curves`` has columns env, train_failure, swept, encoder, availability, median, low, high. The x axis
    runs from full availability on the left to the most severe level on the right.
    """
    _require(curves, ["env", "train_failure", "swept", "encoder", "availability", "median", "low", "high"],
             "curve table")
    envs, encoders = env_order(curves["env"]), encoder_order(curves["encoder"])
    columns = _curve_columns(curves)
    fig, axes = plt.subplots(len(envs), len(columns), figsize=(4.2 * len(columns), 3.0 * len(envs)),
                             squeeze=False, sharex=True)
    for r, env in enumerate(envs):
        for c, (trained, swept) in enumerate(columns):
            ax = axes[r, c]
            cell = curves[(curves["env"] == env) & (curves["train_failure"] == trained) & (curves["swept"] == swept)]
            for enc in encoders:
                rows = cell[cell["encoder"] == enc].sort_values("availability")
                if rows.empty:
                    continue
                x = rows["availability"].to_numpy(float)
                color = encoder_color(enc)
                ax.plot(x, rows["median"], "o-", color=color, lw=1.6, ms=3.5)
                ax.fill_between(x, rows["low"], rows["high"], color=color, alpha=0.18, lw=0)
            ax.grid(alpha=0.3)
            if r == 0:
                ax.set_title(f"{condition_title(trained, 'trained under')}\nswept: {swept} chains", fontsize=9)
            if c == 0:
                ax.set_ylabel(f"{env}\nmedian return")
            if r == len(envs) - 1:
                ax.set_xlabel(r"sensor availability $\pi_x$")
    axes[0, 0].invert_xaxis()  # shared x: left to right, more severe failures
    _legend(fig, encoders, kind="line")
    fig.tight_layout()
    return save_figure(fig, path)


def _curve_columns(curves: pd.DataFrame) -> list[tuple[str, str]]:
    pairs = set(zip(curves["train_failure"], curves["swept"], strict=True))
    rank = {c: i for i, c in enumerate(condition_order({t for t, _ in pairs}))}
    return sorted(pairs, key=lambda p: (rank[p[0]], p[1]))


# --------------------------------------------------------------------------------------- fault matrix


def fault_matrix_figure(matrix: pd.DataFrame, path: Path | str) -> list[Path]:
    """The fault-mode matrix as heatmaps, one panel per env and training condition: rows = encoders,
    columns = fault mode x mask presentation, each cell the median return written in it. Colours are
    scaled per panel (returns of different envs are not comparable).

    ``matrix`` has columns env, train_failure, encoder, column (the column's label, in display order
    given by ``column_rank``) and median.
    """
    _require(matrix, ["env", "train_failure", "encoder", "column", "column_rank", "median"], "fault matrix")
    panels = [(env, t) for env in env_order(matrix["env"])
              for t in condition_order(matrix.loc[matrix["env"] == env, "train_failure"])]
    n_cols = matrix["column"].nunique()
    n_rows = matrix["encoder"].nunique()
    fig, axes = plt.subplots(len(panels), 1, figsize=(1.1 * n_cols + 2.6, (0.45 * n_rows + 1.4) * len(panels)),
                             squeeze=False)
    for ax, (env, trained) in zip(axes[:, 0], panels, strict=True):
        _matrix_panel(ax, matrix[(matrix["env"] == env) & (matrix["train_failure"] == trained)])
        ax.set_title(f"{env}, {condition_title(trained, 'trained under')}", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def _matrix_panel(ax: Any, cell: pd.DataFrame) -> None:
    cols = cell.sort_values("column_rank").drop_duplicates("column")["column"].tolist()
    encs = encoder_order(cell["encoder"])
    grid = cell.pivot_table(index="encoder", columns="column", values="median", aggfunc="first")
    values = grid.reindex(index=encs, columns=cols).to_numpy(float)
    image = ax.imshow(np.ma.masked_invalid(values), cmap="viridis", aspect="auto")
    lo, hi = np.nanmin(values), np.nanmax(values)
    for (i, j), v in np.ndenumerate(values):
        if np.isfinite(v):
            dark = hi == lo or (v - lo) / (hi - lo) < 0.6  # light text on the dark end of viridis
            ax.text(j, i, f"{v:.0f}", ha="center", va="center", fontsize=8, color="white" if dark else "black")
    ax.set_xticks(range(len(cols)), cols, fontsize=8)
    ax.set_yticks(range(len(encs)), [encoder_label(e) for e in encs])
    plt.colorbar(image, ax=ax, fraction=0.04, pad=0.02, label="median return")


# -------------------------------------------------------------------------------------------- traces


def trace_features(trace: dict[str, Any], n: int = 3) -> list[int]:
    """The features a trace figure shows: the first of each group, then the next ones, ``n`` in all."""
    groups = np.asarray(trace["groups"])
    firsts = [int(np.flatnonzero(groups == g)[0]) for g in np.unique(groups)]
    rest = [i for i in range(groups.size) if i not in firsts]
    return (firsts + rest)[: min(n, groups.size)]


def trace_figure(traces: Sequence[dict[str, Any]], path: Path | str, max_steps: int = 200,
                 n_features: int = 3, title: str = "") -> list[Path]:
    """One column per trace: the reward (with the share of sensors observed), then ``n_features``
    features, each as the policy saw it against its true normalized value, outages shaded. The first
    ``max_steps`` steps are drawn (an outage lasts about a step in the paper setting)."""
    if not traces:
        raise ValueError("no traces to plot")
    if max_steps < 2:
        raise ValueError(f"max_steps must be >= 2, got {max_steps}")
    features = trace_features(traces[0], n_features)
    n_rows = 1 + len(features)
    fig, axes = plt.subplots(n_rows, len(traces), figsize=(4.4 * len(traces), 1.5 * n_rows + 0.6), squeeze=False,
                             sharex="col")
    for c, trace in enumerate(traces):
        steps = min(max_steps, len(trace["rewards"]))
        t = np.arange(steps)
        _reward_panel(axes[0, c], trace, t)
        for r, f in enumerate(features, start=1):
            _feature_panel(axes[r, c], trace, f, t)
            if c == 0:
                axes[r, c].set_ylabel(f"feature {f}\n(normalized)", fontsize=8)
        axes[0, c].set_title(f"{trace['condition']}\nreturn {float(trace['return']):.0f}, "
                             f"{int(trace['length'])} steps (first {steps} drawn)", fontsize=9)
        axes[-1, c].set_xlabel("step")
    axes[0, 0].set_ylabel("reward", fontsize=8)
    handles = [plt.Line2D([], [], color="black", lw=1.2, label="seen by the policy"),
               plt.Line2D([], [], color="gray", lw=1, ls="--", label="true value"),
               plt.Rectangle((0, 0), 1, 1, color=OUTAGE_COLOR, alpha=0.2, label="sensor failed")]
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    # Below the panels: above them it would collide with the title in a one-column figure.
    fig.legend(handles=handles, loc="upper center", ncol=3, frameon=False, bbox_to_anchor=(0.5, 0.0), fontsize=8)
    return save_figure(fig, path)


def outage_spans(down: np.ndarray) -> list[tuple[int, int]]:
    """(start, length) of each run of failed steps; step i covers [i, i + 1), so a one-step outage shows."""
    edges = np.diff(np.concatenate([[0], np.asarray(down, dtype=np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [(int(a), int(b - a)) for a, b in zip(starts, ends, strict=True)]


def _reward_panel(ax: Any, trace: dict[str, Any], t: np.ndarray) -> None:
    ax.plot(t, np.asarray(trace["rewards"])[: t.size], color="black", lw=1.1)
    ax.grid(alpha=0.3)
    share = ax.twinx()
    share.step(t, np.asarray(trace["mask"])[: t.size].mean(axis=1), where="post", color=OUTAGE_COLOR, lw=0.8,
               alpha=0.7)
    share.set_ylim(-0.05, 1.05)
    share.set_ylabel("share observed", fontsize=7, color=OUTAGE_COLOR)
    share.tick_params(labelsize=7, colors=OUTAGE_COLOR)


def _feature_panel(ax: Any, trace: dict[str, Any], f: int, t: np.ndarray) -> None:
    down = np.asarray(trace["mask"])[: t.size, f] < 0.5
    ax.broken_barh(outage_spans(down), (0, 1), color=OUTAGE_COLOR, alpha=0.2, lw=0,
                   transform=ax.get_xaxis_transform())
    ax.plot(t, np.asarray(trace["features"])[: t.size, f], color="gray", lw=1, ls="--")
    ax.plot(t, np.asarray(trace["seen"])[: t.size, f], color="black", lw=1.2, drawstyle="steps-post")
    ax.grid(alpha=0.3)


__all__ = ["fault_matrix_figure", "outage_spans", "robustness_curves_figure", "trace_features", "trace_figure"]
