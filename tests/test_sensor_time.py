"""Time in sensors and bad readings: delayed and slow sensors, delay jitter, NaN as a failure, the sample fault.

Each property is checked against its definition on true readings (a pipeline without failures gives the true
normalized features; the raw env gives the wrapper's), and every new state is checked for resume and for a
seed inside an ensemble equalling the seed alone.
"""

from __future__ import annotations

import copy
import dataclasses

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
from gymnasium.envs.classic_control.pendulum import PendulumEnv

from sensorppo.config import TrainConfig
from sensorppo.envs.pipeline import EnvPipeline
from sensorppo.failure import FailureParams, FailureSettings, SensorFailure, get_preset
from sensorppo.failure.faults import derived_fault_rng
from sensorppo.failure.timing import TIMING_STREAM, SensorTiming, TimingModel, timing_forms
from sensorppo.seeds import episode_failure_rng, failure_rng
from sensorppo.train import train

ENV, SEEDS = "Hopper-v4", [3, 4]
NAN_ENV = "sensorppo-test/NaNSensor-v0"
NONE = get_preset("none")


class NaNSensor(PendulumEnv):
    """Pendulum whose feature 1 reads NaN every 7th step and feature 2 +inf every 11th (a dead driver)."""

    def reset(self, *, seed=None, options=None):
        self.t = 0
        return super().reset(seed=seed, options=options)

    def step(self, action):
        obs, r, te, tr, info = super().step(action)
        self.t += 1
        obs = obs.copy()
        if self.t % 7 == 0:
            obs[1] = np.nan
        if self.t % 11 == 0:
            obs[2] = np.inf
        return obs, r, te, tr, info


@pytest.fixture(autouse=True, scope="module")
def nan_env():
    gym.register(NAN_ENV, entry_point=NaNSensor, max_episode_steps=60)
    yield
    gym.envs.registry.pop(NAN_ENV)


def _actions(t: int, k: int, act_dim: int) -> np.ndarray:
    return 0.8 * np.sin(0.3 * t + np.arange(act_dim) + k)


def _rollout(params: FailureParams, steps: int = 300, env: str = ENV, seeds: list[int] = SEEDS,
             **kw) -> tuple[np.ndarray, np.ndarray, EnvPipeline]:
    """Observations [T+1, K, D_in] and episode starts [T+1, K] of a pipeline on fixed actions."""
    pipe = EnvPipeline(env, seeds, params, **kw)
    obs, starts = [pipe.reset()], [np.ones(pipe.k, dtype=bool)]
    # A seed's actions depend on its place in SEEDS, so a seed alone gets what it got in the ensemble.
    rows = [SEEDS.index(s) if s in SEEDS else k for k, s in enumerate(seeds)]
    for t in range(steps):
        res = pipe.step(np.stack([_actions(t, r, pipe.act_dim) for r in rows]))
        obs.append(res.obs)
        starts.append(res.done.copy())
    return np.stack(obs), np.stack(starts), pipe


def _timed(base: FailureParams, **by_feature: SensorTiming) -> FailureParams:
    timing = tuple((int(k[1:]), v) for k, v in by_feature.items())  # f3=SensorTiming(...) -> feature 3
    return dataclasses.replace(base, timing=timing)


def _episode_step(starts: np.ndarray) -> np.ndarray:
    """[T+1, K] the step of each observation inside its episode (0 at an episode's first observation)."""
    out = np.zeros(starts.shape, dtype=np.int64)
    for t in range(1, len(starts)):
        out[t] = np.where(starts[t], 0, out[t - 1] + 1)
    return out


@pytest.fixture(scope="module")
def truth() -> tuple[np.ndarray, np.ndarray]:
    """True normalized features [T+1, K, d] and episode starts: the timing never touches the statistics."""
    obs, starts, pipe = _rollout(NONE)
    return obs[..., :pipe.obs_dim], starts


