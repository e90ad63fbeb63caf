"""A seed trained inside an ensemble equals the same seed trained alone."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

from sensorppo.config import TrainConfig
from sensorppo.envs.pipeline import EnvPipeline
from sensorppo.failure import get_preset
from sensorppo.nn.ensemble import per_seed_grad_clip_
from sensorppo.train import train

LOSS_COLUMNS = ["policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "explained_variance"]


def _cfg(tmp_path, name, seed, num_seeds, encoder="mlp", **kw):
    return TrainConfig(env="Hopper-v4", encoder=encoder, failure="paper", seed=seed, num_seeds=num_seeds,
                       total_steps=512, num_steps=256, num_minibatches=4, update_epochs=2,
                       run_dir=str(tmp_path / name), progress=False, tensorboard=False, **kw)


def test_masks_and_observations_match_solo():
    ens = EnvPipeline("Hopper-v4", [5, 6, 7], get_preset("paper"))
    solo = EnvPipeline("Hopper-v4", [6], get_preset("paper"))
    o_e, o_s = ens.reset(), solo.reset()
    np.testing.assert_array_equal(o_e[1], o_s[0])
    rng = np.random.default_rng(0)
    for _ in range(300):
        a = rng.uniform(-1, 1, size=(3, 3))
        r_e, r_s = ens.step(a), solo.step(a[1:2])
        np.testing.assert_array_equal(r_e.obs[1], r_s.obs[0])
        np.testing.assert_array_equal(r_e.reward[1], r_s.reward[0])
        np.testing.assert_array_equal(ens.last_mask[1], solo.last_mask[0])


@pytest.mark.parametrize("encoder", ["mlp", "gru"])
def test_seed_in_ensemble_trains_like_solo(tmp_path, encoder):
    torch.manual_seed(0)
    ens_dir = train(_cfg(tmp_path, "ens", 1, 3, encoder))
    solo_dir = train(_cfg(tmp_path, "solo", 2, 1, encoder))
    ens = pd.read_csv(ens_dir / "metrics.csv")
    solo = pd.read_csv(solo_dir / "metrics.csv")
    ens2 = ens[ens.seed == 2].reset_index(drop=True)
    assert len(ens2) == len(solo) == 2  # two iterations
    np.testing.assert_allclose(ens2[LOSS_COLUMNS].to_numpy(), solo[LOSS_COLUMNS].to_numpy(), rtol=1e-4, atol=1e-5)
    ep_e = pd.read_csv(ens_dir / "episodes.csv")
    ep_s = pd.read_csv(solo_dir / "episodes.csv")
    ep_e = ep_e[ep_e.seed == 2].reset_index(drop=True)
    np.testing.assert_allclose(ep_e[["return", "length"]].to_numpy(), ep_s[["return", "length"]].to_numpy(),
                               rtol=1e-5)


def test_fast_env_path_equals_gymnasium_step():
    fast = EnvPipeline("Hopper-v4", [3, 4], get_preset("paper"), fast_env=True, batched_env=False)
    slow = EnvPipeline("Hopper-v4", [3, 4], get_preset("paper"), fast_env=False)
    batched = EnvPipeline("Hopper-v4", [3, 4], get_preset("paper"), fast_env=True)  # the default
    assert all(f is not None for f in fast._fast) and all(f is None for f in slow._fast)
    assert batched._batched is not None and fast._batched is None and slow._batched is None
    first = slow.reset()
    np.testing.assert_array_equal(fast.reset(), first)
    np.testing.assert_array_equal(batched.reset(), first)
    rng = np.random.default_rng(1)
    ends = 0
    for _ in range(400):
        a = rng.uniform(-1.5, 1.5, size=(2, 3))
        rs = slow.step(a)
        for rf in (fast.step(a), batched.step(a)):
            np.testing.assert_array_equal(rf.obs, rs.obs)
            np.testing.assert_array_equal(rf.reward, rs.reward)
            np.testing.assert_array_equal(rf.done, rs.done)
            assert rf.episodes == rs.episodes
        ends += len(rs.episodes)
    assert ends > 0


def _loop_clip_(params, max_norm, k):
    """Reference: the sum-of-squares norm per seed and a per-parameter loop (the earlier implementation)."""
    sq = torch.zeros(k)
    grads = [p.grad for p in params if p.grad is not None]
    for g in grads:
        sq += g.detach().reshape(k, -1).pow(2).sum(1)
    norms = sq.sqrt()
    coef = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(coef.view(k, *([1] * (g.dim() - 1))))
    return norms


def test_per_seed_grad_clip_is_clip_grad_norm_per_seed():
    k = 5
    g = torch.Generator().manual_seed(0)
    shapes = [(4,), (3, 6), (2, 2, 7), (1,)]
    params = [torch.nn.Parameter(torch.zeros(k, *s)) for s in shapes]
    params.append(torch.nn.Parameter(torch.zeros(k, 3)))  # no gradient: skipped
    scale = torch.tensor([0.0, 0.01, 0.3, 2.0, 40.0])  # seed 0: zero gradient; seeds 1-2 below the max norm
    grads = [torch.randn(k, *s, generator=g) * scale.view(k, *([1] * len(s))) for s in shapes]
    for p, gr in zip(params[:-1], grads, strict=True):
        p.grad = gr.clone()
    norms = per_seed_grad_clip_(params, 0.5, k)
    clipped = [p.grad.clone() for p in params[:-1]]
    for s in range(k):
        solo = [torch.nn.Parameter(torch.zeros(*sh)) for sh in shapes]
        for p, gr in zip(solo, grads, strict=True):
            p.grad = gr[s].clone()
        ref = torch.nn.utils.clip_grad_norm_(solo, 0.5)
        torch.testing.assert_close(norms[s], ref, rtol=1e-6, atol=0)
        for p, c in zip(solo, clipped, strict=True):
            torch.testing.assert_close(c[s], p.grad, rtol=1e-6, atol=1e-12)
    for p, gr in zip(params[:-1], grads, strict=True):
        p.grad = gr.clone()
    ref_norms = _loop_clip_(params[:-1], 0.5, k)
    torch.testing.assert_close(norms, ref_norms, rtol=1e-6, atol=0)
    for p, c in zip(params[:-1], clipped, strict=True):
        torch.testing.assert_close(p.grad, c, rtol=1e-6, atol=1e-12)
    assert params[-1].grad is None
