"""The env pipeline, the PPO loss and the reward normalizer against the references they reproduce.

- :class:`EnvPipeline` (no failures, no mask) against gymnasium's own wrapper chain as CleanRL's
  ``ppo_continuous_action`` builds it, driven by hand with 0.29 ``SyncVectorEnv`` autoreset (reset
  right after the step that ends an episode, so the normalization statistics see both observations).
- :func:`ppo_loss` against CleanRL's loss written out line by line, one seed at a time.
- The pipeline's reward normalization against gymnasium's ``NormalizeReward`` on a scripted stream
  whose reward scale jumps (so the ±10 clip acts), with terminations and truncations.

Two known differences between the pipeline and the installed gymnasium 1.x chain, both below the
tolerances used here and both pinned by their own tests:

- gymnasium 1.x starts ``NormalizeObservation``'s statistics in float32, so its first update uses
  ``float32(1e-4) * var`` (variance 2.5e-12 lower than in float64). Gymnasium 0.29, which CleanRL
  targets and the pipeline follows, keeps them in float64; with float64 statistics every output is
  bit-identical (:func:`test_pipeline_bitwise_with_float64_statistics`).
- The pipeline clips actions against float64 bounds, so float32 actions (what the trainer passes)
  reach the env as float64 and the control cost is summed in float64; ``ClipAction`` clips against the
  float32 space bounds and keeps float32. Episode returns then differ by ~1e-9
  (:func:`test_float32_actions_bitwise_returns`, expected to fail).
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.wrappers.utils import RunningMeanStd
from torch import Tensor

from sensorppo.envs.pipeline import EnvPipeline
from sensorppo.failure import get_preset
from sensorppo.ppo.loss import ppo_loss

GAMMA = 0.99
CLIP = 10.0  # CleanRL's observation and reward clip
SEEDS = [3, 11]  # two envs, so rows of the batched pipeline must not leak into each other
SHORT_HOPPER = "SensorPPORefHopper30-v4"  # Hopper-v4 with a 30-step limit: truncations happen too
SCRIPTED = "SensorPPORefScripted-v0"


class ScriptedRewardEnv(gym.Env):
    """Rewards, terminations and truncations drawn from the env's own seeded generator.

    Rewards are tiny (scale 1e-4) for the env's first ``QUIET`` steps, across resets, and of order one
    afterwards: while the return statistics catch up with the jump, normalized rewards exceed the ±10
    clip. Terminations and truncations are independent, so some steps are truncated only (the
    discounted-return accumulator must survive them) and some are both.
    """

    QUIET = 200

    observation_space = gym.spaces.Box(-np.inf, np.inf, (4,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self) -> None:
        self.lifetime_steps = 0  # not reset with the episode: the reward scale follows it

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return self.np_random.normal(size=4), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        rng = self.np_random
        self.lifetime_steps += 1
        scale = 1e-4 if self.lifetime_steps <= self.QUIET else 1.0
        reward = scale * (1.0 + rng.normal())
        u = rng.random(2)
        return rng.normal(size=4), float(reward), bool(u[0] < 0.04), bool(u[1] < 0.06), {}


@pytest.fixture(scope="module", autouse=True)
def _registered_envs() -> Iterator[None]:
    """Register the test-only env ids for this module and remove them afterwards."""
    gym.register(SHORT_HOPPER, entry_point="gymnasium.envs.mujoco.hopper_v4:HopperEnv", max_episode_steps=30)
    gym.register(SCRIPTED, entry_point=ScriptedRewardEnv)
    yield
    for env_id in (SHORT_HOPPER, SCRIPTED):
        gym.envs.registry.pop(env_id, None)


# ---------------------------------------------------------------------------------------------------
# The reference: gymnasium's wrappers in CleanRL's order, stepped with 0.29 SyncVectorEnv autoreset.
# ---------------------------------------------------------------------------------------------------
def cleanrl_chain(env_id: str, float64_stats: bool = False) -> gym.Env:
    """``make_env`` of CleanRL's ppo_continuous_action, written for gymnasium 1.x.

    ``FlattenObservation`` is left out (a no-op on a flat Box). ``float64_stats`` replaces
    ``NormalizeObservation``'s float32-initialised statistics with float64 ones, as in gymnasium 0.29.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # MuJoCo v4 deprecation notices
        env = gym.make(env_id)
    env = gym.wrappers.RecordEpisodeStatistics(env)
    env = gym.wrappers.ClipAction(env)
    env = gym.wrappers.NormalizeObservation(env)
    if float64_stats:
        env.obs_rms = RunningMeanStd(shape=env.observation_space.shape, dtype=np.float64)
    # gymnasium 1.x requires the observation space argument; the clip keeps the Box's shape and dtype.
    env = gym.wrappers.TransformObservation(env, lambda obs: np.clip(obs, -CLIP, CLIP), env.observation_space)
    env = gym.wrappers.NormalizeReward(env, gamma=GAMMA)
    env = gym.wrappers.TransformReward(env, lambda r: np.clip(r, -CLIP, CLIP))
    return env


