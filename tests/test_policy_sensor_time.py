"""The policy API and export with sensors that have time or report NaN: a delay or period stays with the
sensors (the policy adds none); a run trained with nan_as_failure counts a non-finite reading as failed."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

import sensorppo
from sensorppo.config import TrainConfig
from sensorppo.deploy.export import PolicyStep, export_policy, feeds_for, load_exported
from sensorppo.encoders import EncoderConfig
from sensorppo.train import train

TINY = EncoderConfig(hidden_size=16, num_heads=2, window=4, memory_len=4, dropout=0.0, num_layers=1)
TIMED = """
sensors = 11
[sensor.2]
delay = 2
[sensor.7]
period = 3
"""


def _run(tmp_path: Path, name: str, **kw) -> Path:
    cfg = TrainConfig(env="Hopper-v4", encoder="gru", seed=1, num_seeds=1, total_steps=128, num_steps=128,
                      num_minibatches=2, update_epochs=1, seq_len=16, arch=TINY, run_dir=str(tmp_path / name),
                      progress=False, tensorboard=False, **kw)
    return train(cfg)


@pytest.fixture(scope="module")
def nan_run(tmp_path_factory) -> Path:
    return _run(tmp_path_factory.mktemp("runs"), "nan", failure="paper", nan_as_failure=True)


def test_a_nan_reading_is_a_failed_sensor_for_a_run_trained_so(nan_run):
    policy = sensorppo.load(nan_run)
    assert policy.nan_as_failure
    raw = policy.obs_mean[None] + np.sqrt(policy.obs_var)[None] * np.linspace(-1, 1, 11)[None]
    bad = raw.copy()
    bad[0, [3, 9]] = [np.nan, np.inf]
    mask = np.ones((1, 11))
    failed = mask.copy()
    failed[0, [3, 9]] = 0
    seen = policy.preprocess(bad, mask)
    assert np.isfinite(seen).all()
    np.testing.assert_array_equal(seen, policy.preprocess(raw, failed))
    a, _ = policy.act(bad, mask)
    b, _ = policy.act(raw, failed)
    np.testing.assert_array_equal(a, b)
    # the exported steps do the same
    want, _ = policy.act(bad.astype(np.float32), mask, episode_start=np.array([True]))
    for fmt, suffix in (("torchscript", ".pt"), ("onnx", ".onnx")):
        if fmt == "onnx" and importlib.util.find_spec("onnxruntime") is None:
            continue
        path = export_policy(policy, nan_run.parent / f"nan{suffix}", fmt)
        out = load_exported(path, fmt)(feeds_for(bad, mask, np.array([True]), policy.initial_state(1)))
        np.testing.assert_allclose(out["action"], want, atol=1e-6)
    assert PolicyStep(policy).nan_as_failure


def test_a_nan_reading_with_mask_one_is_an_error_otherwise(tmp_path):
    policy = sensorppo.load(_run(tmp_path, "plain", failure="paper"))
    assert not policy.nan_as_failure
    raw = policy.obs_mean[None].copy()
    raw[0, 4] = np.nan
    with pytest.raises(ValueError, match=r"obs\[0, 4\] = nan is not a finite number, and its mask says the sensor "
                                         r"works"):
        policy.act(raw)
    mask = np.ones((1, 11))
    mask[0, 4] = 0
    assert np.isfinite(policy.act(raw, mask)[0]).all()  # a failed sensor may read anything


def test_delays_and_periods_stay_with_the_sensors(tmp_path):
    condition = tmp_path / "timed.toml"
    condition.write_text(TIMED)
    policy = sensorppo.load(_run(tmp_path, "timed", failure=str(condition)))
    assert policy.config.failure_settings.resolve().timing  # trained with delayed and slow sensors
    raw = policy.obs_mean[None] + np.sqrt(policy.obs_var)[None]
    first = policy.preprocess(raw)
    other = raw * 1.5
    # no state of its own: the readings given are the readings seen, at once
    np.testing.assert_array_equal(policy.preprocess(other), policy.preprocess(other))
    assert not np.array_equal(policy.preprocess(other)[0, :11], first[0, :11])
    assert policy._observations.timing is None
