"""The bound over a range of failure severities, optionally beside the measured degradation, and its figure.

A severity scales both failure probabilities (``p_fail`` and ``p_group_fail``) of a base failure model
by a factor s >= 0 (each capped at 1); recovery probabilities and groups stay fixed. s = 0 is the
failure-free model (pi_x = 1); s is found by bisection for each requested pi_x. The rescaling lives in
:mod:`sensorppo.failure.severity`, shared with the evaluation's robustness curves.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sensorppo.bound.estimate import tau_for_mask_chain
from sensorppo.bound.labels import CERTIFIED, tau_label
from sensorppo.bound.measure import RolloutFn, measured_degradation
from sensorppo.bound.theorem import ArrayLike, compute_bound
from sensorppo.failure import FailureParams
from sensorppo.failure.severity import scaled_failure, severity_for_pi_x  # noqa: F401  (also the bound's names)


def sweep_severities(
    base: FailureParams,
    obs_dim: int,
    B: ArrayLike,
    h: ArrayLike,
    L_pi: float,
    L_Q: float,
    gamma: float,
    delta: float,
    pi_x_values: Sequence[float] | None = None,
    tau_source: str = "exact",
    rollout_factory: Callable[[FailureParams], RolloutFn] | None = None,
    env_seeds: Sequence[int] | None = None,
    n_features: int | None = None,
    labels: dict[str, str] | None = None,
) -> list[dict[str, Any]]:
    """One row per severity: the failure model, both tau values and every bound term, plus the measured
    discounted loss and return gap (with bootstrap CIs) when ``rollout_factory(params)`` is given.

    The constants B, h, L_pi, L_Q stay fixed across severities (they are estimated once). ``obs_dim`` is
    the number of features the failure chain acts on (for tau); ``n_features`` the length of the bound's
    per-sensor arrays when it differs (policy inputs with the mask appended: 2 * obs_dim, each mask bit
    sharing its feature's pi_x). Every row carries ``labels``: those given for the constants (see
    :mod:`sensorppo.bound.labels`), pi_x certified (the scaled model's closed form) and tau's by its source.
    """
    if tau_source not in ("exact", "spectral"):
        raise ValueError(f"tau_source must be 'exact' or 'spectral', got {tau_source!r}")
    if rollout_factory is not None and not env_seeds:
        raise ValueError("a rollout_factory needs env_seeds for the measured side")
    values = np.linspace(1.0, 0.5, 6) if pi_x_values is None else np.asarray(pi_x_values, dtype=np.float64)
    n = obs_dim if n_features is None else n_features
    if n % obs_dim:
        raise ValueError(f"n_features ({n}) must be a multiple of obs_dim ({obs_dim})")
    row_labels = {**(labels or {}), "pi_x": CERTIFIED, "tau": tau_label(tau_source)}
    rows = []
    for target in values:
        params = severity_for_pi_x(base, float(target))
        tau_info = tau_for_mask_chain(params, obs_dim)
        tau = float(tau_info[f"tau_{tau_source}"])
        # Each feature's own availability (equal with shared rates); mask bits share their feature's.
        pi_x = np.tile(params.availability(obs_dim) if params.heterogeneous else np.full(obs_dim, params.pi_x),
                       n // obs_dim)
        terms = compute_bound(gamma, delta, pi_x, B, h, L_pi, L_Q, tau, n_sensors=n)
        row: dict[str, Any] = {
            "pi_x": params.pi_x, "p_fail": params.p_fail, "p_group_fail": params.p_group_fail,
            "p_recover": params.p_recover, "p_group_recover": params.p_group_recover,
            "tau_spectral": tau_info["tau_spectral"], "tau_exact": tau_info["tau_exact"],
            "tau_source": tau_source, **terms.to_json(), "labels": dict(row_labels),
        }
        if rollout_factory is not None:
            assert env_seeds is not None
            m = measured_degradation(rollout_factory(params), env_seeds, gamma)
            row.update(
                measured_loss=m["discounted_loss"]["mean"], measured_loss_low=m["discounted_loss"]["ci_low"],
                measured_loss_high=m["discounted_loss"]["ci_high"], measured_gap=m["return_gap"]["mean"],
                measured_gap_low=m["return_gap"]["ci_low"], measured_gap_high=m["return_gap"]["ci_high"],
            )
        rows.append(row)
    return rows


def _float(v: Any) -> float:
    return math.inf if v == "inf" else float(v)


def sweep_figure(rows: Sequence[dict[str, Any]], path: str | Path) -> list[Path]:
    """Plot the mean bound, the high-probability total and (if present) the measured discounted loss
    against pi_x; writes ``path`` as PNG and PDF and returns both paths. The y axis is logarithmic when
    the positive values span more than 1.5 decades (non-positive points are then left out)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not rows:
        raise ValueError("no sweep rows to plot")
    x = np.array([r["pi_x"] for r in rows])
    mean_b = np.array([_float(r["mean_bound"]) for r in rows])
    total = np.array([_float(r["total"]) for r in rows])
    fig, ax = plt.subplots(figsize=(5.0, 3.6))
    ax.plot(x, mean_b, "o-", label=r"mean bound on $\mu_S$")
    ax.plot(x, total, "s--", label=r"high-probability bound ($1-\delta$)")
    plotted = [mean_b, total]
    if "measured_loss" in rows[0]:
        m = np.array([r["measured_loss"] for r in rows])
        lo = np.array([r["measured_loss_low"] for r in rows])
        hi = np.array([r["measured_loss_high"] for r in rows])
        ax.errorbar(x, m, yerr=[m - lo, hi - m], fmt="^-", capsize=3, label="measured discounted loss")
        plotted.append(m)
    pos = np.concatenate(plotted)
    pos = pos[np.isfinite(pos) & (pos > 0)]
    if pos.size and pos.max() / pos.min() > 10**1.5:
        ax.set_yscale("log", nonpositive="mask")
    ax.set_xlabel(r"sensor availability $\pi_x$")
    ax.set_ylabel("discounted return loss")
    ax.invert_xaxis()  # left to right: more severe failures
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    base = Path(path)
    base.parent.mkdir(parents=True, exist_ok=True)
    out = [base.with_suffix(".png"), base.with_suffix(".pdf")]
    for p in out:
        fig.savefig(p, dpi=150)
    plt.close(fig)
    return out
