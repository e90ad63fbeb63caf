"""Named failure regimes and the helper that applies per-field overrides to them.

``paper`` is the setting of the paper's experiments. The paper names four more regimes without numbers
(fast individual failures, fast group failures, mixed dynamics, slow recovery with prolonged outages);
the numbers below are ours, chosen so the availability pi_x stays near the paper's (~0.6-0.7) and the
regimes differ in *how* features go missing rather than how often. See docs/failure-model.md.

Baselines, also two-layer chains so every closed form holds: ``iid-dropout`` and ``flicker`` are memoryless
(``BASELINES``), ``velocity-only`` and ``position-only`` hide one half of a MuJoCo v4 task's observation
for good (static presets: they need the env, see :mod:`sensorppo.failure.layouts`).
"""

from __future__ import annotations

import dataclasses
from types import MappingProxyType

from sensorppo.failure.layouts import STATIC_PRESETS, static_hidden
from sensorppo.failure.model import FailureParams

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


BASELINES: MappingProxyType[str, FailureParams] = MappingProxyType({
    # Memoryless dropout of single sensors: p_fail + p_recover = 1, so each step every sensor is down with
    # probability 0.35, independently of the past; groups never fail. pi_x = 0.65, outages Geometric(0.65).
    "iid-dropout": FailureParams(p_fail=0.35, p_recover=0.65, p_group_fail=0.0, p_group_recover=1.0, groups=3),
    # Whole-observation flicker: one group holding every sensor, whose own chains never fail; the group
    # chain is memoryless (0.35 + 0.65 = 1). pi_x = 0.65, blackouts Geometric(0.65).
    "flicker": FailureParams(p_fail=0.0, p_recover=1.0, p_group_fail=0.35, p_group_recover=0.65, groups=1),
})

# Kept features never fail (p_fail = 0, every group up); the hidden ones come from the env's layout.
_STATIC_CHAINS = FailureParams(p_fail=0.0, p_recover=1.0, p_group_fail=0.0, p_group_recover=1.0, groups=3)


def preset_names() -> list[str]:
    """Every failure preset name: the regimes, the memoryless baselines, the static presets."""
    return [*PRESETS, *BASELINES, *STATIC_PRESETS]


def check_preset_name(name: str) -> None:
    """Reject a name that is no preset, listing the known ones."""
    if name not in preset_names():
        raise ValueError(f"unknown failure preset {name!r}; known presets: {', '.join(preset_names())}")


def get_preset(name: str, env_id: str | None = None, obs_dim: int | None = None) -> FailureParams:
    """The preset called ``name``; unknown names raise a ValueError listing the known ones.

    The static presets need ``env_id`` (one of the four MuJoCo v4 tasks) and accept ``obs_dim`` for an
    observation with extra features (Ant-v4's contact forces); the others ignore both.
    """
    check_preset_name(name)
    if name in PRESETS:
        return PRESETS[name]
    if name in BASELINES:
        return BASELINES[name]
    return dataclasses.replace(_STATIC_CHAINS, hidden=static_hidden(name, env_id, obs_dim))
