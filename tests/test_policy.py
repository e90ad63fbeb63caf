"""sensorppo.load: one seed of a run acting on raw observations exactly as the evaluator acts."""

from __future__ import annotations

import doctest
import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from shared_runs import copy_runs

import sensorppo
import sensorppo.policy as policy_module
from sensorppo import SensorFailure
from sensorppo.checkpoint import load_run
from sensorppo.encoders import EncoderConfig, known_encoders
from sensorppo.envs.pipeline import EnvPipeline

TINY = EncoderConfig(hidden_size=16, num_heads=2, window=4, memory_len=4, dropout=0.0, prompt_tokens=2,
                     num_layers=1)
EVAL_SEED = 1_000_000


def _evaluator():
    """The evaluator's functions."""
    from sensorppo.analysis import evaluate

    return evaluate.make_eval_pipeline, evaluate.run_episodes


@pytest.fixture(scope="module")
def runs(tiny_encoder_runs, tmp_path_factory) -> dict[str, Path]:
    """One tiny two-seed run per encoder (conftest's, trained once per session), copied for this module."""
    return copy_runs(tiny_encoder_runs, tmp_path_factory.mktemp("runs"))


def _record(pipe: EnvPipeline) -> tuple[list[tuple[np.ndarray, np.ndarray, np.ndarray]], list[np.ndarray]]:
    """Wrap ``pipe`` so that it records, per agent step, the raw observations and masks behind the
    observation it hands out (reset rows included) with the episode-start flags, and every action."""
    calls: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]] = []
    inputs: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    actions: list[np.ndarray] = []
    process, step, reset = pipe._process, pipe.step, pipe.reset

    def recording_process(raw, mask, rows=None):
        calls.append((np.array(raw), np.array(mask), None if rows is None else np.array(rows)))
        return process(raw, mask, rows)

    def seen(start: np.ndarray) -> None:
        raw, mask, _ = calls[0]
        raw, mask = raw.copy(), mask.copy()
        for r, m, rows in calls[1:]:  # rows whose episode ended were replaced by their reset observation
            raw[rows], mask[rows] = r, m
        calls.clear()
        inputs.append((raw, mask, start))

    def recording_reset():
        out = reset()
        seen(np.ones(pipe.k, dtype=bool))
        return out

    def recording_step(action):
        actions.append(np.array(action))
        res = step(action)
        seen(res.done.copy())
        return res

    pipe._process, pipe.step, pipe.reset = recording_process, recording_step, recording_reset
    return inputs, actions


@pytest.mark.parametrize("encoder", known_encoders())
def test_act_equals_evaluator(runs, encoder):
    """Raw observations and masks of the evaluator's own pipeline through ``policy.act`` give its actions."""
    make_eval_pipeline, run_episodes = _evaluator()
    run = load_run(runs[encoder])
    pipe = make_eval_pipeline(run, "paper", EVAL_SEED)
    inputs, actions = _record(pipe)
    try:
        run_episodes(run, pipe, episodes=1)
    finally:
        pipe.close()
    assert len(actions) > 10 and any(s.any() for _, _, s in inputs[1:])  # an episode start mid-stream
    assert any((m == 0).any() for _, m, _ in inputs)  # some sensors failed
    for k, seed in enumerate(run.config.seeds):
        policy = sensorppo.load(runs[encoder], seed=seed)
        state = policy.initial_state(1)
        for (raw, mask, start), action in zip(inputs, actions, strict=False):
            got, state = policy.act(raw[k : k + 1], mask[k : k + 1], state, episode_start=start[k : k + 1])
            np.testing.assert_allclose(got[0], action[k], atol=1e-6, rtol=0)