# ---------------------------------------------------------------- delay and period against their definitions


def test_a_delayed_sensor_reports_the_true_reading_d_steps_back(truth):
    true, starts = truth
    obs, starts2, pipe = _rollout(_timed(NONE, f3=SensorTiming(delay=3)))
    np.testing.assert_array_equal(starts2, starts)
    d, step = pipe.obs_dim, _episode_step(starts)
    for t in range(len(true)):
        for k in range(pipe.k):
            back = t - min(3, step[t, k])  # the episode's first reading until 3 steps have passed
            assert obs[t, k, 3] == true[back, k, 3]
    np.testing.assert_array_equal(np.delete(obs[..., :d], 3, axis=2), np.delete(true, 3, axis=2))
    np.testing.assert_array_equal(obs[..., d:], 1.0)  # nothing fails: a delayed reading is not missing


def test_a_slow_sensor_changes_at_most_every_r_steps_with_a_true_reading_of_the_last_r(truth):
    true, starts = truth
    r, phase = 4, 1
    obs, _, pipe = _rollout(_timed(NONE, f0=SensorTiming(period=r, phase=phase)))
    step = _episode_step(starts)
    for k in range(pipe.k):
        last_change = -r
        for t in range(len(true)):
            s = step[t, k]
            recent = {true[t - j, k, 0] for j in range(min(r, s + 1))}
            assert obs[t, k, 0] in recent  # a true reading of the last r steps of this episode
            if s > 0 and obs[t, k, 0] != obs[t - 1, k, 0]:
                assert t - last_change >= r and (s - phase) % r == 0
                last_change = t
            if s == 0:
                last_change = t - r
            # sample-and-hold: the reading of the last sampling step (the first reading before the first one)
            sampled = s if s >= phase and (s - phase) % r == 0 else None
            if sampled is not None:
                assert obs[t, k, 0] == true[t, k, 0]


def test_delay_and_period_together_and_the_stale_mask():
    true, starts, _ = _rollout(NONE, steps=120)
    obs, _, pipe = _rollout(_timed(NONE, f5=SensorTiming(delay=2, period=3, stale_mask=True)), steps=120)
    d, step = pipe.obs_dim, _episode_step(starts)
    for t in range(len(obs)):
        for k in range(pipe.k):
            s = step[t, k]
            taken = (s - 2) - (s - 2) % 3 if s >= 2 else 0  # the newest sample that has arrived
            assert obs[t, k, 5] == true[t - (s - taken), k, 5]
            # new at the first step (the first reading) and when a later sample arrives (reading 0 itself,
            # arriving at step 2, is no news)
            fresh = s == 0 or (s >= 5 and (s - 2) % 3 == 0)
            assert obs[t, k, d + 5] == float(fresh)  # stale steps show mask bit 0, the held value stays
    np.testing.assert_array_equal(np.delete(obs[..., d:], 5, axis=2), 1.0)


def test_jitter_keeps_the_age_within_its_bounds_and_matches_the_closed_forms():
    timing = SensorTiming(delay=1, delay_max=4, period=2)
    model = TimingModel([timing, SensorTiming()], 1, [failure_rng(5, 2)])
    steps = 40_000
    ages, fresh = np.empty(steps), np.empty(steps, dtype=bool)
    for t in range(steps):
        out, valid, new = model.step(np.array([[float(t), float(t)]]))
        assert valid is None and out[0, 1] == t  # the instant sensor passes through
        ages[t], fresh[t] = t - out[0, 0], new[0, 0]
    steady = ages[10:]
    assert steady.min() >= 1 and steady.max() <= timing.delay_max + timing.period - 1
    assert np.all(np.diff(t_src := np.arange(steps) - ages) >= 0)  # never an older reading after a newer one
    forms = timing_forms(timing)
    assert steady.mean() == pytest.approx(forms["mean_age"], abs=0.03)
    assert fresh[10:].mean() == pytest.approx(forms["fresh_rate"], abs=0.01)
    assert steady.max() == forms["max_age"] and len(t_src) == steps
    assert timing_forms(SensorTiming(delay=3, period=5)) == {"mean_age": 5.0, "max_age": 7.0, "fresh_rate": 0.2}


