"""The batched MuJoCo stepper returns, row for row, exactly what gymnasium's per-env ``env.step`` returns."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.error import ResetNeeded

from sensorppo.envs.batched_mujoco import (
    BatchedStepper,
    HopperBatched,
    batch_unsupported_reason,
    make_batched_stepper,
)
from sensorppo.envs.fast_mujoco import make_fast_stepper
from sensorppo.envs.pipeline import EnvPipeline
from sensorppo.envs.snapshot import restore_env, snapshot_env
from sensorppo.failure import get_preset

ENV_IDS = ["Hopper-v4", "Walker2d-v4", "HalfCheetah-v4", "Ant-v4"]


def _make(env_id: str, **kwargs) -> gym.Env:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return gym.make(env_id, **kwargs)


def _assert_row(ref: tuple, batched: tuple, k: int, where: str) -> None:
    """Row ``k`` of a batched step equals one ``env.step`` result: same bytes, same flags."""
    obs, reward, terminated, truncated = ref[:4]
    b_obs, b_reward, b_term, b_trunc = batched
    assert b_obs.dtype == obs.dtype and b_obs[k].shape == obs.shape, where
    assert b_obs[k].tobytes() == obs.tobytes(), f"{where}: obs differ by {np.max(np.abs(b_obs[k] - obs))}"
    assert b_reward.dtype == np.float64, where
    assert b_reward[k].tobytes() == np.float64(reward).tobytes(), f"{where}: {b_reward[k]!r} != {reward!r}"
    assert bool(b_term[k]) == terminated and bool(b_trunc[k]) == truncated, where


def unhealthy_clauses(env: gym.Env) -> tuple[str, ...]:
    """Which of the env's health conditions its current state violates (read from gymnasium's own ranges)."""
    b = env.unwrapped
    qpos, why = b.data.qpos, []
    if hasattr(b, "_healthy_angle_range"):  # Hopper, Walker2d
        (z_low, z_high), (a_low, a_high) = b._healthy_z_range, b._healthy_angle_range
        why += [name for name, ok in (("z_low", z_low < qpos[1]), ("z_high", qpos[1] < z_high),
                                      ("angle_low", a_low < qpos[2]), ("angle_high", qpos[2] < a_high)) if not ok]
        if hasattr(b, "_healthy_state_range"):
            low, high = b._healthy_state_range
            rest = b.state_vector()[2:]
            why += [] if np.all((low < rest) & (rest < high)) else ["state_range"]
    else:  # Ant
        z_low, z_high = b._healthy_z_range
        why += [name for name, ok in (("z_low", z_low <= qpos[2]), ("z_high", qpos[2] <= z_high),
                                      ("finite", np.isfinite(b.state_vector()).all())) if not ok]
    return tuple(why)


def _kick(env: gym.Env, rng: np.random.Generator) -> None:
    """Perturb the velocities through gymnasium's own ``set_state``: one joint hard, so that episodes end
    by every health condition (random actions alone only ever tip Hopper and Walker2d backwards)."""
    base = env.unwrapped
    qvel = base.data.qvel + rng.normal(0, rng.choice([0.3, 3.0]), base.model.nv)
    qvel[rng.integers(base.model.nv)] += rng.choice([-1, 1]) * rng.choice([3.0, 30.0, 300.0])
    base.set_state(base.data.qpos.copy(), qvel)


def _lockstep(env_id: str, steps: int, action_scale: float, k: int = 4, nthread: int = 1,
              limits: list[int | None] | None = None, nan_at: int | None = None,
              kick: bool = False) -> dict[str, int]:
    """K gymnasium envs stepped one by one against K copies in one batched stepper, same seeds and actions.

    Actions are uniform in ``±action_scale`` times the bounds (beyond them above 1: the envs do not clip),
    float32 and float64 alternating; ``limits`` gives each pair its own ``max_episode_steps``; ``kick``
    perturbs both copies of an env the same way after every reset. The counts include, per set of
    violated health conditions, how many terminations it caused (``"unhealthy:z_low"``, ...).
    """
    kwargs = [{} if limits is None or limits[i] is None else {"max_episode_steps": limits[i]} for i in range(k)]
    refs = [_make(env_id, **kw) for kw in kwargs]
    mine = [_make(env_id, **kw) for kw in kwargs]
    stepper = make_batched_stepper(mine, nthread=nthread)
    assert stepper is not None, batch_unsupported_reason(mine)
    kick_rng = np.random.default_rng(5)

    def started(i: int, obs: np.ndarray, ref_obs: np.ndarray) -> None:
        assert obs.tobytes() == ref_obs.tobytes()
        if kick:
            state = kick_rng.bit_generator.state
            _kick(refs[i], kick_rng)
            kick_rng.bit_generator.state = state  # the same perturbation for the batched copy
            _kick(mine[i], kick_rng)
            stepper.load_env(i)

    for i in range(k):
        started(i, stepper.reset(i, seed=10 + i), refs[i].reset(seed=10 + i)[0])
    high = refs[0].action_space.high.astype(np.float64)
    rng = np.random.default_rng(0)
    counts = {"terminated": 0, "truncated": 0, "out_of_bounds": 0}
    for t in range(steps):
        actions = rng.uniform(-action_scale * high, action_scale * high, size=(k, high.size))
        actions = actions.astype(np.float32) if t % 2 else actions
        if t == nan_at:
            actions[0, 0] = np.nan
        counts["out_of_bounds"] += int(np.sum(np.abs(actions) > high))
        out = stepper.step(actions)
        for i, env in enumerate(refs):
            ref = env.step(actions[i])
            _assert_row(ref, out, i, f"{env_id} env {i} step {t}")
            if ref[2]:
                why = "unhealthy:" + "+".join(unhealthy_clauses(env))
                counts[why] = counts.get(why, 0) + 1
            if ref[2] or ref[3]:
                counts["terminated"] += ref[2]
                counts["truncated"] += ref[3]
                started(i, stepper.reset(i), env.reset()[0])
            assert stepper.elapsed[i] == env._elapsed_steps
    for env in refs + mine:
        env.close()
    return counts


HEALTH_CLAUSES = {"Hopper-v4": ["z_low", "angle_low", "angle_high", "state_range"],
                  "Walker2d-v4": ["z_low", "z_high", "angle_low", "angle_high"], "Ant-v4": ["z_low", "z_high"]}


@pytest.mark.parametrize("env_id,scale", [("Hopper-v4", 2.0), ("Walker2d-v4", 2.0), ("Ant-v4", 3.0)])
def test_identical_through_terminations(env_id, scale):
    counts = _lockstep(env_id, steps=250, action_scale=scale, kick=True)
    assert counts["terminated"] >= 8, counts
    assert counts["out_of_bounds"] > 100, counts
    # Each health condition alone ended at least one episode, so a wrong one cannot go unnoticed.
    missing = [c for c in HEALTH_CLAUSES[env_id] if not counts.get(f"unhealthy:{c}")]
    assert not missing, (missing, counts)


def _probe_states(env: gym.Env, rng: np.random.Generator) -> np.ndarray:
    """State vectors that sit on every health boundary: each entry in turn set to each bound of any of the
    env's ranges, its neighbouring doubles, ±10 (the velocity clip), 0, -0, NaN and ±inf; then random ones."""
    base = env.unwrapped
    bounds = [v for name in ("_healthy_z_range", "_healthy_angle_range", "_healthy_state_range")
              for v in getattr(base, name, ()) if np.isfinite(v)] + [10.0, -10.0]
    values = [0.0, -0.0, np.nan, np.inf, -np.inf]
    values += [x for b in bounds for x in (b, np.nextafter(b, np.inf), np.nextafter(b, -np.inf))]
    start = np.concatenate((base.init_qpos, base.init_qvel))
    rows = []
    for j in range(start.size):
        for v in values:
            row = start.copy()
            row[j] = v
            rows.append(row)
    rows += list(start + rng.normal(0, 1, (200, start.size)) * 10.0 ** rng.uniform(-2, 2.5, (200, start.size)))
    return np.array(rows)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_health_reward_and_observation_on_every_boundary(env_id):
    """The vectorised health check, healthy reward and observation against the env's own properties on
    states placed exactly on, and one double either side of, every bound; the per-env fast path too."""
    env = _make(env_id)
    stepper = make_batched_stepper([env])
    fast = make_fast_stepper(env)
    states = _probe_states(env, np.random.default_rng(0))
    n = len(states)
    obs, reward, terminated = stepper._outcome(states.copy(), np.zeros(n), np.zeros(n))
    base, nq = env.unwrapped, env.unwrapped.model.nq
    for i, state in enumerate(states):
        base.data.qpos[:], base.data.qvel[:] = state[:nq], state[nq:]
        expected = base._get_obs()
        f_obs, f_reward, f_terminated = fast._outcome(np.float64(0.0), np.float64(0.0))
        assert obs[i].tobytes() == expected.tobytes() == f_obs.tobytes(), (i, state)
        if env_id == "HalfCheetah-v4":
            assert not terminated[i] and reward[i] == 0.0 and not f_terminated
            continue
        assert bool(terminated[i]) == base.terminated == f_terminated, (i, state, unhealthy_clauses(env))
        healthy_reward = np.float64(base.healthy_reward).tobytes()
        assert reward[i].tobytes() == healthy_reward == np.float64(f_reward).tobytes(), (i, state)
    if env_id != "HalfCheetah-v4":
        assert 0.05 < terminated.mean() < 0.95  # both verdicts are exercised


