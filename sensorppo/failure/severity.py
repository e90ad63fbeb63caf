"""Failure chains rescaled to a target availability: the severity axis of the bound's sweep and of the
evaluation's robustness curves.

A severity scales both failure probabilities (``p_fail`` and ``p_group_fail``) of a base failure model
by a factor s >= 0 (each capped at 1); the recovery probabilities, the groups, the hidden features and
the fault mode stay fixed. s = 0 is the failure-free model (pi_x = 1). pi_x decreases in s, so the s of
a requested pi_x is found by bisection (:func:`severity_for_pi_x`). A model with rates per sensor or group
scales every failure probability by s, and its pi_x is the mean availability of its observed features.
"""

from __future__ import annotations

from dataclasses import replace

from sensorppo.failure.features import failure_probabilities, scale_failures
from sensorppo.failure.model import FailureParams


def scaled_failure(base: FailureParams, scale: float) -> FailureParams:
    """``base`` with p_fail and p_group_fail multiplied by ``scale`` (capped at 1); with rates per sensor or
    group, every failure probability (:func:`sensorppo.failure.features.scale_failures`)."""
    if not scale >= 0.0:
        raise ValueError(f"scale must be >= 0, got {scale}")
    if base.heterogeneous:
        return scale_failures(base, scale)
    return replace(base, p_fail=min(1.0, base.p_fail * scale),
                   p_group_fail=min(1.0, base.p_group_fail * scale))


def severity_for_pi_x(base: FailureParams, target: float, tol: float = 1e-10) -> FailureParams:
    """The scaled model (see :func:`scaled_failure`) whose availability pi_x equals ``target``.

    The bisection stops when the scale is known to ``tol`` relative (``tol`` absolute below 1); pi_x
    moves by less than the scale does, so the result's pi_x is within about ``tol`` of ``target``.
    """
    if not 0.0 < target <= 1.0:
        raise ValueError(f"target pi_x must be in (0, 1], got {target}")
    if target == 1.0:
        return scaled_failure(base, 0.0)
    rates = [p for p in failure_probabilities(base) if p > 0.0]
    if not rates:
        raise ValueError("the base failure model never fails (p_fail = p_group_fail = 0); nothing to scale")
    hi = 1.0 / min(rates)  # every nonzero failure probability reaches 1 here
    floor = scaled_failure(base, hi).pi_x
    if target < floor:
        raise ValueError(
            f"pi_x = {target} is out of reach by scaling the failure probabilities of this model "
            f"(the lowest is {floor:.4f}, with every failure probability at 1)"
        )
    lo = 0.0  # pi_x decreases in the scale: pi_x(lo) >= target >= pi_x(hi)
    while hi - lo > tol * max(1.0, hi):
        mid = 0.5 * (lo + hi)
        if scaled_failure(base, mid).pi_x > target:
            lo = mid
        else:
            hi = mid
    return scaled_failure(base, 0.5 * (lo + hi))


__all__ = ["scaled_failure", "severity_for_pi_x"]
