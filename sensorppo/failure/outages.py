"""Outage lengths of an observed feature: the exact law from the chain, eq. (2)'s geometric law, and the
lengths in a simulated mask.

A feature ``i`` in group ``g`` is observed iff ``(z_i, y_g) = (1, 1)``. Its outage is a stay of the
four-state chain ``(z_i, y_g)`` in the three down states. Entering them from ``(1, 1)`` with law ``a``
(the one-step law from ``(1, 1)`` restricted to the down states, normalised), the outage length is
phase-type: ``P(L = n) = a Q^(n-1) r``, with ``Q`` the transitions among the down states and ``r`` the
probabilities of leaving them. Its mean is ``1 / p_recover_stationary`` (renewal-reward). Eq. (2)
approximates the law by a geometric one with success probability ``p_recover_eff``; it is exact when one
layer never fails (``iid-dropout``, ``flicker``): then ``x`` itself is a two-state chain.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from sensorppo.failure.features import feature_models
from sensorppo.failure.model import FailureParams


def _two_state(p_fail: float, p_recover: float) -> np.ndarray:
    """Transition matrix over (down, up)."""
    return np.array([[1.0 - p_recover, p_recover], [p_fail, 1.0 - p_fail]])


def outage_length_pmf(params: FailureParams, n_max: int) -> np.ndarray:
    """Exact ``P(L = n)`` for ``n = 1..n_max`` of an observed feature's outage (stationary regime).

    All zeros when outages never start (``p_fail_eff = 0``); the tail beyond ``n_max`` is left out. With
    rates per sensor or group: the law of an outage drawn from all the observed features' outages, the
    mixture of each feature's law weighted by how often its outages start (:func:`feature_mixture`).
    """
    if n_max < 1:
        raise ValueError(f"n_max must be >= 1, got {n_max}")
    if params.heterogeneous:
        return feature_mixture(params, lambda m: outage_length_pmf(m, n_max))
    if params.p_fail_eff == 0.0:
        return np.zeros(n_max)
    # Joint chain over (z, y) in the order (0,0), (0,1), (1,0), (1,1): kron of the two layers.
    joint = np.kron(_two_state(params.p_fail, params.p_recover),
                    _two_state(params.p_group_fail, params.p_group_recover))
    down, up = [0, 1, 2], 3
    entry = joint[up, down] / joint[up, down].sum()
    q, exit_ = joint[np.ix_(down, down)], joint[down, up]
    out = np.empty(n_max)
    state = entry
    for n in range(n_max):
        out[n] = state @ exit_
        state = state @ q
    return out


def feature_mixture(params: FailureParams, law: Callable[[FailureParams], np.ndarray]) -> np.ndarray:
    """``sum_i w_i law(model_i)`` over the observed features, ``w_i`` proportional to the rate at which
    feature ``i``'s outages start in the stationary regime, ``pi_x,i * p_fail_eff,i``."""
    assert params.dim is not None  # a model with per-feature rates knows its features
    keep = params.observed(params.dim)
    models = [m for m, k in zip(feature_models(params, params.dim), keep, strict=True) if k]
    weights = np.array([m.pi_x * m.p_fail_eff for m in models])
    if not models or weights.sum() == 0.0:
        return np.zeros_like(law(models[0] if models else params))
    return np.einsum("i,in->n", weights / weights.sum(), np.stack([law(m) for m in models]))


def geometric_pmf(p: float, n_max: int) -> np.ndarray:
    """``P(L = n) = (1 - p)^(n-1) p`` for ``n = 1..n_max``: eq. (2)'s law with ``p = p_recover_eff``."""
    n = np.arange(1, n_max + 1)
    return (1.0 - p) ** (n - 1) * p


def outage_lengths(masks: np.ndarray, features: np.ndarray | None = None) -> np.ndarray:
    """Lengths of the complete outages (runs of 0) in ``masks [T, d]``, over ``features`` (default all).

    Runs that touch the first or the last step are left out: their length is censored.
    """
    m = np.asarray(masks) > 0
    cols = range(m.shape[1]) if features is None else np.asarray(features).reshape(-1)
    lengths: list[np.ndarray] = []
    for i in cols:
        up = np.concatenate([[True], m[:, i], [True]]).astype(np.int8)
        edges = np.diff(up)
        starts, ends = np.flatnonzero(edges == -1), np.flatnonzero(edges == 1)
        keep = (starts > 0) & (ends < m.shape[0])
        lengths.append((ends - starts)[keep])
    return np.concatenate(lengths) if lengths else np.zeros(0, dtype=np.int64)


__all__ = ["feature_mixture", "geometric_pmf", "outage_length_pmf", "outage_lengths"]
