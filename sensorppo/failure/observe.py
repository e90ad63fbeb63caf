"""The failure step: what a policy is given for one observation of ``m`` envs.

In order: the sensors' timing picks the reading each sensor reports (:mod:`sensorppo.failure.timing`); a
reading that is not a finite number counts as that sensor failing at the step it is reported (with
``nan_as_failure``); the fault mode supplies what failed sensors report (:mod:`sensorppo.failure.faults`);
:func:`~sensorppo.failure.settings.apply_mask` puts those readings where the mask is 0 and appends the mask
bits (0 also where a ``stale_mask`` sensor brought no new reading). The training pipeline, the policy API
and the standalone wrapper all call :func:`failure_step`; with no timing, no invalid reading and no fault
state it is exactly ``apply_mask``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from sensorppo.failure.settings import apply_mask

if TYPE_CHECKING:
    from sensorppo.failure.faults import FaultModel
    from sensorppo.failure.timing import TimingModel


def finite_readings(raw: np.ndarray, fallback: Any) -> tuple[np.ndarray, np.ndarray | None]:
    """``raw`` with its non-finite entries replaced by ``fallback`` (broadcast), and which entries were finite
    (None when all were, so the common path stays as it was)."""
    ok = np.isfinite(raw)
    if ok.all():
        return raw, None
    return np.where(ok, raw, np.broadcast_to(np.asarray(fallback, dtype=raw.dtype), raw.shape)), ok


def failure_step(features: np.ndarray, mask: np.ndarray, *, append_mask: bool,
                 rows: np.ndarray | None = None, faults: FaultModel | None = None,
                 timing: TimingModel | None = None, valid: np.ndarray | None = None,
                 dist: tuple[Any, Any] | None = None, clip: float | None = None,
                 fill_value: float = 0.0) -> np.ndarray:
    """The features as the policy sees them, ``[m, d]`` or ``[m, 2d]`` with the mask bits.

    ``features`` [m, d] are the true readings (normalized in the pipeline), ``mask`` [m, d] the failure
    chains' 0/1 mask, ``valid`` [m, d] whether each reading is a finite number (None: all are), ``rows`` the
    envs of the fault and timing models these rows are, ``dist`` the healthy ``(mean, std)`` of the ``sample``
    mode, ``clip`` the range fault readings are clipped to (the features' own range), ``fill_value`` what a
    failed sensor reads without a fault model (the zero mode).
    """
    fresh = None
    if timing is not None:
        features, valid, fresh = timing.step(features, valid, rows)
    if valid is not None:  # a reported non-finite reading: that sensor fails at this step
        mask = np.where(valid, mask, np.zeros_like(mask))
    bits = mask if timing is None or fresh is None else timing.mask_bits(mask, fresh)
    fill: float | np.ndarray = fill_value
    if faults is not None:
        fill = faults.readings(features, mask, rows, dist=dist)
        if clip is not None:
            fill = np.clip(fill, -clip, clip)
    if bits is mask:
        return apply_mask(features, mask, append_mask, fill)
    seen = apply_mask(features, mask, False, fill)
    return np.concatenate([seen, bits.astype(seen.dtype, copy=False)], axis=-1) if append_mask else seen


__all__ = ["failure_step", "finite_readings"]