@pytest.mark.parametrize("encoder", known_encoders())
def test_sensor_failure_loop_equals_evaluator(runs, encoder):
    """A plain gymnasium loop under ``SensorFailure`` (observations without the mask, the mask from ``info``)
    acts as the evaluator's loop does on a pipeline seeded the way SensorFailure seeds (the env and the
    failure stream from the reset seed, one failure stream across episodes)."""
    _, run_episodes = _evaluator()
    run = load_run(runs[encoder])
    cfg = run.config
    params, start_mode = cfg.failure_settings.resolve(), cfg.failure_settings.start
    env_seeds = [EVAL_SEED + s for s in cfg.seeds]
    pipe = EnvPipeline(cfg.env, env_seeds, params, gamma=cfg.gamma, obs_clip=cfg.obs_clip,
                       reward_clip=cfg.reward_clip, append_mask=cfg.mask_appended, failure_start=start_mode,
                       fast_env=cfg.fast_env)
    pipe.obs_rms.load_state_dict(run.obs_rms)
    pipe.frozen = True
    _, actions = _record(pipe)
    try:
        run_episodes(run, pipe, episodes=1)
    finally:
        pipe.close()
    for k, seed in enumerate(cfg.seeds):
        policy = sensorppo.load(runs[encoder], seed=seed)
        env = SensorFailure(gym.make(cfg.env), preset=params, append_mask=False, start=start_mode)
        obs, info = env.reset(seed=env_seeds[k])
        state, start = policy.initial_state(1), np.array([True])
        for t, expected in enumerate(actions):
            action, state = policy.act(obs[None], info["sensor_mask"][None], state, episode_start=start)
            np.testing.assert_allclose(action[0], expected[k], atol=1e-6, rtol=0, err_msg=f"seed {seed} step {t}")
            obs, _, terminated, truncated, info = env.step(np.clip(action[0], env.action_space.low,
                                                                   env.action_space.high))
            start = np.array([terminated or truncated])
            if start[0]:
                obs, info = env.reset()
        env.close()


def test_single_seed_agent_is_the_ensemble_slot(runs):
    """The sliced one-seed agent computes exactly what slot k of the K-seed agent computes."""
    for encoder in ("gru", "transformer", "mamba"):
        run = load_run(runs[encoder])
        for k, seed in enumerate(run.config.seeds):
            single = policy_module.single_seed_agent(run, k, seed)
            g = torch.Generator().manual_seed(k)
            state_k, state_1 = run.agent.initial_state(3), single.initial_state(3)
            for t in range(6):
                x = torch.randn(1, 2, 3, run.in_dim, generator=g)
                start = torch.rand(1, 2, 3, generator=g) < 0.3
                with torch.no_grad():
                    mean_k, value_k, state_k = run.agent(x, state_k, start)
                    mean_1, value_1, state_1 = single(x[:, k : k + 1], state_1, start[:, k : k + 1])
                # Float rounding only: a batched elementwise kernel may round one element of a K-seed tensor
                # differently from the same element alone (seen: 1 ulp in Mamba's SSM state on an AMD EPYC).
                close = {"rtol": 1e-6, "atol": 1e-8}
                torch.testing.assert_close(mean_1[:, 0], mean_k[:, k], **close, msg=f"{encoder} seed {seed} t {t}")
                torch.testing.assert_close(value_1[:, 0], value_k[:, k], **close)
                for key in state_1:
                    torch.testing.assert_close(state_1[key][0], state_k[key][k], **close, msg=f"{encoder} {key}")


def test_batch_rows_are_independent_streams(runs):
    """n streams at once equal each stream alone, episode starts included."""
    policy = sensorppo.load(runs["lstm"])
    rng = np.random.default_rng(0)
    n, steps = 3, 12
    obs = policy.obs_mean + np.sqrt(policy.obs_var) * rng.standard_normal((steps, n, policy.obs_dim))
    masks = (rng.random((steps, n, policy.obs_dim)) < 0.7).astype(np.float32)
    starts = rng.random((steps, n)) < 0.2
    batch = policy.initial_state(n)
    alone = [policy.initial_state(1) for _ in range(n)]
    for t in range(steps):
        action, batch = policy.act(obs[t], masks[t], batch, episode_start=starts[t])
        for i in range(n):
            a_i, alone[i] = policy.act(obs[t, i : i + 1], masks[t, i : i + 1], alone[i], starts[t, i : i + 1])
            np.testing.assert_allclose(action[i], a_i[0], atol=1e-6, rtol=0)