@dataclass
class Trace:
    """What K envs returned over a run: ``obs [T+1, K, D]`` (row 0 from reset), the rest ``[T, K]``."""

    obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    final_obs: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)  # (t, k) -> last obs
    episodes: list[tuple[int, int, float, int]] = field(default_factory=list)  # (t, k, raw return, length)


def hopper_actions(steps: int, k: int, dtype: type, quiet: int = 200, seed: int = 2024) -> np.ndarray:
    """``[steps, K, 3]`` random actions: tiny for ``quiet`` steps, then uniform in ±1.5.

    The quiet phase shrinks the observation variance so the later kicks push normalized features past
    the ±10 clip; ±1.5 puts a third of the components outside the action bounds, so clipping matters.
    """
    rng = np.random.default_rng(seed)
    scale = np.where(np.arange(steps) < quiet, 0.02, 1.5)[:, None, None]
    return (rng.uniform(-1.0, 1.0, (steps, k, 3)) * scale).astype(dtype)


def run_chain(env_id: str, seeds: list[int], actions: np.ndarray, float64_stats: bool = False) -> Trace:
    """Step one reference chain per seed; on an episode end reset it at once, as 0.29's SyncVectorEnv."""
    envs = [cleanrl_chain(env_id, float64_stats) for _ in seeds]
    steps, k = actions.shape[:2]
    first = [env.reset(seed=s)[0] for env, s in zip(envs, seeds, strict=True)]
    obs = np.empty((steps + 1, k, first[0].shape[0]), dtype=first[0].dtype)
    obs[0] = first
    trace = Trace(obs, np.empty((steps, k)), np.zeros((steps, k), bool), np.zeros((steps, k), bool))
    for t in range(steps):
        for i, env in enumerate(envs):
            o, r, te, tr, info = env.step(actions[t, i])
            trace.reward[t, i], trace.terminated[t, i], trace.truncated[t, i] = r, te, tr
            if te or tr:
                trace.final_obs[t, i] = o
                trace.episodes.append((t, i, float(info["episode"]["r"]), int(info["episode"]["l"])))
                o, _ = env.reset()
            obs[t + 1, i] = o
    for env in envs:
        env.close()
    return trace


def run_pipeline(env_id: str, seeds: list[int], actions: np.ndarray, **kwargs: Any) -> tuple[Trace, EnvPipeline]:
    """Step an :class:`EnvPipeline` with no failures and no mask bits on the same actions."""
    pipe = EnvPipeline(env_id, seeds, get_preset("none"), gamma=GAMMA, append_mask=False, **kwargs)
    steps, k = actions.shape[:2]
    first = pipe.reset()
    obs = np.empty((steps + 1, *first.shape), dtype=first.dtype)
    obs[0] = first
    trace = Trace(obs, np.empty((steps, k)), np.zeros((steps, k), bool), np.zeros((steps, k), bool))
    for t in range(steps):
        res = pipe.step(actions[t])
        obs[t + 1] = res.obs
        trace.reward[t], trace.terminated[t], trace.truncated[t] = res.reward, res.terminated, res.truncated
        for i in np.flatnonzero(res.done):
            trace.final_obs[t, int(i)] = res.final_obs[i]
        trace.episodes.extend((t, i, ret, length) for i, ret, length in res.episodes)
    pipe.close()
    return trace, pipe


def assert_same_boundaries(got: Trace, ref: Trace) -> None:
    """Identical flags, identical episode ends and lengths, final observations from the same steps."""
    np.testing.assert_array_equal(got.terminated, ref.terminated)
    np.testing.assert_array_equal(got.truncated, ref.truncated)
    assert sorted(got.final_obs) == sorted(ref.final_obs)
    assert [e[:2] + e[3:] for e in got.episodes] == [e[:2] + e[3:] for e in ref.episodes]


