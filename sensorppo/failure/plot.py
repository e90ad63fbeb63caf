"""``sensorppo failure --plot``: one episode's mask as a sensors x time heatmap, and the outage lengths of a
long simulation against their exact law and eq. (2)'s geometric law.

Drawn with matplotlib's Agg canvas directly (no pyplot), so it works without a display and leaves the
global backend alone. The figure only shows simulated masks and closed forms from
:mod:`sensorppo.failure.outages`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sensorppo.failure.model import FailureParams
from sensorppo.failure.outages import feature_mixture, geometric_pmf, outage_length_pmf, outage_lengths
from sensorppo.failure.process import MaskProcess, failure_rng


def simulate_masks(params: FailureParams, obs_dim: int, steps: int, rng: np.random.Generator,
                   start: str = "stationary") -> np.ndarray:
    """``steps`` consecutive masks ``[steps, obs_dim]`` of one process (the first from ``reset``)."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    process = MaskProcess(params, obs_dim, rng, start=start)
    out = np.empty((steps, obs_dim), dtype=np.float32)
    out[0] = process.reset()
    for t in range(1, steps):
        out[t] = process.step()
    return out


def _heatmap(ax, params: FailureParams, masks: np.ndarray) -> None:
    from matplotlib.colors import ListedColormap

    d = masks.shape[1]
    groups = params.group_index(d)
    order = np.lexsort((np.arange(d), groups))  # features grouped, in index order within a group
    ax.imshow(masks[:, order].T, aspect="auto", interpolation="nearest", vmin=0, vmax=1,
              cmap=ListedColormap(["#c0392b", "#eeeeee"]))
    hidden = set(params.hidden)
    label = [params.names[i] if params.names else str(i) for i in range(d)]
    ax.set_yticks(range(d), [f"{label[i]}{' (hidden)' if i in hidden else ''}" for i in order], fontsize=6)
    for row in np.flatnonzero(np.diff(groups[order])) + 0.5:
        ax.axhline(row, color="black", lw=1.2)
    for j in range(params.n_groups):
        rows = np.flatnonzero(groups[order] == j)
        name = params.group_names[j] if params.group_names else f"group {j}"
        ax.text(1.005, 1 - (rows.mean() + 0.5) / d, name, transform=ax.transAxes, fontsize=7, va="center")
    ax.set_xlabel("step")
    ax.set_ylabel("feature (by group)")
    ax.set_title(f"one episode's mask ({masks.shape[0]} steps; red: down), availability "
                 f"{masks.mean():.3f}", fontsize=9)


def _histogram(ax, params: FailureParams, masks: np.ndarray) -> None:
    observed = np.flatnonzero(params.observed(masks.shape[1]))
    lengths = outage_lengths(masks, observed)
    if lengths.size == 0:
        ax.text(0.5, 0.5, "no outages of observed features", ha="center", va="center", transform=ax.transAxes)
        ax.set_axis_off()
        return
    n_max = max(10, int(np.quantile(lengths, 0.999)))
    counts = np.bincount(np.minimum(lengths, n_max + 1), minlength=n_max + 2)[1:n_max + 1]
    n = np.arange(1, n_max + 1)
    ax.bar(n, counts / lengths.size, width=0.8, color="#95a5a6",
           label=f"simulated ({lengths.size} outages, mean {lengths.mean():.2f})")
    ax.plot(n, outage_length_pmf(params, n_max), "o-", color="#2c3e50", ms=3,
            label=f"exact (chain), mean {params.mean_outage:.2f}")
    p_eff = params.p_recover_eff
    if params.heterogeneous:  # each feature's eq. 2 law, mixed as the exact laws are
        ax.plot(n, feature_mixture(params, lambda m: geometric_pmf(m.p_recover_eff, n_max)), "--",
                color="#e67e22", label="geometric, eq. 2 per feature, mixed")
    elif p_eff > 0:
        ax.plot(n, geometric_pmf(p_eff, n_max), "--", color="#e67e22",
                label=f"geometric, eq. 2 (p = {p_eff:.3f}), mean {1 / p_eff:.2f}")
    ax.set_yscale("log")
    ax.set_xlabel("outage length (steps)")
    ax.set_ylabel("probability")
    ax.set_title("outage lengths of observed features", fontsize=9)
    ax.legend(fontsize=7)


def plot_failure(params: FailureParams, obs_dim: int, path: str | Path, *, steps: int = 1000,
                 hist_steps: int = 100_000, seed: int = 0, start: str = "stationary", title: str = "") -> Path:
    """Write the figure to ``path`` (format from its suffix); returns the path.

    The heatmap is one episode of ``steps`` steps from ``failure_rng(seed)``; the histogram counts the
    complete outages of the observed features in ``hist_steps`` steps from ``failure_rng(seed, stream=2)``.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    episode = simulate_masks(params, obs_dim, steps, failure_rng(seed), start)
    long_run = simulate_masks(params, obs_dim, hist_steps, failure_rng(seed, stream=2), start)
    fig = Figure(figsize=(11, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    heat, hist = fig.subplots(1, 2, width_ratios=[1.6, 1])
    _heatmap(heat, params, episode)
    _histogram(hist, params, long_run)
    if title:
        fig.suptitle(title, fontsize=10)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150)
    return path


__all__ = ["plot_failure", "simulate_masks"]