def test_identical_through_registry_time_limit():
    # HalfCheetah never terminates: every env steps past the registered 1000-step limit into a new episode.
    counts = _lockstep("HalfCheetah-v4", steps=1050, action_scale=1.5, k=2)
    assert counts["terminated"] == 0 and counts["truncated"] == 2, counts


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_identical_through_short_and_mixed_time_limits(env_id):
    # Small actions keep the walkers up, so episodes end by truncation, at each env's own limit.
    counts = _lockstep(env_id, steps=120, action_scale=0.1, k=3, limits=[30, 50, None])
    assert counts["truncated"] >= 5, counts


def test_thread_count_changes_no_bit():
    counts = _lockstep("Walker2d-v4", steps=150, action_scale=2.0, k=5, nthread=2)
    assert counts["terminated"] >= 2, counts


def test_nan_action_is_handled_like_gymnasium():
    # MuJoCo zeroes a non-finite control (warning "Nan, Inf or huge value in CTRL"), the reward is NaN:
    # both paths give the same bytes, NaN included.
    _lockstep("Hopper-v4", steps=40, action_scale=1.0, k=2, nan_at=5)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_snapshot_both_ways(env_id):
    """Batched -> snapshot -> env.step, and env.step -> snapshot -> batched, continue bit for bit."""
    k = 3
    rng = np.random.default_rng(7)
    high = _make(env_id).action_space.high
    actions = rng.uniform(-0.3 * high, 0.3 * high, size=(40, k, high.size))
    envs = [_make(env_id) for _ in range(k)]
    stepper = make_batched_stepper(envs)
    for i in range(k):
        stepper.reset(i, seed=i)
    for a in actions[:15]:
        stepper.step(a)
    stepper.sync_envs()
    snaps = [snapshot_env(e) for e in envs]
    assert [s["wrappers"][0]["_elapsed_steps"] for s in snaps] == [15] * k
    batched = [stepper.step(a) for a in actions[15:]]
    # The snapshots restored into fresh envs, continued with gymnasium's own step.
    fresh = [_make(env_id) for _ in range(k)]
    for i, (e, s) in enumerate(zip(fresh, snaps, strict=True)):
        e.reset(seed=100 + i)
        restore_env(e, s)
    for t, a in enumerate(actions[15:]):
        for i, e in enumerate(fresh):
            _assert_row(e.step(a[i]), batched[t], i, f"{env_id} gym after batched snapshot, step {t}")
    # And back: snapshots of gymnasium-stepped envs loaded into a new batched stepper.
    snaps = [snapshot_env(e) for e in fresh]
    again = [_make(env_id) for _ in range(k)]
    for e, s in zip(again, snaps, strict=True):
        e.reset(seed=3)
        restore_env(e, s)
    resumed = make_batched_stepper(again)
    more = rng.uniform(-0.3 * high, 0.3 * high, size=(20, k, high.size))
    for t, a in enumerate(more):
        out = resumed.step(a)
        for i, e in enumerate(fresh):
            _assert_row(e.step(a[i]), out, i, f"{env_id} batched after gym snapshot, step {t}")


