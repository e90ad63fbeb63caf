"""Failure settings in one place: a preset, its per-field overrides and the start mode, resolved once.

Every part that needs a failure process (training, evaluation, the bound, the ``failure`` command, the
standalone wrapper) describes it with a :class:`FailureSettings` and calls :meth:`FailureSettings.resolve`.
The override names are the dataclass's fields; :data:`OVERRIDE_NAMES` is derived from them, so a new
setting is one new field here (plus its flat twin in ``TrainConfig``, which a test keeps in step).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from sensorppo.failure.model import FailureParams, GroupsSpec
from sensorppo.failure.presets import get_preset
from sensorppo.failure.process import START_MODES


@dataclass(frozen=True)
class FailureSettings:
    """A failure preset with optional overrides of its fields (``None``: keep the preset's value)."""

    preset: str = "paper"
    """Failure preset: none, paper, fast-individual, fast-group, mixed, slow-recovery."""
    p_fail: float | None = None
    """Override the preset's per-sensor failure probability."""
    p_recover: float | None = None
    """Override the preset's per-sensor recovery probability."""
    p_group_fail: float | None = None
    """Override the preset's group failure probability."""
    p_group_recover: float | None = None
    """Override the preset's group recovery probability."""
    groups: int | None = None
    """Override the number of sensor groups (contiguous split of the observation)."""
    start: Literal["stationary", "all_up"] = "stationary"
    """Failure-chain state at each episode start: a stationary draw, or every sensor up."""

    def __post_init__(self) -> None:
        get_preset(self.preset)  # unknown names are rejected with the list of known ones
        for name in ("p_fail", "p_recover", "p_group_fail", "p_group_recover"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int | float) and math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"{name} must be in [0, 1], got {v!r}")
        if self.groups is not None and (not isinstance(self.groups, int) or self.groups < 1):
            raise ValueError(f"groups must be an integer >= 1, got {self.groups!r}")
        if self.start not in START_MODES:
            raise ValueError(f"start must be one of {', '.join(START_MODES)}, got {self.start!r}")

    def overrides(self) -> dict[str, Any]:
        """The overrides that are set, by name."""
        return {name: getattr(self, name) for name in OVERRIDE_NAMES if getattr(self, name) is not None}

    def resolve(self) -> FailureParams:
        """The preset's parameters with the overrides applied (and validated)."""
        return resolve_params(get_preset(self.preset), self.overrides())

    def under(self, preset: str) -> FailureSettings:
        """The same layout under another preset: the group override and start mode carry over (evaluation
        of a run under other conditions keeps the sensor groups it was trained with)."""
        return FailureSettings(preset=preset, groups=self.groups, start=self.start)



OVERRIDE_NAMES: tuple[str, ...] = tuple(
    f.name for f in dataclasses.fields(FailureSettings) if f.name not in ("preset", "start"))
"""The fields that override a preset's parameters, in order."""


def resolve_params(base: FailureParams, overrides: dict[str, Any]) -> FailureParams:
    """``base`` with each given override replaced; ``dataclasses.replace`` re-validates the result."""
    unknown = set(overrides) - set(OVERRIDE_NAMES)
    if unknown:
        raise ValueError(f"unknown failure overrides {sorted(unknown)}; known: {', '.join(OVERRIDE_NAMES)}")
    given = {k: v for k, v in overrides.items() if v is not None}
    return dataclasses.replace(base, **given) if given else base


def apply_mask(features: np.ndarray, mask: np.ndarray, append_mask: bool, fill_value: float = 0.0) -> np.ndarray:
    """What a policy sees: failed features replaced by ``fill_value`` (0: zeroed), then the 0/1 mask appended.

    ``where`` rather than a product, so a failed reading is replaced whatever it was (``inf * 0`` is NaN).
    The result keeps the features' dtype. The single place where the mask meets the features: the training
    pipeline, the standalone wrapper and the bound's rollouts all call it.
    """
    seen = np.where(mask > 0, features, np.asarray(fill_value, dtype=features.dtype))
    if append_mask:
        return np.concatenate([seen, mask.astype(seen.dtype, copy=False)], axis=-1)
    return seen


def describe_settings(settings: FailureSettings) -> str:
    """``paper`` or ``paper (p_fail=0.05)``: a one-line name for logs and reports."""
    extra = settings.overrides()
    if not extra:
        return settings.preset
    return settings.preset + " (" + ", ".join(f"{k}={v}" for k, v in extra.items()) + ")"


__all__ = ["OVERRIDE_NAMES", "FailureSettings", "GroupsSpec", "apply_mask", "describe_settings", "resolve_params"]
