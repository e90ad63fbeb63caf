"""Theorem 5.1 (high-probability reward-degradation bound) as pure closed forms.

With probability at least ``1 - delta`` the discounted loss ``S = sum_t gamma^t |Delta_t|`` satisfies

    S <= mu_S + C_max * min{sqrt(2 tau / (1 - gamma^2) ln(2/delta)) + (4/3) tau ln(2/delta), 1/(1 - gamma)}

    C_max = L_Q * L_pi * sum_i B_i,        mu_S <= L_Q * L_pi / (1 - gamma) * sum_i (1 - pi_x,i) * h_i.

The mean bound is the theorem's statement. The appendix proof, Step 4, writes one more factor
``1/(1 - gamma)`` in front of the sum over t; summing ``gamma^t`` once gives the statement, which is what
is implemented here. ``total`` is ``mean_bound + deviation``: the mean bound stands in for ``mu_S``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

ArrayLike = float | Sequence[float] | np.ndarray


@dataclass(frozen=True)
class BoundTerms:
    """Every term of the bound for one set of constants (all in units of discounted return)."""

    gamma: float
    delta: float
    tau: float
    n_sensors: int
    c_max: float
    """L_Q * L_pi * sum_i B_i: the worst per-step loss."""
    mean_bound: float
    """L_Q * L_pi / (1 - gamma) * sum_i (1 - pi_x,i) h_i: the bound on mu_S = E[S]."""
    sqrt_term: float
    """C_max * sqrt(2 tau / (1 - gamma^2) * ln(2/delta))."""
    linear_term: float
    """(4/3) * C_max * tau * ln(2/delta)."""
    bernstein_u: float
    """sqrt_term + linear_term: the paper's convenient root of the Bernstein tail."""
    cap: float
    """C_max / (1 - gamma): the deterministic cap on S - mu_S (Step 0)."""
    capped: bool
    """True when the min took the 1/(1 - gamma) side."""
    deviation: float
    """C_max * min{sqrt(...) + (4/3) tau ln(2/delta), 1/(1 - gamma)}."""
    total: float
    """mean_bound + deviation."""

    def to_json(self) -> dict[str, Any]:
        """Plain dict with the keys c_max, mean_bound, sqrt_term, linear_term, deviation, total and extras."""
        return {k: _json_number(v) for k, v in asdict(self).items()}


def _json_number(v: Any) -> Any:
    # JSON has no inf; keep it readable and round-trippable through float("inf").
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return v


def _scale(c: float, x: float) -> float:
    """``c * x`` with ``0 * inf = 0``: a zero leverage constant removes the term whatever tau is."""
    return 0.0 if c == 0.0 else c * x


def _check_open_unit(name: str, value: float) -> float:
    value = float(value)
    if not 0.0 < value < 1.0:  # also rejects NaN
        raise ValueError(f"{name} must be in the open interval (0, 1), got {value}")
    return value


def _check_nonneg(name: str, value: float, allow_inf: bool = False) -> float:
    value = float(value)
    if math.isnan(value) or value < 0.0 or (math.isinf(value) and not allow_inf):
        allowed = "a nonnegative number (inf allowed)" if allow_inf else "a finite nonnegative number"
        raise ValueError(f"{name} must be {allowed}, got {value}")
    return value


def _per_sensor(values: dict[str, ArrayLike], n_sensors: int | None) -> tuple[dict[str, np.ndarray], int]:
    """Broadcast scalars and length-d arrays to a common length d; reject mismatched lengths."""
    arrays = {k: np.atleast_1d(np.asarray(v, dtype=np.float64)) for k, v in values.items()}
    for k, a in arrays.items():
        if a.ndim != 1:
            raise ValueError(f"{k} must be a scalar or a 1-D per-sensor array, got shape {a.shape}")
        if a.size == 0:
            raise ValueError(f"{k} is empty; give one value per sensor or a single value for all")
    lengths = {k: a.size for k, a in arrays.items() if a.size > 1}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"per-sensor arrays have mismatched lengths: {lengths}")
    if lengths:
        d = next(iter(lengths.values()))
        if n_sensors is not None and n_sensors != d:
            raise ValueError(f"n_sensors={n_sensors} but the per-sensor arrays have length {d}")
    elif n_sensors is None:
        raise ValueError(
            "pi_x, B and h are all scalars, so the number of sensors is unknown; pass n_sensors "
            "(the observation dimension) or per-sensor arrays"
        )
    else:
        d = int(n_sensors)
    if d < 1:
        raise ValueError(f"n_sensors must be >= 1, got {d}")
    return {k: np.broadcast_to(a, (d,)).copy() for k, a in arrays.items()}, d


def deviation_factor(gamma: float, delta: float, tau: float) -> tuple[float, float, bool]:
    """``(sqrt(2 tau/(1-gamma^2) ln(2/delta)), (4/3) tau ln(2/delta), capped)``, before the C_max factor."""
    log_term = math.log(2.0 / delta)
    sqrt_part = math.sqrt(2.0 * tau / (1.0 - gamma**2) * log_term)
    linear_part = 4.0 / 3.0 * tau * log_term
    return sqrt_part, linear_part, sqrt_part + linear_part > 1.0 / (1.0 - gamma)


