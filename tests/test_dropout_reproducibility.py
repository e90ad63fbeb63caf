"""Dropout masks come from per-seed streams: runs with dropout repeat bit for bit, a resumed run is the
uninterrupted run, and a seed inside an ensemble draws the masks it draws alone."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest
import torch

from sensorppo.checkpoint import load_checkpoint
from sensorppo.config import TrainConfig
from sensorppo.encoders import EncoderConfig, build_encoder
from sensorppo.nn.dropout import DropoutStreams, dropout_mask, dropout_streams
from sensorppo.nn.ensemble import SeedInit
from sensorppo.seeds import dropout_seed, init_seed, noise_seed
from sensorppo.train import train

# A small Transformer (and a 2-layer GRU with dropout between its layers) so each run takes seconds.
ARCH = {
    "transformer": dataclasses.replace(EncoderConfig(), hidden_size=32, ff_size=64, num_layers=2, dropout=0.1),
    "gru": dataclasses.replace(EncoderConfig(), hidden_size=16, num_layers=2, dropout=0.2),
}


def _cfg(tmp_path, name, encoder="transformer", seed=3, num_seeds=1, **kw):
    base = dict(env="Hopper-v4", encoder=encoder, failure="paper", seed=seed, num_seeds=num_seeds,
                total_steps=768, num_steps=256, num_minibatches=4, update_epochs=2, checkpoint_every=1,
                arch=ARCH[encoder], run_dir=str(tmp_path / name), progress=False, tensorboard=False)
    base.update(kw)
    return TrainConfig(**base)


def _agent(run_dir):
    return load_checkpoint(run_dir / "model.pt")["agent"]


@pytest.mark.parametrize("encoder", ["transformer", "gru"])
def test_two_identical_runs_with_dropout_are_bit_identical(tmp_path, encoder):
    torch.manual_seed(0)
    a = train(_cfg(tmp_path, "a", encoder))
    torch.manual_seed(12345)  # the global generator must not matter
    b = train(_cfg(tmp_path, "b", encoder))
    pa, pb = _agent(a), _agent(b)
    assert all(torch.equal(pa[key], pb[key]) for key in pa)
    assert (a / "episodes.csv").read_bytes() == (b / "episodes.csv").read_bytes()
    cols = ["policy_loss", "value_loss", "approx_kl", "clipfrac"]
    assert pd.read_csv(a / "metrics.csv")[cols].equals(pd.read_csv(b / "metrics.csv")[cols])


def test_kill_and_resume_with_dropout_equals_the_straight_run(tmp_path):
    straight = train(_cfg(tmp_path, "straight"))
    cfg = _cfg(tmp_path, "resumed")
    train(cfg, max_iterations=1)
    torch.manual_seed(999)  # a fresh process would start the global generator anywhere
    train(dataclasses.replace(cfg, resume=True))
    pa, pb = _agent(straight), _agent(tmp_path / "resumed")
    assert all(torch.equal(pa[key], pb[key]) for key in pa)
    cols = ["global_step", "policy_loss", "value_loss", "approx_kl"]
    ma, mb = pd.read_csv(straight / "metrics.csv"), pd.read_csv(tmp_path / "resumed" / "metrics.csv")
    np.testing.assert_array_equal(ma[cols].to_numpy(), mb[cols].to_numpy())


@pytest.mark.parametrize("encoder", ["transformer", "gru"])
def test_seed_in_ensemble_equals_solo_with_dropout_on(tmp_path, encoder):
    ens = train(_cfg(tmp_path, "ens", encoder, seed=1, num_seeds=2))
    solo = train(_cfg(tmp_path, "solo", encoder, seed=2, num_seeds=1))
    a, b = _agent(ens), _agent(solo)
    for key in b:
        torch.testing.assert_close(a[key][1:2], b[key], rtol=1e-5, atol=1e-6)
    m = pd.read_csv(ens / "metrics.csv")
    ms = pd.read_csv(solo / "metrics.csv")
    cols = ["policy_loss", "value_loss", "approx_kl"]
    np.testing.assert_allclose(m[m.seed == 2][cols].to_numpy(), ms[cols].to_numpy(), rtol=1e-4, atol=1e-6)


def test_seed_slices_of_a_mask_are_each_seeds_own_draw():
    streams = DropoutStreams([11, 22, 33])
    with dropout_streams(streams):
        ens = dropout_mask((3 * 4, 5, 7), 0.3)
    for k, s in enumerate((11, 22, 33)):
        with dropout_streams(DropoutStreams([s])):
            solo = dropout_mask((4, 5, 7), 0.3)
        assert torch.equal(ens[4 * k:4 * (k + 1)], solo)
    assert not torch.equal(ens[:4], ens[4:8])
    with pytest.raises(ValueError, match="leading seed axis of 3"):
        with dropout_streams(streams):
            dropout_mask((4, 5), 0.3)


def test_dropout_streams_are_their_own():
    seeds = {dropout_seed(s, i) for s in range(1, 9) for i in range(1, 50)}
    assert len(seeds) == 8 * 49
    assert not seeds & ({init_seed(s) for s in range(1, 9)} | {noise_seed(s) for s in range(1, 9)})
    with pytest.raises(ValueError, match="update"):
        dropout_seed(1, -1)


def test_units_checkpointed_windows_replay_the_dropout_streams(monkeypatch):
    """Recomputing a checkpointed chunk in backward must draw the masks the forward drew: the gradient
    equals that of the same chunks kept in memory."""
    from sensorppo.encoders import units

    arch = dataclasses.replace(EncoderConfig(), hidden_size=16, num_layers=1, num_heads=2, window=4,
                               prompt_tokens=2, dropout=0.3)
    plain = build_encoder("units", SeedInit([5, 6]), 4, arch).train()
    ckpt = build_encoder("units", SeedInit([5, 6]), 4, dataclasses.replace(arch, units_checkpoint_windows=2)).train()
    # The kept-in-memory path in chunks of 2 windows per seed too, so both draw the same masks in one order.
    monkeypatch.setattr(units, "CHUNK_TOKENS", 2 * 2 * plain.n_vars * (plain.prompts + plain.window + 1))
    x = torch.cat([torch.randn(6, 2, 3, 2), torch.ones(6, 2, 3, 2)], -1)
    starts = torch.zeros(6, 2, 3, dtype=torch.bool)
    grads = []
    for enc in (plain, ckpt):
        with dropout_streams(DropoutStreams([7, 8])):
            feat, _ = enc(x, enc.initial_state(3), starts)
            feat.square().sum().backward()
        grads.append([p.grad.clone() for p in enc.parameters() if p.grad is not None])
    assert len(grads[0]) == len(grads[1]) > 0
    for g0, g1 in zip(*grads, strict=True):
        torch.testing.assert_close(g0, g1, rtol=1e-5, atol=1e-6)
