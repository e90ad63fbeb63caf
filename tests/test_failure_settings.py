"""One seam for failure settings: one dataclass, one resolve, one masking function, names listed once."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sensorppo.bound.args import BoundArgs
from sensorppo.config import TrainConfig
from sensorppo.failure import OVERRIDE_NAMES, FailureSettings, apply_mask, get_preset, resolve_failure


def test_every_override_is_a_flag_of_train_and_bound():
    """TrainConfig and BoundArgs keep flat twins of the override fields (their CLI names): no drift."""
    train_fields = {f.name for f in dataclasses.fields(TrainConfig)}
    bound_fields = {f.name for f in dataclasses.fields(BoundArgs)}
    assert set(OVERRIDE_NAMES) <= train_fields and set(OVERRIDE_NAMES) <= bound_fields
    cfg = TrainConfig(failure="mixed", p_fail=0.2, groups=2, failure_start="all_up")
    assert cfg.failure_settings == FailureSettings(preset="mixed", p_fail=0.2, groups=2, start="all_up")


def test_resolve_applies_overrides_and_validates():
    s = FailureSettings(preset="paper", p_recover=0.5)
    assert s.resolve() == dataclasses.replace(get_preset("paper"), p_recover=0.5)
    assert s.resolve() == resolve_failure("paper", p_recover=0.5)
    assert FailureSettings().resolve() == get_preset("paper")
    with pytest.raises(ValueError, match="p_fail must be in"):
        FailureSettings(p_fail=1.5)
    with pytest.raises(ValueError, match="unknown failure preset 'often'"):
        FailureSettings(preset="often")
    with pytest.raises(ValueError, match="unknown failure overrides"):
        resolve_failure("paper", p_fial=0.1)
    with pytest.raises(ValueError, match="failure preset"):
        TrainConfig(failure="often")


def test_under_keeps_groups_and_start_only():
    s = FailureSettings(preset="paper", p_fail=0.3, groups=2, start="all_up")
    assert s.under("fast-group") == FailureSettings(preset="fast-group", groups=2, start="all_up")


def test_apply_mask_zeroes_failed_features_and_appends_the_mask():
    x = np.array([[1.5, -2.0, np.inf]], dtype=np.float32)
    m = np.array([[1.0, 0.0, 0.0]], dtype=np.float32)
    out = apply_mask(x, m, append_mask=True)
    np.testing.assert_array_equal(out, [[1.5, 0.0, 0.0, 1.0, 0.0, 0.0]])  # inf is replaced, not inf * 0
    assert out.dtype == np.float32
    np.testing.assert_array_equal(apply_mask(x, m, append_mask=False, fill_value=-1.0), [[1.5, -1.0, -1.0]])