def test_episode_start_resets_memory(runs):
    policy = sensorppo.load(runs["gru"])
    rng = np.random.default_rng(1)
    obs = policy.obs_mean + rng.standard_normal((5, 1, policy.obs_dim))
    state = policy.initial_state(1)
    for t in range(4):
        _, state = policy.act(obs[t], None, state)
    assert np.abs(state["h"]).max() > 0
    reset, _ = policy.act(obs[4], None, state, episode_start=np.array([True]))
    fresh, _ = policy.act(obs[4], None, policy.initial_state(1))
    kept, _ = policy.act(obs[4], None, state)
    np.testing.assert_array_equal(reset, fresh)
    assert not np.array_equal(kept, fresh)


def test_default_mask_and_state(runs):
    """mask=None is every sensor working; state=None is fresh memory."""
    policy = sensorppo.load(runs["gru"])
    obs = policy.obs_mean[None] + 0.5
    a, _ = policy.act(obs)
    b, _ = policy.act(obs, np.ones((1, policy.obs_dim)), policy.initial_state(1), np.array([True]))
    np.testing.assert_array_equal(a, b)


def test_preprocess_is_the_pipeline(runs):
    """What the agent sees: frozen statistics of the chosen seed, clip, zeroed features, mask appended."""
    run = load_run(runs["mlp"])
    policy = sensorppo.load(runs["mlp"], seed=2)
    raw = np.array([policy.obs_mean + 100.0 * np.sqrt(policy.obs_var)])  # far out: clipped
    mask = np.ones((1, policy.obs_dim), dtype=np.float32)
    mask[0, :3] = 0
    seen = policy.preprocess(raw, mask)
    mean, var = run.obs_rms["mean"][1], run.obs_rms["var"][1]
    expected = np.clip(((raw - mean) / np.sqrt(var + 1e-8)).astype(np.float32), -10, 10)
    expected[0, :3] = 0
    np.testing.assert_array_equal(seen, np.concatenate([expected, mask], axis=-1))
    assert seen.dtype == np.float32 and policy.append_mask


def test_sampling_is_seedable(runs):
    policy = sensorppo.load(runs["lstm"])
    obs = policy.obs_mean[None].repeat(2, 0)
    mean, _ = policy.act(obs)
    a1, _ = policy.act(obs, deterministic=False, rng=np.random.default_rng(7))
    a2, _ = policy.act(obs, deterministic=False, rng=np.random.default_rng(7))
    np.testing.assert_array_equal(a1, a2)
    noise = np.random.default_rng(7).standard_normal((2, policy.act_dim))
    std = policy.agent.log_std[0].exp().detach().numpy()
    np.testing.assert_allclose(a1, mean + std * noise, atol=1e-6)
    t1, _ = policy.act(obs, deterministic=False, rng=torch.Generator().manual_seed(3))
    t2, _ = policy.act(obs, deterministic=False, rng=torch.Generator().manual_seed(3))
    np.testing.assert_array_equal(t1, t2)
    many, _ = policy.act(np.repeat(obs[:1], 4000, 0), deterministic=False, rng=np.random.default_rng(0))
    np.testing.assert_allclose(many.std(0), std, rtol=0.1)
    with pytest.raises(ValueError, match="rng must be a numpy.random.Generator, a torch.Generator or None"):
        policy.act(obs, deterministic=False, rng=7)


def test_act_and_value(runs):
    run = load_run(runs["gru"])
    policy = sensorppo.load(runs["gru"])
    obs = policy.obs_mean[None]
    action, value, _ = policy.act_and_value(obs, None, None, np.array([True]))
    x = torch.as_tensor(policy.preprocess(obs)).view(1, 1, 1, -1).repeat(1, 2, 1, 1)
    with torch.no_grad():
        mean, v, _ = run.agent(x, run.agent.initial_state(1), torch.ones(1, 2, 1, dtype=torch.bool))
    np.testing.assert_allclose(action[0], mean[0, 0, 0].numpy(), atol=1e-6)
    np.testing.assert_allclose(value, v[0, 0].numpy(), atol=1e-6)


