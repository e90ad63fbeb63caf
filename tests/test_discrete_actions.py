"""Discrete(n) action spaces: the categorical head for every encoder, on CartPole-v1."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
import torch
from torch.distributions import Categorical

import sensorppo
from sensorppo.agent import Agent
from sensorppo.analysis.evaluate import make_eval_pipeline, run_episodes
from sensorppo.checkpoint import load_checkpoint, load_run
from sensorppo.config import TrainConfig
from sensorppo.deploy.export import compare_with_policy, export_policy, load_exported
from sensorppo.deploy.info import format_info, run_info
from sensorppo.encoders import EncoderConfig, known_encoders
from sensorppo.envs.pipeline import EnvPipeline, action_space_kind, make_env
from sensorppo.failure import SensorFailure, get_preset
from sensorppo.train import train

ROOT = Path(__file__).resolve().parents[1]
NO_VELOCITY = ROOT / "docs" / "examples" / "cartpole-no-velocity.toml"
TINY = EncoderConfig(hidden_size=16, num_heads=2, window=4, memory_len=4, dropout=0.0, prompt_tokens=2,
                     num_layers=1)
HAS_ORT = importlib.util.find_spec("onnxruntime") is not None and importlib.util.find_spec("onnx") is not None
needs_ort = pytest.mark.skipif(not HAS_ORT, reason="onnx/onnxruntime not installed (pip install 'sensorppo[export]')")
LOSS_COLUMNS = ["policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "explained_variance"]


def _cfg(run_dir: Path, encoder: str = "mlp", seed: int = 1, num_seeds: int = 2, **kw) -> TrainConfig:
    base = {"env": "CartPole-v1", "encoder": encoder, "failure": "paper", "seed": seed, "num_seeds": num_seeds,
            "total_steps": 128, "num_steps": 64, "num_minibatches": 2, "update_epochs": 2, "seq_len": 16,
            "burn_in": 8, "arch": TINY, "run_dir": str(run_dir), "progress": False, "tensorboard": False,
            "groups": 2}
    return TrainConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """Two iterations of a tiny two-seed run per encoder on CartPole-v1 (paper failures, 2 groups)."""
    root = tmp_path_factory.mktemp("discrete")
    return {enc: train(_cfg(root / enc, enc)) for enc in known_encoders()}


# ---- every encoder trains and acts with integer actions ----


@pytest.mark.parametrize("encoder", known_encoders())
def test_every_encoder_trains_and_acts_with_integer_actions(runs, encoder):
    run = runs[encoder]
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["action_space"] == "discrete"
    data = load_checkpoint(run / "model.pt")
    assert data["action_space"] == "discrete" and data["act_dim"] == 2
    assert "log_std" not in data["agent"]  # the categorical head has no log std
    metrics = pd.read_csv(run / "metrics.csv")
    assert len(metrics) == 4 and np.isfinite(metrics[LOSS_COLUMNS[:4]].to_numpy()).all()
    # A categorical over 2 actions: entropy in (0, ln 2].
    assert ((metrics.entropy > 0) & (metrics.entropy <= math.log(2) + 1e-6)).all()
    policy = sensorppo.load(run, seed=2)
    assert policy.discrete and policy.act_dim == 2
    rng = np.random.default_rng(0)
    state = policy.initial_state(3)
    for t in range(20):
        obs = rng.normal(size=(3, 4))
        for deterministic in (True, False):
            action, _ = policy.act(obs, state=state, episode_start=np.full(3, t == 0), deterministic=deterministic,
                                   rng=rng)
            assert action.shape == (3,) and action.dtype == np.int64
            assert ((action >= 0) & (action < 2)).all()
        _, state = policy.act(obs, state=state, episode_start=np.full(3, t == 0))


def test_rollout_buffer_holds_integer_actions(tmp_path):
    from sensorppo.train import Trainer, check_config

    cfg = _cfg(tmp_path / "r", "gru")
    params, _ = check_config(cfg)
    trainer = Trainer(cfg, tmp_path / "r", params)
    trainer.rollout()
    actions = trainer.buffer.actions
    assert actions.dtype == torch.int64 and actions.shape == (64, 2)
    assert set(actions.unique().tolist()) <= {0, 1}
    # The stored log-probs are the categorical's at the stored actions (no clipping in between).
    buf = trainer.buffer
    with torch.no_grad():
        logits, _, _ = trainer.agent(buf.obs.unsqueeze(2), trainer.agent.initial_state(1), buf.starts.unsqueeze(2))
    want = Categorical(logits=logits.squeeze(2)).log_prob(actions)
    torch.testing.assert_close(buf.logprobs, want, atol=1e-5, rtol=1e-5)


# ---- the categorical head ----


def _agent(seeds=(3, 4), encoder: str = "mlp") -> Agent:
    return Agent(list(seeds), in_dim=8, act_dim=5, encoder=encoder, arch=TINY, action_space="discrete")


def test_log_prob_and_entropy_match_torch_categorical():
    agent = _agent()
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(3, 2, 4, 5, generator=g) * 3.0
    logits[0, 0, 0] = torch.tensor([50.0, -50.0, 0.0, -1e4, 2.0])  # nearly deterministic, a p that rounds to 0
    logits[1, 1, 2] = torch.full((5,), 7.0)  # uniform
    actions = torch.randint(0, 5, (3, 2, 4), generator=g)
    ref = Categorical(logits=logits)
    torch.testing.assert_close(agent.log_prob(logits, actions), ref.log_prob(actions), atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(agent.entropy(logits), ref.entropy(), atol=1e-6, rtol=1e-6)
    assert torch.isclose(agent.entropy(logits)[1, 1, 2], torch.tensor(math.log(5)))


def test_samples_follow_the_categorical():
    """The Gumbel-max draw from per-seed uniforms has the softmax's frequencies."""
    agent = _agent(seeds=(1,))
    logits = torch.tensor([[1.0, 0.0, -1.0, 2.0, 0.5]])
    n = 40_000
    u = agent.rollout_noise(n, torch.Generator().manual_seed(3))  # [n, 5]
    draws = agent.sample(logits.expand(n, 5), u)
    assert draws.dtype == torch.int64
    freq = torch.bincount(draws, minlength=5).double() / n
    p = torch.softmax(logits[0].double(), -1)
    assert (freq - p).abs().max() < 4 * math.sqrt(0.25 / n), (freq, p)