@pytest.mark.parametrize("action_dtype", [np.float64, np.float32])
@pytest.mark.parametrize("fast_env", [True, False])
@pytest.mark.parametrize("env_id", ["Hopper-v4", SHORT_HOPPER])
def test_pipeline_matches_gymnasium_chain(env_id: str, fast_env: bool, action_dtype: type) -> None:
    """Normalized observations and rewards within float32 rounding, identical flags and episodes."""
    steps = 500
    actions = hopper_actions(steps, len(SEEDS), action_dtype)
    ref = run_chain(env_id, SEEDS, actions)
    got, pipe = run_pipeline(env_id, SEEDS, actions, fast_env=fast_env)
    # the requested stepping path is the one tested (fast: all envs batched in one MuJoCo call)
    assert (pipe._batched is not None) == fast_env and pipe._fast[0] is None

    # The reference stream exercises what is compared: clipping of actions, observations and rewards,
    # several episode ends per env, and (on the short-limit Hopper) truncations.
    assert (np.abs(actions) > 1.0).mean() > 0.1
    assert (np.abs(ref.obs) == CLIP).sum() >= 2 and (np.abs(ref.obs) > CLIP / 2).sum() >= 20
    assert (np.abs(ref.reward) == CLIP).any()
    assert all((ref.terminated | ref.truncated)[:, i].sum() >= 5 for i in range(len(SEEDS)))
    assert ref.truncated.any() == (env_id == SHORT_HOPPER)

    assert_same_boundaries(got, ref)
    assert got.obs.dtype == ref.obs.dtype == np.float32
    np.testing.assert_allclose(got.obs, ref.obs, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got.reward, ref.reward, rtol=1e-5, atol=1e-5)
    for key, final in ref.final_obs.items():
        np.testing.assert_allclose(got.final_obs[key], final, rtol=1e-5, atol=1e-5, err_msg=str(key))
    got_returns = np.array([e[2] for e in got.episodes])
    ref_returns = np.array([e[2] for e in ref.episodes])
    if action_dtype is np.float64:
        np.testing.assert_array_equal(got_returns, ref_returns)  # raw rewards, same float64 sums
    else:
        # The control cost is summed in float64 here and in float32 by ClipAction's output (see module doc).
        np.testing.assert_allclose(got_returns, ref_returns, rtol=1e-8, atol=0)


@pytest.mark.parametrize("fast_env", [True, False])
def test_pipeline_bitwise_with_float64_statistics(fast_env: bool) -> None:
    """With gymnasium 0.29's float64 observation statistics and float64 actions, every output is equal."""
    actions = hopper_actions(300, len(SEEDS), np.float64)
    ref = run_chain(SHORT_HOPPER, SEEDS, actions, float64_stats=True)
    got, _ = run_pipeline(SHORT_HOPPER, SEEDS, actions, fast_env=fast_env)
    assert_same_boundaries(got, ref)
    np.testing.assert_array_equal(got.obs, ref.obs)
    np.testing.assert_array_equal(got.reward, ref.reward)
    for key, final in ref.final_obs.items():
        np.testing.assert_array_equal(got.final_obs[key], final, err_msg=str(key))
    assert got.episodes == ref.episodes


@pytest.mark.xfail(
    strict=True,
    reason="EnvPipeline.step clips actions against float64 bounds, so float32 actions reach the env as "
    "float64 and the control cost is summed in float64; CleanRL's ClipAction clips against the float32 "
    "space bounds and keeps float32. Episode returns differ by ~1e-9 (physics is unaffected).",
)
def test_float32_actions_bitwise_returns() -> None:
    """Float32 actions, as the trainer passes them, give CleanRL's raw episode returns bit for bit."""
    actions = hopper_actions(300, len(SEEDS), np.float32)
    ref = run_chain(SHORT_HOPPER, SEEDS, actions, float64_stats=True)
    got, _ = run_pipeline(SHORT_HOPPER, SEEDS, actions)
    assert_same_boundaries(got, ref)
    np.testing.assert_array_equal(got.obs, ref.obs)  # same physics: the clipped values are equal
    assert [e[2] for e in got.episodes] == [e[2] for e in ref.episodes]


