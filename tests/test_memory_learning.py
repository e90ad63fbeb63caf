"""Slow learning check: on a pendulum whose velocity is hidden, memory encoders beat the MLP.

Run with ``pytest -m slow tests/test_memory_learning.py`` (tens of minutes on one core).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from sensorppo.config import TrainConfig
from sensorppo.encoders import EncoderConfig
from sensorppo.envs import PENDULUM_NO_VEL
from sensorppo.train import train

STEPS = 150_000


def _final_return(tmp_path, encoder: str) -> float:
    cfg = TrainConfig(env=PENDULUM_NO_VEL, encoder=encoder, failure="none", append_mask=False, seed=1,
                      num_seeds=2, total_steps=STEPS, num_steps=1024, num_minibatches=16, gamma=0.95,
                      arch=EncoderConfig(hidden_size=64, num_layers=1, window=8, dropout=0.0),
                      run_dir=str(tmp_path / encoder), progress=False, tensorboard=False)
    run = train(cfg)
    episodes = pd.read_csv(run / "episodes.csv")
    last = episodes.groupby("seed").tail(50)  # last 50 training episodes of each seed
    return float(np.mean(last["return"]))


@pytest.mark.slow
def test_gru_and_transformer_beat_mlp_without_velocity(tmp_path):
    scores = {name: _final_return(tmp_path, name) for name in ("mlp", "gru", "transformer")}
    print(scores)
    assert scores["gru"] > scores["mlp"] + 50, scores
    assert scores["transformer"] > scores["mlp"] + 50, scores