def test_logits_layer_is_orthogonal_with_gain_001():
    agent = _agent(seeds=(7,))
    w = agent.actor_head.weight[0].T  # [out, in], as nn.Linear stores it
    # Orthogonal rows scaled by 0.01 (out < in): W W^T = 0.01^2 I.
    torch.testing.assert_close(w @ w.T, 1e-4 * torch.eye(5), atol=1e-7, rtol=0)
    assert agent.log_std is None and agent.discrete


def test_box_agent_is_unchanged_by_the_new_head():
    """A continuous agent built as before draws the same weights (its head is built in the same order)."""
    a = Agent([3], in_dim=8, act_dim=2, encoder="gru", arch=TINY)
    b = Agent([3], in_dim=8, act_dim=2, encoder="gru", arch=TINY, action_space="box")
    d = _agent(seeds=(3,), encoder="gru")
    for (name, pa), (_, pb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(pa, pb), name
    for name, p in d.actor_encoder.state_dict().items():  # the encoder precedes the head: same draws
        assert torch.equal(p, a.actor_encoder.state_dict()[name]), name
    assert set(a.state_dict()) - set(d.state_dict()) == {"log_std"}
    with pytest.raises(ValueError, match="unknown action_space 'multi'; known: box, discrete"):
        Agent([3], in_dim=8, act_dim=2, action_space="multi")


# ---- evaluation: argmax, deterministic ----


def test_argmax_evaluation_is_deterministic(runs):
    run = load_run(runs["gru"])
    results = []
    for _ in range(2):
        pipe = make_eval_pipeline(run, "paper", 123)
        results.append(run_episodes(run, pipe, episodes=3))
        pipe.close()
    assert results[0] == results[1]
    assert all(len(r) == 3 for r in results[0])
    policy = sensorppo.load(runs["gru"], seed=1)
    obs = np.random.default_rng(1).normal(size=(5, 4))
    logits, _ = policy.logits(obs, episode_start=np.ones(5, bool))
    action, _ = policy.act(obs, episode_start=np.ones(5, bool))
    np.testing.assert_array_equal(action, logits.argmax(-1))


def test_evaluate_cli_writes_returns(runs, tmp_path):
    from sensorppo.analysis.evaluate import evaluate_run

    df = evaluate_run(runs["mlp"], eval_failures=["none"], episodes=2)
    assert set(df.seed) == {1, 2} and (df["return"] >= 1).all()


# ---- seed in an ensemble equals the seed alone ----


@pytest.mark.parametrize("encoder", ["mlp", "gru", "transformer"])
def test_seed_in_ensemble_trains_like_solo(tmp_path, encoder):
    ens_dir = train(_cfg(tmp_path / "ens", encoder, seed=1, num_seeds=3, total_steps=192))
    solo_dir = train(_cfg(tmp_path / "solo", encoder, seed=2, num_seeds=1, total_steps=192))
    ens = pd.read_csv(ens_dir / "metrics.csv")
    solo = pd.read_csv(solo_dir / "metrics.csv")
    ens2 = ens[ens.seed == 2].reset_index(drop=True)
    assert len(ens2) == len(solo) == 3
    np.testing.assert_allclose(ens2[LOSS_COLUMNS].to_numpy(), solo[LOSS_COLUMNS].to_numpy(), rtol=1e-4, atol=1e-5)
    ep_e = pd.read_csv(ens_dir / "episodes.csv")
    ep_s = pd.read_csv(solo_dir / "episodes.csv")
    ep_e = ep_e[ep_e.seed == 2].reset_index(drop=True)
    assert len(ep_s) > 3
    np.testing.assert_array_equal(ep_e[["return", "length"]].to_numpy(), ep_s[["return", "length"]].to_numpy())
    a, b = load_checkpoint(ens_dir / "model.pt")["agent"], load_checkpoint(solo_dir / "model.pt")["agent"]
    for name, value in b.items():
        torch.testing.assert_close(a[name][1:2], value, atol=1e-5, rtol=1e-4)


# ---- export ----


def _sensitive(policy) -> None:
    """Logits ~1 that move with every feature (a trained head's gain of 0.01 would hide differences)."""
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for head in (policy.agent.actor_head, policy.agent.critic_head):
            head.weight.copy_(torch.randn(head.weight.shape, generator=g) / math.sqrt(head.in_features))


FORMATS = ["torchscript", pytest.param("onnx", marks=needs_ort)]


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("encoder", known_encoders())
def test_export_gives_the_policy_action_and_logits(runs, encoder, fmt, tmp_path):
    policy = sensorppo.load(runs[encoder], seed=2)
    _sensitive(policy)
    path = export_policy(policy, tmp_path / f"p.{'onnx' if fmt == 'onnx' else 'pt'}", fmt, value=True)
    run = load_exported(path, fmt)
    worst = compare_with_policy(policy, {fmt: run}, steps=200, n=3)[fmt]
    # The outputs' names, dtypes and shapes; both actions occur (the comparison is not vacuous).
    obs = np.random.default_rng(0).normal(size=(64, 4)).astype(np.float32) * 3
    state = policy.initial_state(64)
    feeds = {"obs": obs, "mask": np.ones_like(obs), "episode_start": np.ones(64, bool),
             **{f"state_in.{k}": v for k, v in state.items()}}
    outs = run(feeds)
    # float32 rounding, relative to the value's size: ONNX Runtime orders a recurrence's sums its own way, and
    # by how much depends on the CPU (LinOSS's value differed by 1.1e-5 on an AMD EPYC, on every version).
    value_scale = max(1.0, float(np.abs(outs["value"]).max()))
    assert worst["action"] == 0.0 and worst["logits"] <= 1e-5 and worst["value"] <= 1e-5 * value_scale, worst
    assert outs["action"].dtype == np.int64 and outs["action"].shape == (64,)
    assert outs["logits"].shape == (64, 2) and set(np.unique(outs["action"])) == {0, 1}
    np.testing.assert_array_equal(outs["action"], outs["logits"].argmax(-1))
    act, _ = policy.act(obs, state=state, episode_start=np.ones(64, bool))
    np.testing.assert_array_equal(outs["action"], act)


# ---- the condition file: permanently failed velocity sensors ----


def test_no_velocity_condition_fails_both_velocities_for_good():
    cfg = TrainConfig(env="CartPole-v1", failure=str(NO_VELOCITY))
    params = cfg.failure_settings.resolve()
    pipe = EnvPipeline("CartPole-v1", [1, 2, 3], params)
    first = pipe.reset()
    masks = [pipe.last_mask.copy()]
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(1500):
        res = pipe.step(rng.integers(0, 2, size=3))
        ends += len(res.episodes)
        masks.append(pipe.last_mask.copy())
        assert (res.obs[:, [1, 3]] == 0).all() and (res.obs[:, [5, 7]] == 0).all()
    assert ends > 20  # many episode starts, each drawn from the stationary state: down
    masks = np.asarray(masks)
    np.testing.assert_array_equal(masks, np.broadcast_to([1.0, 0.0, 1.0, 0.0], masks.shape))
    assert (first[:, [1, 3]] == 0).all()


# ---- the env side ----


def test_pipeline_checks_discrete_actions_and_does_not_clip():
    pipe = EnvPipeline("CartPole-v1", [1, 2], get_preset("none"))
    assert pipe.discrete and pipe.act_dim == 2 and pipe.act_low is None
    pipe.reset()
    pipe.step(np.array([0, 1]))
    with pytest.raises(ValueError, match=r"Discrete\(2\) actions must lie in \[0, 2\), got \[0, 2\]"):
        pipe.step(np.array([0, 2]))
    with pytest.raises(ValueError, match="must be integers"):
        pipe.step(np.array([0.0, 1.0]))


def test_action_space_kinds():
    assert action_space_kind(gym.spaces.Discrete(3)) == "discrete"
    assert action_space_kind(gym.spaces.Box(-1, 1, (2,))) == "box"
    with pytest.raises(ValueError, match=r"must be a flat Box \(continuous actions\) or Discrete\(n\)"):
        action_space_kind(gym.spaces.MultiDiscrete([2, 3]), "X-v0")
    with pytest.raises(ValueError, match="must start at 0"):
        action_space_kind(gym.spaces.Discrete(3, start=1), "X-v0")
    assert isinstance(make_env("CartPole-v1").action_space, gym.spaces.Discrete)


def test_sensor_failure_wrapper_passes_discrete_actions_through():
    env = SensorFailure(gym.make("CartPole-v1"), preset="paper", groups=2)
    assert env.action_space == gym.spaces.Discrete(2)
    env.reset(seed=0)
    obs, *_ = env.step(1)
    assert obs.shape == (8,)


# ---- records, info, bound ----


def test_info_names_the_action_space(runs):
    info = run_info(runs["mlp"])
    assert info["action_space"] == "discrete"
    assert "CartPole-v1 (discrete actions)" in format_info(info)


def test_bound_refuses_a_discrete_run(runs):
    from sensorppo.bound.run_session import open_run

    with pytest.raises(ValueError, match="the bound needs a continuous \\(Box\\) action space"):
        open_run(runs["mlp"])


def test_continuous_configs_do_not_record_the_kind(tmp_path):
    """config.json of a continuous run keeps the keys it had before discrete actions existed."""
    cfg = TrainConfig(env="Hopper-v4", run_dir=str(tmp_path / "h"))
    assert "action_space" not in cfg.to_dict()
    assert TrainConfig.from_record(cfg.to_dict()).action_space == "box"


def test_a_continuous_run_saved_before_discrete_actions_loads_unchanged(tmp_path):
    """A stored Hopper run (checkpoint format 2, no action_space anywhere) loads and acts as before."""
    src = ROOT / "docs/results/study-hopper-200k/Hopper-v4/mlp/none/seeds-1-4"
    if not (src / "model.pt").is_file():
        pytest.skip("the stored study run is not in this checkout")
    run = tmp_path / "old"
    run.mkdir()
    for name in ("config.json", "status.json", "model.pt"):
        (run / name).write_bytes((src / name).read_bytes())
    assert "action_space" not in json.loads((run / "config.json").read_text())
    assert "action_space" not in load_checkpoint(run / "model.pt")
    policy = sensorppo.load(run, seed=2)
    assert policy.action_space == "box" and not policy.discrete and policy.agent.log_std is not None
    action, _ = policy.act(np.zeros((2, policy.obs_dim)))
    assert action.shape == (2, 3) and action.dtype == np.float32


def test_normalize_none_passes_raw_observations_and_rewards():
    """--normalize none: CleanRL's discrete chain (raw values, still clipped); the default normalizes."""
    raw_pipe = EnvPipeline("CartPole-v1", [1], get_preset("none"), append_mask=False, normalize="none")
    norm_pipe = EnvPipeline("CartPole-v1", [1], get_preset("none"), append_mask=False)
    env = gym.make("CartPole-v1")
    obs, _ = env.reset(seed=1)
    np.testing.assert_allclose(raw_pipe.reset()[0], obs, rtol=1e-7)
    assert not np.allclose(norm_pipe.reset()[0], obs)
    for t in range(5):
        res = raw_pipe.step(np.array([t % 2]))
        obs, r, *_ = env.step(t % 2)
        np.testing.assert_allclose(res.obs[0], obs, rtol=1e-7)
        np.testing.assert_allclose(res.reward, [r], rtol=1e-7)
        norm_pipe.step(np.array([t % 2]))
    assert norm_pipe.obs_rms.count[0] > 5 and raw_pipe.obs_rms.count[0] < 1
    with pytest.raises(ValueError, match="unknown normalize 'x'; known: cleanrl-continuous, none"):
        EnvPipeline("CartPole-v1", [1], get_preset("none"), normalize="x")
    cfg = TrainConfig(env="CartPole-v1", normalize="none")
    assert cfg.to_dict()["normalize"] == "none" and "normalize" not in TrainConfig(env="CartPole-v1").to_dict()


def test_a_discrete_run_resumes(tmp_path):
    """The CLI's config (action_space unset) matches the recorded one (discrete) when resuming."""
    import dataclasses

    cfg = _cfg(tmp_path / "r", "gru", num_seeds=1)
    assert cfg.action_space == "box"  # what a flag-built config holds before training looks at the env
    train(cfg, max_iterations=1)
    assert json.loads((tmp_path / "r" / "status.json").read_text())["iteration"] == 1
    train(dataclasses.replace(cfg, resume=True))
    status = json.loads((tmp_path / "r" / "status.json").read_text())
    assert status["state"] == "done" and status["iteration"] == 2
