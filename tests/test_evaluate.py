"""Evaluation: frozen training statistics, deterministic and repeatable, tidy eval.csv."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from sensorppo.analysis.evaluate import EVAL_COLUMNS, evaluate_run, make_eval_pipeline, run_episodes
from sensorppo.checkpoint import load_run
from sensorppo.config import TrainConfig
from sensorppo.train import train


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("eval")
    return train(TrainConfig(env="Hopper-v4", encoder="mlp", failure="paper", seed=1, num_seeds=2,
                             total_steps=512, num_steps=256, num_minibatches=4, update_epochs=1,
                             run_dir=str(tmp / "run"), progress=False, tensorboard=False))


def test_uses_frozen_training_statistics(run_dir):
    run = load_run(run_dir)
    pipe = make_eval_pipeline(run, "paper", eval_seed=1_000_000)
    before = {k: v.copy() for k, v in pipe.obs_rms.state_dict().items()}
    np.testing.assert_array_equal(before["mean"], run.obs_rms["mean"])  # loaded, not fresh zeros
    run_episodes(run, pipe, episodes=2)
    after = pipe.obs_rms.state_dict()
    for key in before:
        np.testing.assert_array_equal(before[key], after[key])  # never re-estimated


def test_statistics_change_the_outcome(run_dir):
    run = load_run(run_dir)
    base = run_episodes(run, make_eval_pipeline(run, "none", 7), episodes=1)
    run.obs_rms = {**run.obs_rms, "mean": run.obs_rms["mean"] + 3.0}
    shifted = run_episodes(run, make_eval_pipeline(run, "none", 7), episodes=1)
    assert base != shifted


def test_deterministic_and_repeatable(run_dir):
    a = evaluate_run(run_dir, ["none", "paper"], episodes=2)
    b = evaluate_run(run_dir, ["none", "paper"], episodes=2)
    pd.testing.assert_frame_equal(a.reset_index(drop=True), b.reset_index(drop=True))
    assert list(a.columns) == EVAL_COLUMNS
    assert set(a.eval_failure) == {"none", "paper"} and set(a.seed) == {1, 2}
    assert (a.groupby(["eval_failure", "seed"]).size() == 2).all()
    stored = pd.read_csv(run_dir / "eval.csv")
    assert len(stored) == 8  # re-evaluating a condition replaces its rows


def test_unknown_condition_rejected(run_dir):
    with pytest.raises(ValueError, match="sometimes"):
        evaluate_run(run_dir, ["sometimes"], episodes=1)


def _masks_per_episode(run, pipe, episodes: int) -> list[list[list[np.ndarray]]]:
    """Play deterministic episodes and collect, per seed and episode, the mask of every observation."""
    import torch

    k, d = pipe.k, pipe.obs_dim
    out: list[list[list[np.ndarray]]] = [[[]] for _ in range(k)]
    obs = pipe.reset()
    for i in range(k):
        out[i][0].append(obs[i, d:].copy())
    state, start = run.agent.initial_state(1), torch.ones(k, dtype=torch.bool)
    with torch.no_grad():
        while min(len(e) for e in out) <= episodes:
            mean, state = run.agent.policy_mean(torch.as_tensor(obs).view(1, k, 1, -1), state, start.view(1, k, 1))
            res = pipe.step(mean.view(k, -1).numpy())
            obs, start = res.obs, torch.as_tensor(res.done)
            for i in range(k):
                if res.done[i]:
                    out[i].append([])  # the returned observation starts the next episode
                out[i][-1].append(obs[i, d:].copy())
    return [e[:episodes] for e in out]


def test_kth_episode_faces_the_same_masks_whatever_the_policy(run_dir):
    import torch

    run = load_run(run_dir)
    a = _masks_per_episode(run, make_eval_pipeline(run, "paper", 11), episodes=4)
    with torch.no_grad():  # a different policy: episodes end at other times
        run.agent.actor_head.weight.mul_(-50.0)
    b = _masks_per_episode(run, make_eval_pipeline(run, "paper", 11), episodes=4)
    lengths_differ = False
    for seed_a, seed_b in zip(a, b, strict=True):
        for ep_a, ep_b in zip(seed_a, seed_b, strict=True):
            n = min(len(ep_a), len(ep_b))
            lengths_differ |= len(ep_a) != len(ep_b)
            assert n > 1
            np.testing.assert_array_equal(np.stack(ep_a[:n]), np.stack(ep_b[:n]))
    assert lengths_differ  # otherwise the test could not tell one shared stream from per-episode streams


def test_episode_streams_are_keyed_by_eval_seed_training_seed_and_episode(run_dir):
    from sensorppo.failure.process import episode_failure_rng

    draws = {key: episode_failure_rng(*key).random(3).tolist() for key in
             [(1, 2, 3), (1, 2, 4), (1, 3, 3), (2, 2, 3)]}
    assert len({tuple(v) for v in draws.values()}) == 4
    assert episode_failure_rng(1, 2, 3).random(3).tolist() == draws[(1, 2, 3)]
    with pytest.raises(ValueError, match="episode"):
        episode_failure_rng(1, 2, -1)
