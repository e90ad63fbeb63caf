"""``sensorppo failure --fit ... --plot FILE``: goodness of fit of the failure process, the log against the
fitted two-layer model and the one-layer (independent sensors) fit.

Three panels, drawn from :func:`sensorppo.failure.fit.report.goodness` only: each sensor's availability,
the outage-length distribution (the model's from masks simulated with the log's episode lengths, so both
are censored alike), and the pairwise co-failure rate P(both down) of every sensor pair, model against log.
Agg canvas directly (no pyplot), as :mod:`sensorppo.failure.plot`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

COLORS = {"log": "#7f8c8d", "two_layer": "#2c3e50", "one_layer": "#e67e22"}
LABELS = {"log": "log", "two_layer": "two-layer fit", "one_layer": "one-layer fit (independent sensors)"}


def _availability(ax, gof: dict[str, Any], names: tuple[str, ...]) -> None:
    x = np.arange(len(names))
    ax.bar(x, gof["availability"]["log"], color=COLORS["log"], width=0.7, label=LABELS["log"])
    for key, marker in (("two_layer", "o"), ("one_layer", "x")):
        ax.plot(x, gof["availability"][key], marker, color=COLORS[key], label=LABELS[key], ms=5)
    low = min(min(v) for k, v in gof["availability"].items())
    ax.set_ylim(max(0.0, low - 0.05), 1.0)
    ax.set_xticks(x, names, rotation=60, ha="right", fontsize=6)
    ax.set_ylabel("availability (fraction observed)")
    ax.set_title("per sensor", fontsize=9)
    ax.legend(fontsize=6, loc="lower left")


def _outages(ax, gof: dict[str, Any]) -> None:
    n_max = gof["n_max"]
    n = np.arange(1, n_max + 1)
    for key in ("log", "two_layer", "one_layer"):
        lengths = np.asarray(gof["outage_length"][key]["lengths"], dtype=np.int64)
        if lengths.size == 0:
            continue
        pmf = np.bincount(np.minimum(lengths, n_max), minlength=n_max + 1)[1:] / lengths.size
        mean = lengths.mean()
        if key == "log":
            ax.bar(n, pmf, width=0.8, color=COLORS[key], label=f"log ({lengths.size} outages, mean {mean:.2f})")
        else:
            tv = gof["outage_length"][key]["tv_to_log"]
            ax.plot(n, pmf, "o-" if key == "two_layer" else "x--", color=COLORS[key], ms=3,
                    label=f"{LABELS[key]}: mean {mean:.2f}, TV {tv:.3f}")
    ax.set_yscale("log")
    ax.set_xlabel(f"outage length (steps; {n_max} = {n_max} or more)")
    ax.set_ylabel("probability")
    ax.set_title("outage lengths (complete outages, all sensors)", fontsize=9)
    ax.legend(fontsize=6)


def _co_failure(ax, gof: dict[str, Any], groups: tuple[tuple[int, ...], ...]) -> None:
    observed = np.asarray(gof["co_failure"]["log"])
    d = len(observed)
    iu = np.triu_indices(d, 1)
    owner = {i: g for g, idx in enumerate(groups) for i in idx}
    same = np.array([owner.get(i, -1) == owner.get(j, -2) for i, j in zip(*iu, strict=True)], dtype=bool)
    hi = 0.0
    for key, marker in (("two_layer", "o"), ("one_layer", "x")):
        model = np.asarray(gof["co_failure"][key])[iu]
        rms = gof["co_failure"][f"rms_{key}"]
        for mask, fill in ((same, "full"), (~same, "none")):
            if mask.any():
                ax.plot(model[mask], observed[iu][mask], marker, color=COLORS[key], ms=4, fillstyle=fill,
                        label=f"{LABELS[key]} ({'same group' if fill == 'full' else 'different groups'})"
                        + (f", RMS {rms:.4f}" if fill == "full" else ""))
        hi = max(hi, float(model.max()) if model.size else 0.0)
    hi = max(hi, float(observed[iu].max()) if iu[0].size else 0.0) * 1.05 + 1e-6
    ax.plot([0, hi], [0, hi], ":", color="black", lw=1)
    ax.set_xlim(0, hi)
    ax.set_ylim(0, hi)
    ax.set_xlabel("model: P(both down)")
    ax.set_ylabel("log: fraction of steps both down")
    ax.set_title("pairwise co-failure, every sensor pair", fontsize=9)
    ax.legend(fontsize=6, loc="lower right")


def plot_fit(gof: dict[str, Any], names: tuple[str, ...], groups: tuple[tuple[int, ...], ...], path: str | Path,
             title: str = "") -> Path:
    """Write the goodness-of-fit figure to ``path`` (format from its suffix); returns the path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(14, 4.4), layout="constrained")
    FigureCanvasAgg(fig)
    ax_av, ax_out, ax_co = fig.subplots(1, 3, width_ratios=[1.1, 1, 1])
    _availability(ax_av, gof, names)
    _outages(ax_out, gof)
    _co_failure(ax_co, gof, groups)
    if title:
        fig.suptitle(title, fontsize=10)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150)
    return path


__all__ = ["plot_fit"]