def compute_bound(
    gamma: float,
    delta: float,
    pi_x: ArrayLike,
    B: ArrayLike,
    h: ArrayLike,
    L_pi: float,
    L_Q: float,
    tau: float,
    n_sensors: int | None = None,
) -> BoundTerms:
    """Evaluate every term of Theorem 5.1.

    ``pi_x``, ``B`` and ``h`` are per-sensor arrays of one common length d, or scalars broadcast to it;
    when all three are scalars, ``n_sensors`` gives d. ``tau`` may be ``inf`` (a chain that never mixes),
    in which case the min takes the ``1/(1 - gamma)`` side.
    """
    gamma = _check_open_unit("gamma", gamma)
    delta = _check_open_unit("delta", delta)
    L_pi = _check_nonneg("L_pi", L_pi)
    L_Q = _check_nonneg("L_Q", L_Q)
    tau = _check_nonneg("tau", tau, allow_inf=True)
    arrays, d = _per_sensor({"pi_x": pi_x, "B": B, "h": h}, n_sensors)
    px, b, hh = arrays["pi_x"], arrays["B"], arrays["h"]
    if np.isnan(px).any() or (px < 0).any() or (px > 1).any():
        raise ValueError(f"pi_x must lie in [0, 1] for every sensor, got {px.tolist()}")
    for name, a in (("B", b), ("h", hh)):
        if not np.isfinite(a).all() or (a < 0).any():
            raise ValueError(f"{name} must be finite and nonnegative for every sensor, got {a.tolist()}")
    # h_i is a mean of |h_i(S)| and B_i its bound (Assumption 1), so h_i <= B_i.
    bad = np.flatnonzero(hh > b * (1 + 1e-9) + 1e-12)
    if bad.size:
        raise ValueError(f"h_i must not exceed B_i (h is a mean of |h_i|, B its bound); violated at "
                         f"sensors {bad.tolist()}")

    lipschitz = L_Q * L_pi
    c_max = lipschitz * float(b.sum())
    mean_bound = lipschitz / (1.0 - gamma) * float(((1.0 - px) * hh).sum())
    sqrt_part, linear_part, capped = deviation_factor(gamma, delta, tau)
    factor = 1.0 / (1.0 - gamma) if capped else sqrt_part + linear_part
    deviation = _scale(c_max, factor)
    return BoundTerms(
        gamma=gamma, delta=delta, tau=tau, n_sensors=d, c_max=c_max, mean_bound=mean_bound,
        sqrt_term=_scale(c_max, sqrt_part), linear_term=_scale(c_max, linear_part),
        bernstein_u=_scale(c_max, sqrt_part + linear_part), cap=c_max / (1.0 - gamma), capped=capped,
        deviation=deviation, total=mean_bound + deviation,
    )


def bernstein_tail(u: float, c_max: float, gamma: float, tau: float) -> float:
    """The Step-2 tail bound on P(S - mu_S >= u).

    exp(-u^2 / (2 tau C_max^2 / (1 - gamma^2) + (4/3) C_max tau u)); 1 for u <= 0.
    """
    gamma = _check_open_unit("gamma", gamma)
    c_max = _check_nonneg("c_max", c_max)
    tau = _check_nonneg("tau", tau, allow_inf=True)
    u = float(u)
    if u <= 0.0:
        return 1.0
    denom = 2.0 * tau * c_max**2 / (1.0 - gamma**2) + 4.0 / 3.0 * c_max * tau * u if c_max > 0 else 0.0
    if denom == 0.0:  # no variability: S equals its mean
        return 0.0
    return math.exp(-(u**2) / denom)


def bernstein_u(c_max: float, gamma: float, tau: float, delta: float) -> float:
    """The paper's convenient u = C_max sqrt(2 tau/(1-gamma^2) ln(2/delta)) + (4/3) C_max tau ln(2/delta).

    ``bernstein_tail(u) <= delta/2`` for this u (it is at least the exact root, see
    :func:`bernstein_u_exact`, because sqrt(x + y) <= sqrt(x) + sqrt(y)).
    """
    gamma = _check_open_unit("gamma", gamma)
    delta = _check_open_unit("delta", delta)
    c_max = _check_nonneg("c_max", c_max)
    tau = _check_nonneg("tau", tau, allow_inf=True)
    sqrt_part, linear_part, _ = deviation_factor(gamma, delta, tau)
    return _scale(c_max, sqrt_part + linear_part)


def bernstein_u_exact(c_max: float, gamma: float, tau: float, delta: float) -> float:
    """The smallest u with ``bernstein_tail(u) = delta/2``: the positive root of u^2 = L (a + b u).

    With L = ln(2/delta), a = 2 tau C_max^2/(1-gamma^2), b = (4/3) C_max tau:
    u = (L b + sqrt(L^2 b^2 + 4 L a)) / 2.
    """
    gamma = _check_open_unit("gamma", gamma)
    delta = _check_open_unit("delta", delta)
    c_max = _check_nonneg("c_max", c_max)
    tau = _check_nonneg("tau", tau, allow_inf=True)
    if c_max == 0.0 or tau == 0.0:
        return 0.0
    log_term = math.log(2.0 / delta)
    a = 2.0 * tau * c_max**2 / (1.0 - gamma**2)
    b = 4.0 / 3.0 * c_max * tau
    return (log_term * b + math.sqrt((log_term * b) ** 2 + 4.0 * log_term * a)) / 2.0