def test_timing_never_changes_the_masks_and_jitter_is_reproducible():
    paper = get_preset("paper")
    params = _timed(paper, f2=SensorTiming(delay=1, delay_max=3), f7=SensorTiming(period=2))
    plain, _, pipe = _rollout(paper, steps=150)
    a, _, _ = _rollout(params, steps=150)
    b, _, _ = _rollout(params, steps=150)
    d = pipe.obs_dim
    np.testing.assert_array_equal(a[..., d:], plain[..., d:])  # the chains draw what they drew
    np.testing.assert_array_equal(a, b)
    # a failure hides the delayed reading: wherever the mask is 0 the feature reads 0
    assert (a[..., :d][a[..., d:] == 0] == 0).all()


# ---------------------------------------------------------------- NaN from the driver


def test_nan_counts_as_a_failure_with_a_finite_observation_and_is_counted():
    params = dataclasses.replace(NONE, groups=1)
    obs, starts, pipe = _rollout(params, steps=130, env=NAN_ENV, nan_as_failure=True)
    assert np.isfinite(obs).all()
    step = _episode_step(starts)
    for t in range(1, len(obs)):
        for k in range(pipe.k):
            s = step[t, k]
            assert obs[t, k, 3 + 1] == (0.0 if s and s % 7 == 0 else 1.0)
            assert obs[t, k, 3 + 2] == (0.0 if s and s % 11 == 0 else 1.0)
            if s and s % 7 == 0:
                assert obs[t, k, 1] == 0.0  # the zero fault's reading
    again = EnvPipeline(NAN_ENV, [1], params, nan_as_failure=True)
    again.reset()
    ends = []
    for _ in range(60):
        res = again.step(np.zeros((1, 1)))
        ends += list(res.nan_readings.items())
    assert ends == [(0, 60 // 7 + 60 // 11)]  # one episode of 60 steps: 8 NaN and 5 inf readings
    strict = EnvPipeline(NAN_ENV, [1], params)
    strict.reset()
    for _ in range(6):
        assert not strict.step(np.zeros((1, 1))).nonfinite
    assert "observation feature 1 = nan" in strict.step(np.zeros((1, 1))).nonfinite[0]  # the error stays


def test_a_nan_reading_of_a_delayed_sensor_fails_when_it_is_reported():
    params = dataclasses.replace(NONE, groups=1, timing=((1, SensorTiming(delay=2)),))
    obs, starts, _ = _rollout(params, steps=40, env=NAN_ENV, seeds=[1], nan_as_failure=True)
    step = _episode_step(starts)
    bits = obs[:, 0, 3 + 1]
    want = [0.0 if s >= 2 and (s - 2) and (s - 2) % 7 == 0 else 1.0 for s in step[:, 0]]
    np.testing.assert_array_equal(bits, want)


def test_training_with_nan_as_failure_counts_the_readings_in_episodes_csv(tmp_path):
    cfg = TrainConfig(env=NAN_ENV, encoder="mlp", failure="none", groups=1, seed=1, num_seeds=2, total_steps=256,
                      num_steps=128, num_minibatches=4, update_epochs=1, run_dir=str(tmp_path / "run"),
                      progress=False, tensorboard=False, nan_as_failure=True)
    run = train(cfg)
    episodes = pd.read_csv(run / "episodes.csv")
    assert list(episodes.columns) == ["seed", "global_step", "return", "length", "nan_readings"]
    assert (episodes.nan_readings == 60 // 7 + 60 // 11).all() and len(episodes) == 2 * (256 // 60)
    assert np.isfinite(pd.read_csv(run / "metrics.csv").policy_loss).all()
    # an old config.json (no such key) still loads, and the default run writes none
    stored = cfg.to_dict()
    assert stored["nan_as_failure"] is True
    assert "nan_as_failure" not in TrainConfig().to_dict()
    assert TrainConfig.from_dict({k: v for k, v in stored.items() if k != "nan_as_failure"}).nan_as_failure is False


def test_wrapper_nan_as_failure():
    env = SensorFailure(gym.make(NAN_ENV), preset="none", groups=1, nan_as_failure=True)
    obs, info = env.reset(seed=3)
    for t in range(1, 30):
        obs, *_, info = env.step(np.zeros(1, dtype=np.float32))
        assert np.isfinite(obs).all()
        assert obs[3 + 1] == (0.0 if t % 7 == 0 else 1.0) and obs[3 + 2] == (0.0 if t % 11 == 0 else 1.0)
    assert info["nan_readings"] == 29 // 7 + 29 // 11
    plain = SensorFailure(gym.make(NAN_ENV), preset="none", groups=1)
    plain.reset(seed=3)
    seen = [plain.step(np.zeros(1, dtype=np.float32))[0] for _ in range(7)]
    assert np.isnan(seen[-1][1])  # without the flag the reading passes through as the env gave it


# ---------------------------------------------------------------- the sample fault


def test_sample_fills_vary_are_finite_and_follow_the_statistics():
    params = FailureSettings(preset="paper+sample").resolve()
    pipe = EnvPipeline(ENV, SEEDS, params)
    mean = np.linspace(-2.0, 3.0, pipe.obs_dim)
    var = np.linspace(0.05, 4.0, pipe.obs_dim)
    pipe.obs_rms.load_state_dict({"mean": np.tile(mean, (2, 1)), "var": np.tile(var, (2, 1)),
                                  "count": np.full(2, 1e6)})
    pipe.frozen = True
    d = pipe.obs_dim
    fills: list[list[float]] = [[] for _ in range(d)]
    obs = pipe.reset()
    for t in range(3000):
        for k in range(pipe.k):
            for i in np.flatnonzero(obs[k, d:] == 0):
                fills[i].append(obs[k, i] * np.sqrt(var[i] + 1e-8) + mean[i])  # back to raw units
        obs = pipe.step(np.stack([_actions(t, k, pipe.act_dim) for k in range(pipe.k)])).obs
    for i in range(d):
        f = np.asarray(fills[i])
        assert len(f) > 1000 and np.isfinite(f).all() and len(np.unique(f)) > 0.99 * len(f)
        assert f.mean() == pytest.approx(mean[i], abs=4 * np.sqrt(var[i] / len(f)))
        assert f.var() == pytest.approx(var[i], rel=0.12)


def test_wrapper_sample_draws_from_the_running_estimate():
    env = SensorFailure(gym.make("Pendulum-v1"), preset="fast-individual+sample")
    obs, _ = env.reset(seed=1)
    healthy, fills = [], []
    for _ in range(6000):
        obs, *_ = env.step(np.array([0.5], dtype=np.float32))
        up = obs[3:] > 0
        healthy.append(np.where(up, obs[:3], np.nan))
        fills.append(np.where(up, np.nan, obs[:3]))
    healthy_m, fills_m = np.array(healthy), np.array(fills)
    for i in range(3):
        h = healthy_m[:, i][~np.isnan(healthy_m[:, i])].astype(np.float64)
        f = fills_m[:, i][~np.isnan(fills_m[:, i])].astype(np.float64)
        assert np.isfinite(f).all() and len(np.unique(f)) == len(f)
        assert f.mean() == pytest.approx(h.mean(), abs=0.1 * h.std() + 0.02)
        assert f.std() == pytest.approx(h.std(), rel=0.12)
    assert np.isinf(env.observation_space.high[:3]).all()
    a, _ = SensorFailure(gym.make("Pendulum-v1"), preset="paper+sample").reset(seed=4)
    b_env = SensorFailure(gym.make("Pendulum-v1"), preset="paper+sample")
    b_env.reset(seed=9)
    for _ in range(20):
        b_env.step(np.array([0.1], dtype=np.float32))
    b, _ = b_env.reset(seed=4)  # a seeded reset restarts the estimate along with the generators
    np.testing.assert_array_equal(a, b)


# ---------------------------------------------------------------- resume and ensembles stay exact


def _everything() -> FailureParams:
    """Sample faults, a jittered delay, a slow sensor with the stale mask (paper chains)."""
    base = FailureSettings(preset="paper+sample").resolve()
    return _timed(base, f1=SensorTiming(delay=1, delay_max=3), f6=SensorTiming(period=3, phase=2, stale_mask=True))


@pytest.mark.parametrize("env", [ENV, NAN_ENV])
def test_resume_is_exact_with_timing_sample_and_nan(env):
    params = _everything() if env == ENV else dataclasses.replace(_everything(), groups=1, timing=(
        (1, SensorTiming(delay=1, delay_max=3)), (2, SensorTiming(period=2, stale_mask=True))))
    kw = {"nan_as_failure": env == NAN_ENV}
    _, _, pipe = _rollout(params, steps=90, env=env, **kw)
    saved = copy.deepcopy(pipe.state_dict())
    assert {"faults", "timing"} <= set(saved)

    def go(p: EnvPipeline) -> tuple[np.ndarray, list]:
        out, counts = [], []
        for t in range(90, 200):
            res = p.step(np.stack([_actions(t, k, p.act_dim) for k in range(p.k)]))
            out.append(res.obs)
            counts.append(dict(res.nan_readings))
        return np.stack(out), counts

    first = go(pipe)
    again = EnvPipeline(env, SEEDS, params, **kw)
    again.reset()
    again.load_state_dict(copy.deepcopy(saved))
    second = go(again)
    np.testing.assert_array_equal(second[0], first[0])
    assert second[1] == first[1]
    with pytest.raises(ValueError, match="no sensor-timing state"):
        again.load_state_dict({k: v for k, v in saved.items() if k != "timing"})


@pytest.mark.parametrize("env", [ENV, NAN_ENV])
def test_a_seed_in_an_ensemble_equals_the_seed_alone(env):
    params = _everything() if env == ENV else dataclasses.replace(_everything(), groups=1, timing=(
        (0, SensorTiming(delay=2, delay_max=4)),))
    kw = {"nan_as_failure": env == NAN_ENV}
    both, _, _ = _rollout(params, steps=160, env=env, **kw)
    alone, _, _ = _rollout(params, steps=160, env=env, seeds=[SEEDS[1]], **kw)
    np.testing.assert_array_equal(both[:, 1], alone[:, 0])


def test_evaluation_episodes_draw_their_jitter_from_their_own_stream():
    """Episode k's delays are tied to its mask stream (common random numbers across policies), and drawing
    them leaves the masks as they are."""
    params = _timed(get_preset("paper"), f0=SensorTiming(delay=0, delay_max=5), f4=SensorTiming(delay_max=2))
    pipe = EnvPipeline(ENV, SEEDS, params, episode_failure_rng=lambda k, ep: episode_failure_rng(9, SEEDS[k], ep))
    pipe.reset()  # the first observation draws one delay per timed sensor
    fresh = derived_fault_rng(episode_failure_rng(9, SEEDS[1], 0), TIMING_STREAM)
    fresh.integers([0, 0], [6, 3])
    assert pipe.timing.rngs[1].bit_generator.state == fresh.bit_generator.state
    plain = EnvPipeline(ENV, SEEDS, get_preset("paper"),
                        episode_failure_rng=lambda k, ep: episode_failure_rng(9, SEEDS[k], ep))
    np.testing.assert_array_equal(plain.reset()[:, 11:], pipe.last_mask)