def _pipelines(env_id: str, seeds: list[int]) -> tuple[EnvPipeline, EnvPipeline]:
    fast = EnvPipeline(env_id, seeds, get_preset("paper"))
    slow = EnvPipeline(env_id, seeds, get_preset("paper"), fast_env=False)
    assert fast._batched is not None and slow._batched is None and all(f is None for f in slow._fast)
    return fast, slow


def _same_results(a, b) -> None:
    for name in ("obs", "reward", "terminated", "truncated"):
        assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), name
    assert (a.final_obs is None) == (b.final_obs is None)
    assert a.episodes == b.episodes and a.nonfinite == b.nonfinite


def _same_state(a: dict, b: dict) -> None:
    """Two pipeline state dicts hold the same values (arrays by bytes)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for key in a:
            _same_state(a[key], b[key])
    elif isinstance(a, list | tuple):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _same_state(x, y)
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes()
    else:
        assert a == b


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_pipeline_batched_equals_gymnasium_and_resumes(env_id):
    """The training pipeline: batched == env.step, state dicts equal, and a resume continues exactly."""
    seeds = [3, 4, 5]
    fast, slow = _pipelines(env_id, seeds)
    assert fast.reset().tobytes() == slow.reset().tobytes()
    rng = np.random.default_rng(1)
    actions = rng.uniform(-1.5, 1.5, size=(260, len(seeds), fast.act_dim))
    ends = 0
    for a in actions[:160]:
        rf, rs = fast.step(a), slow.step(a)
        _same_results(rf, rs)
        ends += len(rf.episodes)
    state = fast.state_dict()
    _same_state(state, slow.state_dict())
    resumed = EnvPipeline(env_id, seeds, get_preset("paper"))
    resumed.load_state_dict(state)
    for a in actions[160:]:
        rf, rs, rr = fast.step(a), slow.step(a), resumed.step(a)
        _same_results(rf, rs)
        _same_results(rr, rs)
        ends += len(rf.episodes)
    if env_id != "HalfCheetah-v4":
        assert ends >= 3
    _same_state(resumed.state_dict(), slow.state_dict())


def test_unsupported_envs_fall_back():
    hopper, ant = _make("Hopper-v4"), _make("Ant-v4")
    assert "different tasks" in batch_unsupported_reason([hopper, ant])
    assert "more than once" in batch_unsupported_reason([hopper, hopper])
    assert "env 1: " in batch_unsupported_reason([hopper, _make("Hopper-v5")])
    assert "ctrl_cost_weight" in batch_unsupported_reason([_make("Hopper-v4", ctrl_cost_weight=0.1)])
    assert make_batched_stepper([]) is None
    with pytest.raises(ValueError, match="cannot step"):
        HopperBatched([hopper, ant])
    with pytest.raises(ValueError, match="HopperBatched steps HopperEnv"):
        HopperBatched([ant])
    # A pipeline of envs the batch cannot hold steps them one by one (here: gymnasium's own step).
    pipe = EnvPipeline("CartPole-v1", [0, 1], get_preset("paper"))
    assert pipe._batched is None
    per_env = EnvPipeline("Hopper-v4", [0], get_preset("paper"), batched_env=False)
    assert per_env._batched is None and per_env._fast[0] is not None


def test_bad_calls_raise_like_gymnasium():
    envs = [_make("Walker2d-v4") for _ in range(2)]
    stepper = make_batched_stepper(envs)
    assert isinstance(stepper, BatchedStepper)
    with pytest.raises(ResetNeeded):
        stepper.step(np.zeros((2, 6)))
    stepper.reset(0, seed=0)
    with pytest.raises(ResetNeeded, match=r"\[1\]"):
        stepper.step(np.zeros((2, 6)))
    stepper.reset(1, seed=1)
    with pytest.raises(ValueError, match=r"Expected \(2, 6\), found \(2, 5\)"):
        stepper.step(np.zeros((2, 5)))


def test_row_sums_are_the_per_env_sums():
    # The control cost: numpy's row reduction gives np.sum's bits for each task's action width.
    rng = np.random.default_rng(0)
    for nu in (3, 6, 8):
        for dtype in (np.float32, np.float64):
            a = (rng.normal(0, 3, (64, nu)) * 10.0 ** rng.uniform(-3, 3, (64, nu))).astype(dtype)
            rows = np.add.reduce(np.square(a), axis=1)
            assert rows.tobytes() == np.array([np.sum(np.square(r)) for r in a], dtype=dtype).tobytes()
