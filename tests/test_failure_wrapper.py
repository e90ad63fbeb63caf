"""Mask simulation (availability, seeding, group correlation, resume) and the gymnasium wrapper."""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from sensorppo.failure import FailureParams, MaskProcess, SensorFailure, failure_rng, get_preset


def _simulate(params: FailureParams, obs_dim: int, steps: int, seed: int = 0, **kw: str) -> np.ndarray:
    proc = MaskProcess(params, obs_dim, failure_rng(seed), **kw)
    return np.stack([proc.reset()] + [proc.step() for _ in range(steps - 1)])


# ----- process -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["paper", "fast-individual", "fast-group", "mixed", "slow-recovery"])
def test_empirical_availability_matches_pi_x(name: str) -> None:
    params = get_preset(name)
    masks = _simulate(params, obs_dim=6, steps=20_000)
    # The per-step feature average is autocorrelated, so i.i.d. standard errors would be too small.
    # Batch means: 40 batches of 500 steps, each batch >= 12 relaxation times (1/min gap <= 40 steps for
    # every preset), so batch means are close to independent and their spread estimates the standard
    # error of the overall mean. 5 standard errors make a false failure (a correct chain) very unlikely
    # while still catching a wrong stationary law (errors of a few percent are >> 5 SE here).
    per_step = masks.mean(axis=1)
    batch_means = per_step.reshape(40, -1).mean(axis=1)
    std_err = batch_means.std(ddof=1) / np.sqrt(len(batch_means))
    assert abs(per_step.mean() - params.pi_x) < 5 * std_err + 1e-9


def test_feature_recovery_rate_is_stationary_formula_not_eq2() -> None:
    params = get_preset("paper")
    masks = _simulate(params, obs_dim=6, steps=20_000, seed=1)
    prev, nxt = masks[:-1], masks[1:]
    rate = (nxt[prev == 0] == 1).mean()
    # ~46k down-steps, correlated within groups of 3 features: SE ~ 0.003, so 0.02 is > 5 SE while the
    # eq. (2) value 0.81 is 0.07 away.
    assert rate == pytest.approx(params.p_recover_stationary, abs=0.02)
    assert abs(rate - params.p_recover_eff) > 0.04


def test_stationary_start_marginal() -> None:
    params = get_preset("paper")
    firsts = np.stack([MaskProcess(params, 6, failure_rng(s)).reset() for s in range(2000)])
    # 2000 independent starts; per-start feature average has sd <= 0.5, so SE <= 0.011.
    assert firsts.mean() == pytest.approx(params.pi_x, abs=0.05)
    all_up = MaskProcess(params, 6, failure_rng(0), start="all_up")
    np.testing.assert_array_equal(all_up.reset(), np.ones(6, dtype=np.float32))


def test_seeding_is_deterministic_and_separate() -> None:
    params = get_preset("mixed")
    a, b = _simulate(params, 8, 300, seed=5), _simulate(params, 8, 300, seed=5)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, _simulate(params, 8, 300, seed=6))
    assert a.dtype == np.float32 and set(np.unique(a)) <= {0.0, 1.0}
    # A dedicated stream: not the generator gymnasium would build from the same seed.
    assert failure_rng(5).random() != np.random.default_rng(5).random()
    assert failure_rng(5, stream=1).random() != failure_rng(5).random()


def test_fixed_number_of_draws_per_call() -> None:
    # Whatever the parameters or start mode, each call uses d + G uniforms, so the generator ends in
    # the same place and nothing else can shift the pattern a seed sees.
    ends = []
    for params, start in [(get_preset("paper"), "stationary"), (get_preset("slow-recovery"), "all_up")]:
        proc = MaskProcess(params, 7, failure_rng(3), start=start)
        proc.reset()
        for _ in range(50):
            proc.step()
        ends.append(proc.rng.random())
    assert ends[0] == ends[1]


def test_group_correlation() -> None:
    groups = ((0, 3, 4), (1, 2), (5,))
    params = FailureParams(p_fail=0.0, p_recover=1.0, p_group_fail=0.4, p_group_recover=0.5, groups=groups)
    proc = MaskProcess(params, 6, failure_rng(0))
    masks = np.stack([proc.reset()] + [proc.step() for _ in range(500)])
    # Sensors never fail, so each group's features share one status at every step...
    for g in groups:
        assert (masks[:, list(g)] == masks[:, [g[0]]]).all()
    # ...and different groups move independently.
    assert (masks[:, 0] != masks[:, 1]).any()
    # With sensor failures too, x_i = z_i * y_g(i) and a down group hides its whole block.
    proc = MaskProcess(get_preset("mixed"), 6, failure_rng(1))
    mask = proc.reset()
    for _ in range(300):
        z, y = proc.state
        np.testing.assert_array_equal(mask, (z & y[proc.group_index]).astype(np.float32))
        for j in np.flatnonzero(~y):
            assert (mask[proc.group_index == j] == 0).all()
        mask = proc.step()