# ---------------------------------------------------------------------------------------------------
# Reward normalization against gymnasium's NormalizeReward.
# ---------------------------------------------------------------------------------------------------
def test_reward_normalization_matches_gymnasium() -> None:
    """Per env: the same accumulator, return statistics and clipped normalized rewards as gymnasium.

    The accumulator restarts on termination only; truncated-only steps carry it over.
    """
    steps, seeds = 600, [5, 6]
    pipe = EnvPipeline(SCRIPTED, seeds, get_preset("none"), gamma=GAMMA, append_mask=False)
    refs = []
    for seed in seeds:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            base = gym.make(SCRIPTED)
        norm = gym.wrappers.NormalizeReward(base, gamma=GAMMA)
        refs.append((gym.wrappers.TransformReward(norm, lambda r: np.clip(r, -CLIP, CLIP)), norm))
        refs[-1][0].reset(seed=seed)
    pipe.reset()
    ref_reward = np.empty((steps, len(seeds)))
    got_reward = np.empty((steps, len(seeds)))
    ref_acc = np.empty((steps, len(seeds)))
    got_acc = np.empty((steps, len(seeds)))
    got_term = np.zeros((steps, len(seeds)), bool)
    got_trunc = np.zeros((steps, len(seeds)), bool)
    terminated = np.zeros((steps, len(seeds)), bool)
    truncated = np.zeros((steps, len(seeds)), bool)
    zeros = np.zeros((len(seeds), 1), np.float32)
    for t in range(steps):
        res = pipe.step(zeros)
        got_reward[t], got_acc[t] = res.reward, pipe.discounted
        got_term[t], got_trunc[t] = res.terminated, res.truncated
        for i, (env, norm) in enumerate(refs):
            _, r, te, tr, _ = env.step(zeros[i])
            ref_reward[t, i], ref_acc[t, i] = r, norm.discounted_reward[0]
            terminated[t, i], truncated[t, i] = te, tr
            if te or tr:
                env.reset()
        # The return statistics the normalization divides by, after this step's update.
        np.testing.assert_allclose(pipe.ret_rms.var, [n.return_rms.var for _, n in refs], rtol=1e-10, err_msg=str(t))

    # The stream covers what is compared: clipped rewards, rewards in (5, 10), truncated-only steps
    # (where the accumulator must carry over) and steps both terminated and truncated.
    assert (np.abs(ref_reward) == CLIP).sum() >= 3
    assert ((np.abs(ref_reward) > CLIP / 2) & (np.abs(ref_reward) < CLIP)).sum() >= 3
    assert (truncated & ~terminated).sum() >= 20
    assert (terminated & truncated).any()

    np.testing.assert_array_equal(got_term, terminated)
    np.testing.assert_array_equal(got_trunc, truncated)
    np.testing.assert_allclose(got_acc, ref_acc, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(got_reward, ref_reward, rtol=1e-10, atol=1e-12)
    pipe.close()


# ---------------------------------------------------------------------------------------------------
# The PPO loss against CleanRL's ppo_continuous_action, one seed at a time.
# ---------------------------------------------------------------------------------------------------
PPO_COEFS = {"clip_coef": 0.2, "vf_coef": 0.5, "ent_coef": 0.01}


def cleanrl_loss(
    newlogprob: Tensor,
    oldlogprob: Tensor,
    entropy: Tensor,
    newvalue: Tensor,
    oldvalue: Tensor,
    advantages: Tensor,
    returns: Tensor,
    *,
    clip_coef: float,
    clip_vloss: bool,
    vf_coef: float,
    ent_coef: float,
    norm_adv: bool,
) -> dict[str, Tensor | float]:
    """The loss block of CleanRL's ppo_continuous_action for one flat minibatch of one seed."""
    logratio = newlogprob - oldlogprob
    ratio = logratio.exp()
    with torch.no_grad():
        approx_kl = ((ratio - 1) - logratio).mean()
        clipfrac = ((ratio - 1.0).abs() > clip_coef).float().mean().item()
    mb_advantages = advantages
    if norm_adv:
        mb_advantages = (mb_advantages - mb_advantages.mean()) / (mb_advantages.std() + 1e-8)
    pg_loss1 = -mb_advantages * ratio
    pg_loss2 = -mb_advantages * torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef)
    pg_loss = torch.max(pg_loss1, pg_loss2).mean()
    if clip_vloss:
        v_loss_unclipped = (newvalue - returns) ** 2
        v_clipped = oldvalue + torch.clamp(newvalue - oldvalue, -clip_coef, clip_coef)
        v_loss_clipped = (v_clipped - returns) ** 2
        v_loss = 0.5 * torch.max(v_loss_unclipped, v_loss_clipped).mean()
    else:
        v_loss = 0.5 * ((newvalue - returns) ** 2).mean()
    entropy_loss = entropy.mean()
    loss = pg_loss - ent_coef * entropy_loss + v_loss * vf_coef
    return {"loss": loss, "policy_loss": pg_loss, "value_loss": v_loss, "entropy": entropy_loss,
            "approx_kl": approx_kl, "clipfrac": clipfrac}


