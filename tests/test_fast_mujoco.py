"""The fast MuJoCo stepping path returns exactly what gymnasium's ``env.step`` returns."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.error import ResetNeeded

from sensorppo.envs.fast_mujoco import (
    AntStepper,
    FastStepper,
    HopperStepper,
    _clip_inplace,
    make_fast_stepper,
    unsupported_reason,
)
from sensorppo.envs.snapshot import restore_env, snapshot_env

ENV_IDS = ["Hopper-v4", "Walker2d-v4", "HalfCheetah-v4", "Ant-v4"]


def _make(env_id: str, **kwargs) -> gym.Env:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return gym.make(env_id, **kwargs)


def _assert_same_step(ref: tuple, fast: tuple, where: str) -> None:
    obs, reward, terminated, truncated = ref[:4]
    f_obs, f_reward, f_terminated, f_truncated = fast
    assert f_obs.dtype == obs.dtype and f_obs.shape == obs.shape, where
    assert f_obs.tobytes() == obs.tobytes(), f"{where}: obs differ by {np.max(np.abs(f_obs - obs))}"
    assert type(f_reward) is type(reward), where
    assert np.float64(f_reward).tobytes() == np.float64(reward).tobytes(), f"{where}: {f_reward!r} != {reward!r}"
    assert type(f_terminated) is bool and f_terminated == terminated, where
    assert type(f_truncated) is bool and f_truncated == truncated, where


def _lockstep(env_id: str, steps: int, action_scale: float, seed: int = 0, **make_kwargs) -> dict[str, int]:
    """Step a gymnasium copy and a fast copy with the same actions; assert equality at every step.

    Actions are uniform in ``±action_scale`` times the bounds (beyond them when the scale exceeds 1,
    which the env does not clip), alternating float32 and float64 because the control cost's precision
    follows the action's dtype.
    """
    ref, fast_env = _make(env_id, **make_kwargs), _make(env_id, **make_kwargs)
    fast = make_fast_stepper(fast_env)
    assert fast is not None, unsupported_reason(fast_env)
    high = ref.action_space.high.astype(np.float64)
    rng = np.random.default_rng(seed)
    obs, _ = ref.reset(seed=seed)
    f_obs, _ = fast_env.reset(seed=seed)
    assert f_obs.tobytes() == obs.tobytes()
    counts = {"terminated": 0, "truncated": 0, "out_of_bounds": 0}
    for t in range(steps):
        action = rng.uniform(-action_scale * high, action_scale * high)
        action = action.astype(np.float32) if t % 2 else action
        counts["out_of_bounds"] += bool(np.any(np.abs(action) > high))
        result = ref.step(action)
        _assert_same_step(result, fast.step(action), f"{env_id} step {t}")
        assert fast_env._elapsed_steps == ref._elapsed_steps
        if result[2] or result[3]:
            counts["terminated"] += result[2]
            counts["truncated"] += result[3]
            obs, _ = ref.reset()
            f_obs, _ = fast_env.reset()
            assert f_obs.tobytes() == obs.tobytes()
    ref.close()
    fast_env.close()
    return counts


@pytest.mark.parametrize("env_id,scale", [("Hopper-v4", 2.0), ("Walker2d-v4", 2.0), ("Ant-v4", 3.0)])
def test_identical_through_terminations(env_id, scale):
    counts = _lockstep(env_id, steps=300, action_scale=scale)
    assert counts["terminated"] >= 2, counts
    assert counts["out_of_bounds"] > 100, counts


def test_identical_through_registry_time_limit():
    # HalfCheetah never terminates: step past the registered 1000-step limit into the next episode.
    counts = _lockstep("HalfCheetah-v4", steps=1100, action_scale=1.5)
    assert counts == {"terminated": 0, "truncated": 1, "out_of_bounds": counts["out_of_bounds"]}
    assert counts["out_of_bounds"] > 0


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_identical_through_short_time_limit(env_id):
    # Small actions mostly keep the walkers upright, so episodes end by truncation at step 50.
    counts = _lockstep(env_id, steps=150, action_scale=0.1, seed=0, max_episode_steps=50)
    assert counts["truncated"] >= 2, counts


def test_snapshot_restore_works_across_paths():
    env = _make("Hopper-v4")
    fast = make_fast_stepper(env)
    env.reset(seed=5)
    actions = np.random.default_rng(5).uniform(-0.3, 0.3, (40, 3))
    for a in actions[:10]:
        fast.step(a)
    snap = snapshot_env(env)
    assert snap["wrappers"][0]["_elapsed_steps"] == 10  # the fast path advanced the TimeLimit counter
    first = [fast.step(a) for a in actions[10:]]
    restore_env(env, snap)
    again = [env.step(a) for a in actions[10:]]
    for t, (f, g) in enumerate(zip(first, again, strict=True)):
        _assert_same_step(g, f, f"step {t} after restore")
    assert env._elapsed_steps == 40


@pytest.mark.parametrize(
    "env_id,kwargs,expected",
    [
        ("Hopper-v5", {}, "HopperEnv"),
        ("CartPole-v1", {}, "CartPoleEnv"),
        ("Hopper-v4", {"ctrl_cost_weight": 0.1}, "ctrl_cost_weight=0.1"),
        ("Walker2d-v4", {"exclude_current_positions_from_observation": False}, "exclude_current_positions"),
        ("Ant-v4", {"use_contact_forces": True}, "use_contact_forces=True"),
    ],
)
def test_unsupported_envs_fall_back(env_id, kwargs, expected):
    env = _make(env_id, **kwargs)
    assert make_fast_stepper(env) is None
    assert expected in unsupported_reason(env)
    with pytest.raises(ValueError, match="cannot step"):
        HopperStepper(env)


def test_extra_wrappers_and_wrong_class_are_refused():
    clipped = gym.wrappers.ClipAction(_make("Hopper-v4"))
    assert make_fast_stepper(clipped) is None
    assert "ClipAction" in unsupported_reason(clipped)
    with pytest.raises(ValueError, match="AntStepper steps AntEnv"):
        AntStepper(_make("Hopper-v4"))
    # Fewer wrappers than gym.make's default chain are fine: each one is replicated or harmless to skip.
    bare = _make("Hopper-v4", disable_env_checker=True, max_episode_steps=7)
    assert isinstance(make_fast_stepper(bare), FastStepper)


def test_bad_calls_raise_like_gymnasium():
    env = _make("Walker2d-v4")
    fast = make_fast_stepper(env)
    with pytest.raises(ResetNeeded):
        fast.step(np.zeros(6))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"Expected \(6,\), found \(5,\)"):
        fast.step(np.zeros(5))


def test_clip_inplace_matches_np_clip_bitwise():
    special = [np.nan, np.inf, -np.inf, 0.0, -0.0, 10.0, -10.0, 10.000000000000002, 5e-324, -5e-324, 1e300]
    x = np.concatenate([special, np.random.default_rng(0).normal(0, 20, 1000)])
    expected = np.clip(x, -10, 10)
    _clip_inplace(x, -10.0, 10.0)
    assert x.tobytes() == expected.tobytes()
