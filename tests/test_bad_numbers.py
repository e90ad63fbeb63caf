"""A NaN from an env stops that seed (the others go on) with an error naming env, seed, step and feature."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
from gymnasium.envs.classic_control.pendulum import PendulumEnv

from sensorppo.config import TrainConfig
from sensorppo.envs.pipeline import NonFiniteError
from sensorppo.train import train

NAN_ENV = "sensorppo-test/NaNPendulum-v0"


class NaNPendulum(PendulumEnv):
    """Pendulum whose observation feature 1 turns NaN at step ``nan_step`` when reset with ``nan_seed``."""

    def __init__(self, nan_step: int = 50, nan_seed: int = 2, **kw):
        super().__init__(**kw)
        self.nan_step, self.nan_seed, self.seed_, self.t = nan_step, nan_seed, None, 0

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self.seed_ = seed
        self.t = 0
        return super().reset(seed=seed, options=options)

    def step(self, action):
        obs, r, te, tr, info = super().step(action)
        self.t += 1
        if self.seed_ == self.nan_seed and self.t == self.nan_step:
            obs = obs.copy()
            obs[1] = np.nan
        return obs, r, te, tr, info


@pytest.fixture(autouse=True, scope="module")
def nan_env():
    gym.register(NAN_ENV, entry_point=NaNPendulum, max_episode_steps=200)
    yield
    gym.envs.registry.pop(NAN_ENV)


def _cfg(tmp_path, name, **kw):
    base = dict(env=NAN_ENV, encoder="mlp", failure="paper", groups=1, seed=1, num_seeds=2, total_steps=512,
                num_steps=256, num_minibatches=4, update_epochs=1, run_dir=str(tmp_path / name), progress=False,
                tensorboard=False)
    base.update(kw)
    return TrainConfig(**base)


def test_nan_observation_freezes_that_seed_with_a_named_error(tmp_path):
    run = train(_cfg(tmp_path, "k2"))
    status = json.loads((run / "status.json").read_text())
    assert status["state"] == "done" and list(status["failed_seeds"]) == ["2"]
    why = status["failed_seeds"]["2"]
    assert NAN_ENV in why and "env seed 2" in why and "step 50 of its episode" in why
    assert "observation feature 1 = nan" in why and "rollout step 49" in why
    m = pd.read_csv(run / "metrics.csv")
    assert np.isfinite(m[m.seed == 1].policy_loss).all()  # the healthy seed trained on


def test_nan_with_one_seed_stops_the_run(tmp_path):
    with pytest.raises(NonFiniteError, match="observation feature 1 = nan"):
        train(_cfg(tmp_path, "k1", seed=2, num_seeds=1))
    assert json.loads((tmp_path / "k1" / "status.json").read_text())["state"] == "failed"


def test_check_finite_names_policy_outputs(tmp_path, monkeypatch):
    from sensorppo.agent import Agent

    original = Agent.forward

    def broken(self, x, state, start):
        mean, value, new_state = original(self, x, state, start)
        if not self.training and x.shape[0] == 1:  # rollout steps only
            mean = mean.clone()
            mean[:, 0] = float("nan")
        return mean, value, new_state

    monkeypatch.setattr(Agent, "forward", broken)  # seed index 0 (seed 1) acts with NaN
    run = train(_cfg(tmp_path, "chk", env="Pendulum-v1", check_finite=True))
    failed = json.loads((run / "status.json").read_text())["failed_seeds"]
    assert list(failed) == ["1"] and "rollout step 0: the policy's mean, value or action is not finite" in failed["1"]