def loss_inputs(seed: int, partial_mask: bool, k: int = 3, shape: tuple[int, int] = (16, 4)) -> dict[str, Tensor]:
    """Random ``[K, T, B]`` float32 loss inputs; each seed has its own advantage and value scale.

    Per-seed scales make a normalization over all seeds at once visible; the log-ratio spread puts
    ratios on both sides of the clip range, and value changes straddle ±clip_coef.
    """
    g = torch.Generator().manual_seed(seed)
    full = (k, *shape)

    def randn(scale: Tensor | float = 1.0, loc: Tensor | float = 0.0) -> Tensor:
        return torch.randn(full, generator=g) * scale + loc

    per_seed = torch.tensor([0.3, 1.0, 4.0]).view(k, 1, 1)
    old_logprob = randn(1.0, -1.5)
    old_value = randn(per_seed)
    mask = torch.rand(full, generator=g) < (0.7 if partial_mask else 2.0)
    mask[:, :2] = True  # at least two samples per seed, so the unbiased std is defined
    return {
        "new_logprob": old_logprob + randn(0.25),
        "old_logprob": old_logprob,
        "entropy": randn(0.2, 1.4),
        "new_value": old_value + randn(0.3),
        "old_value": old_value,
        "advantages": randn(per_seed, per_seed * 0.5),
        "returns": old_value + randn(per_seed),
        "mask": mask,
    }


@pytest.mark.parametrize("partial_mask", [False, True])
@pytest.mark.parametrize("norm_adv", [True, False])
@pytest.mark.parametrize("clip_vloss", [True, False])
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_ppo_loss_matches_cleanrl(seed: int, clip_vloss: bool, norm_adv: bool, partial_mask: bool) -> None:
    """Every term and the gradients equal CleanRL's, computed seed by seed on the unmasked samples."""
    inputs = loss_inputs(seed, partial_mask)
    new_logprob = inputs["new_logprob"].clone().requires_grad_(True)
    new_value = inputs["new_value"].clone().requires_grad_(True)
    terms = ppo_loss(new_logprob, inputs["old_logprob"], inputs["entropy"], new_value, inputs["old_value"],
                     inputs["advantages"], inputs["returns"], inputs["mask"],
                     clip_vloss=clip_vloss, norm_adv=norm_adv, **PPO_COEFS)
    terms.loss.sum().backward()  # seeds are independent, so each seed's gradient is its own loss's
    mask = inputs["mask"]
    tol = {"rtol": 1e-6, "atol": 1e-6}
    clipped_ratio = clipped_value = 0
    for k in range(mask.shape[0]):
        sel = {name: x[k][mask[k]] for name, x in inputs.items() if name != "mask"}
        lp = sel["new_logprob"].clone().requires_grad_(True)
        v = sel["new_value"].clone().requires_grad_(True)
        ref = cleanrl_loss(lp, sel["old_logprob"], sel["entropy"], v, sel["old_value"], sel["advantages"],
                           sel["returns"], clip_vloss=clip_vloss, norm_adv=norm_adv, **PPO_COEFS)
        ref["loss"].backward()
        for name, value in ref.items():
            got = getattr(terms, name)[k]
            torch.testing.assert_close(got, torch.as_tensor(value, dtype=got.dtype), **tol, msg=f"{name}[{k}]")
        torch.testing.assert_close(new_logprob.grad[k][mask[k]], lp.grad, **tol)
        torch.testing.assert_close(new_value.grad[k][mask[k]], v.grad, **tol)
        # Masked-out samples take no part in the loss.
        assert not new_logprob.grad[k][~mask[k]].any() and not new_value.grad[k][~mask[k]].any()
        clipped_ratio += ref["clipfrac"] > 0
        clipped_value += int(((sel["new_value"] - sel["old_value"]).abs() > PPO_COEFS["clip_coef"]).sum())
    assert clipped_ratio == mask.shape[0] and clipped_value > 0  # both clips are active in the data