def test_checkpoint_resume() -> None:
    params = get_preset("paper")
    proc = MaskProcess(params, 5, failure_rng(2))
    proc.reset()
    for _ in range(10):
        proc.step()
    clone = pickle.loads(pickle.dumps(proc))
    z, y = proc.state
    rng_state = proc.rng.bit_generator.state
    expected = [proc.step() for _ in range(20)]
    np.testing.assert_array_equal(np.stack([clone.step() for _ in range(20)]), np.stack(expected))
    fresh = MaskProcess(params, 5, failure_rng(99))
    fresh.set_state(z, y)
    fresh.rng.bit_generator.state = rng_state
    np.testing.assert_array_equal(np.stack([fresh.step() for _ in range(20)]), np.stack(expected))
    saved = MaskProcess(params, 5, failure_rng(2))
    saved.reset()
    for _ in range(10):
        saved.step()
    resumed = MaskProcess(params, 5, failure_rng(123))
    resumed.set_full_state(pickle.loads(pickle.dumps(saved.get_full_state())))
    np.testing.assert_array_equal(np.stack([resumed.step() for _ in range(20)]), np.stack(expected))
    with pytest.raises(ValueError, match="state shapes"):
        fresh.set_state(z[:3], y)
    with pytest.raises(RuntimeError, match="before reset"):
        MaskProcess(params, 5, failure_rng(0)).step()


# ----- wrapper -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "Hopper-v4"])
def test_check_env(env_id: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = SensorFailure(gym.make(env_id))
        check_env(env, skip_render_check=True)
    d = env.env.observation_space.shape[0]
    assert env.observation_space.shape == (2 * d,) and env.observation_space.dtype == np.float32
    env.close()


def test_observation_is_masked_features_then_mask() -> None:
    raw = gym.make("Pendulum-v1")
    env = SensorFailure(gym.make("Pendulum-v1"), preset="mixed", groups=1, fill_value=-9.0)
    np.testing.assert_array_equal(env.observation_space.low, [-9, -9, -9, 0, 0, 0])
    np.testing.assert_array_equal(env.observation_space.high, [1, 1, 8, 1, 1, 1])
    raw_obs, _ = raw.reset(seed=4)
    obs, info = env.reset(seed=4)
    seen_failure = False
    for t in range(200):
        mask = info["sensor_mask"]
        np.testing.assert_array_equal(obs[3:], mask)
        expected = np.where(mask > 0, raw_obs, -9.0).astype(np.float32)
        np.testing.assert_array_equal(obs[:3], expected)  # the wrapper leaves the env's stream alone
        assert obs in env.observation_space
        seen_failure |= bool((mask == 0).any())
        action = np.array([np.sin(t)], dtype=np.float32)
        raw_obs, *_ = raw.step(action)
        obs, _, _, _, info = env.step(action)
    assert seen_failure
    no_mask = SensorFailure(gym.make("Pendulum-v1"), append_mask=False)
    assert no_mask.observation_space.shape == (3,) and no_mask.reset(seed=0)[0].shape == (3,)


def _masks(env: SensorFailure, steps: int, seed: int | None) -> np.ndarray:
    _, info = env.reset(seed=seed)
    out = [info["sensor_mask"]]
    for _ in range(steps):
        *_, info = env.step(np.zeros(1, dtype=np.float32))
        out.append(info["sensor_mask"])
    return np.stack(out)


def test_wrapper_seeding() -> None:
    def make() -> SensorFailure:
        return SensorFailure(gym.make("Pendulum-v1"), preset="mixed")

    np.testing.assert_array_equal(_masks(make(), 100, seed=1), _masks(make(), 100, seed=1))
    assert not np.array_equal(_masks(make(), 100, seed=1), _masks(make(), 100, seed=2))
    # The masks of seed s are those of failure_rng(s), independent of the env.
    proc = MaskProcess(get_preset("mixed"), 3, failure_rng(1))
    expected = np.stack([proc.reset()] + [proc.step() for _ in range(100)])
    np.testing.assert_array_equal(_masks(make(), 100, seed=1), expected)
    # No seed: derived from the (already seeded) env generator, so still reproducible.
    runs = []
    for _ in range(2):
        env = make()
        env.env.reset(seed=7)
        runs.append(_masks(env, 100, seed=None))
    np.testing.assert_array_equal(runs[0], runs[1])
    # Each episode reset redraws the failure state from the same (continuing) generator.
    env = make()
    first, second = _masks(env, 50, seed=3), _masks(env, 50, seed=None)
    assert not np.array_equal(first, second)


def test_wrapper_rejects_bad_spaces_and_groups() -> None:
    with pytest.raises(TypeError, match="flat 1-D Box"):
        SensorFailure(_DiscreteObsEnv())
    with pytest.raises(TypeError, match="flat 1-D Box"):
        SensorFailure(_ImageObsEnv())
    with pytest.raises(ValueError, match="4 groups but the observation has 3 features"):
        SensorFailure(gym.make("Pendulum-v1"), groups=4)
    with pytest.raises(ValueError, match="unknown failure preset"):
        SensorFailure(gym.make("Pendulum-v1"), preset="bogus")


class _DiscreteObsEnv(gym.Env):
    observation_space = gym.spaces.Discrete(4)
    action_space = gym.spaces.Discrete(2)


class _ImageObsEnv(gym.Env):
    observation_space = gym.spaces.Box(0.0, 1.0, shape=(4, 4), dtype=np.float32)
    action_space = gym.spaces.Discrete(2)
