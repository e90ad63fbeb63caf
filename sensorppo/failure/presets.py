"""Named failure regimes and the helper that applies per-field overrides to them.

``paper`` is the setting of the paper's experiments. The paper names four more regimes without numbers
(fast individual failures, fast group failures, mixed dynamics, slow recovery with prolonged outages);
the numbers below are ours, chosen so the availability pi_x stays near the paper's (~0.6-0.7) and the
regimes differ in *how* features go missing rather than how often. See docs/failure-model.md.
"""

from __future__ import annotations

from types import MappingProxyType

from sensorppo.failure.model import FailureParams, GroupsSpec

PRESETS: MappingProxyType[str, FailureParams] = MappingProxyType({
    # No failures: the mask is identically 1.
    "none": FailureParams(p_fail=0.0, p_recover=1.0, p_group_fail=0.0, p_group_recover=1.0, groups=3),
    # Paper setting, pi_x ~= 0.614.
    "paper": FailureParams(p_fail=0.01, p_recover=0.90, p_group_fail=0.55, p_group_recover=0.90, groups=3),
    # Frequent one-or-two-step dropouts of single sensors; groups almost never go down.
    "fast-individual": FailureParams(p_fail=0.30, p_recover=0.60, p_group_fail=0.01, p_group_recover=0.50,
                                     groups=3),
    # Frequent short outages of whole groups; single sensors almost never fail.
    "fast-group": FailureParams(p_fail=0.005, p_recover=0.90, p_group_fail=0.30, p_group_recover=0.60,
                                groups=3),
    # Both layers active at moderate rates, outages of a few steps.
    "mixed": FailureParams(p_fail=0.10, p_recover=0.50, p_group_fail=0.10, p_group_recover=0.40, groups=3),
    # Rare failures, long outages (tens of steps): slow mixing.
    "slow-recovery": FailureParams(p_fail=0.01, p_recover=0.05, p_group_fail=0.005, p_group_recover=0.02,
                                   groups=3),
})


def get_preset(name: str) -> FailureParams:
    """The preset called ``name``; unknown names raise a ValueError listing the known ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown failure preset {name!r}; known presets: {', '.join(PRESETS)}") from None


def resolve_failure(preset: str | FailureParams = "paper", **overrides: float | GroupsSpec | None) -> FailureParams:
    """Start from ``preset`` (a name or a FailureParams) and replace every override given as non-None.

    The override names are :data:`sensorppo.failure.settings.OVERRIDE_NAMES` (p_fail, p_recover,
    p_group_fail, p_group_recover, groups); others are rejected with that list.
    """
    from sensorppo.failure.settings import resolve_params  # settings imports this module

    base = get_preset(preset) if isinstance(preset, str) else preset
    if not isinstance(base, FailureParams):
        raise TypeError(f"preset must be a preset name or FailureParams, got {preset!r}")
    return resolve_params(base, overrides)