def test_seed_and_which_choice(runs):
    first = sensorppo.load(runs["mlp"])
    second = sensorppo.load(runs["mlp"], seed=2, which="last")
    assert (first.seed, second.seed) == (1, 2)
    obs = first.obs_mean[None]
    assert not np.array_equal(first.act(obs)[0], second.act(obs)[0])
    assert "seed=2" in repr(second)


@pytest.mark.parametrize(("kwargs", "message"), [
    (dict(obs=np.zeros((1, 12))), r"obs must be \[n >= 1, 11\] raw Hopper-v4 observations, got shape \[1, 12\]"),
    (dict(obs=np.zeros(11)), r"add a batch axis: obs\[None\]"),
    (dict(obs=np.zeros((1, 22))), r"mask appended .*append_mask=False"),
    (dict(obs=np.zeros((0, 11))), r"obs must be \[n >= 1, 11\]"),
    (dict(mask=np.ones((2, 11))), r"mask must have the shape of obs, \[1, 11\], got \[2, 11\]"),
    (dict(mask=np.full((1, 11), 0.5)), r"mask must hold 0 \(failed\) or 1 \(working\) only"),
    (dict(state={}), r"state must be a dict with keys \['h'\]"),
    (dict(state={"h": np.zeros((2, 1, 16), np.float32)}), r"state\['h'\] must be \[1, 1, 16\] for n=1 streams"),
    (dict(episode_start=np.array([True, False])), r"episode_start must be \[1\]"),
])
def test_act_rejects_bad_inputs(runs, kwargs, message):
    policy = sensorppo.load(runs["gru"])
    args = dict(obs=np.zeros((1, 11)), mask=None, state=None, episode_start=None) | kwargs
    with pytest.raises(ValueError, match=message):
        policy.act(**args)


def test_load_rejects_bad_seeds(runs, tmp_path):
    with pytest.raises(ValueError, match=r"seed 7 is not a seed of .* \(its seeds: 1, 2\)"):
        sensorppo.load(runs["mlp"], seed=7)
    with pytest.raises(ValueError, match="which must be 'final' or 'last'"):
        sensorppo.load(runs["mlp"], which="best")
    with pytest.raises(ValueError, match=r"n \(the number of streams\) must be an integer >= 1"):
        sensorppo.load(runs["mlp"]).initial_state(0)
    # A seed frozen in training is refused, naming why and the healthy seeds.
    run_dir = tmp_path / "run"
    for name in ("config.json", "model.pt"):
        (run_dir / name).parent.mkdir(parents=True, exist_ok=True)
        (run_dir / name).write_bytes((Path(runs["mlp"]) / name).read_bytes())
    (run_dir / "status.json").write_text(json.dumps({"state": "done", "failed_seeds": {"2": "loss is nan"}}))
    with pytest.raises(ValueError, match=r"seed 2 of .* failed in training \(loss is nan\); healthy seeds: 1"):
        sensorppo.load(run_dir, seed=2)
    assert sensorppo.load(run_dir, seed=1).seed == 1


def test_docstring_example_runs(runs):
    finder = doctest.DocTestFinder()
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    tests = [t for t in finder.find(policy_module, globs={"run_dir": str(runs["gru"])}) if t.examples]
    assert tests
    for test in tests:
        runner.run(test)
    assert runner.failures == 0 and runner.tries >= 5


def test_package_root_stays_light():
    """``sensorppo.load`` is there, and ``import sensorppo`` does not import the policy (nor torch for it)."""
    code = ("import sys, sensorppo; assert 'sensorppo.policy' not in sys.modules; "
            "from sensorppo import load; assert load.__module__ == 'sensorppo.policy'")
    subprocess.run([sys.executable, "-c", code], check=True)
