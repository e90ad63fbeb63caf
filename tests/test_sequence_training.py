"""Sequence training: the PPO ratio is 1 on the first minibatch, and burn-in really moves the state."""

from __future__ import annotations

import dataclasses

import pandas as pd
import pytest
import torch

from sensorppo.config import TrainConfig
from sensorppo.encoders import EncoderConfig, known_encoders
from sensorppo.failure import get_preset
from sensorppo.ppo.buffer import segment_minibatches
from sensorppo.ppo.update import _warm_state, ppo_update
from sensorppo.train import Trainer, train

TINY = EncoderConfig(hidden_size=16, num_heads=2, window=4, memory_len=4, dropout=0.0, prompt_tokens=2,
                     num_layers=1)


def _cfg(tmp_path, encoder, **kw):
    base = dict(env="Hopper-v4", encoder=encoder, failure="paper", seed=1, num_seeds=2, total_steps=128,
                num_steps=128, num_minibatches=2, update_epochs=1, seq_len=16, burn_in=8, arch=TINY,
                run_dir=str(tmp_path / encoder), progress=False, tensorboard=False)
    base.update(kw)
    return TrainConfig(**base)


@pytest.mark.parametrize("encoder", known_encoders())
def test_ratio_is_one_on_first_minibatch(tmp_path, encoder):
    run = train(_cfg(tmp_path, encoder))
    m = pd.read_csv(run / "metrics.csv")
    assert (m.first_approx_kl.abs() < 1e-6).all(), m.first_approx_kl.tolist()
    assert (m.first_clipfrac == 0).all()


def test_dropout_makes_first_minibatch_ratio_differ(tmp_path):
    run = train(_cfg(tmp_path, "transformer", arch=dataclasses.replace(TINY, dropout=0.3)))
    m = pd.read_csv(run / "metrics.csv")
    assert (m.first_approx_kl.abs() > 1e-6).all()  # why --dropout 0 exists: rollouts run without dropout


@pytest.mark.parametrize("encoder", ["gru", "lstm", "gtrxl"])
def test_burn_in_changes_the_state_used(tmp_path, encoder):
    cfg = _cfg(tmp_path, encoder, update_epochs=2)
    trainer = Trainer(cfg, tmp_path, get_preset("paper"))
    trainer.rollout()
    ppo_update(trainer.agent, trainer.optimizer, trainer.buffer, cfg, trainer.mb_rngs, 1)  # weights move
    buf, agent = trainer.buffer, trainer.agent
    t0 = segment_minibatches(trainer.mb_rngs, cfg.num_steps, cfg.seq_len, 1)[0]  # [K, S]
    stored = buf.gather_state(t0)
    warmed = _warm_state(agent, buf, t0, cfg.burn_in)
    has_burn = t0 >= cfg.burn_in
    for key in [k for k in stored if not k.endswith("valid")]:  # validity flags do not depend on weights
        diff = (warmed[key] - stored[key]).abs().flatten(2).amax(-1)
        assert (diff[has_burn] > 1e-6).all(), key  # re-warmed with the new weights
        assert (diff[~has_burn] == 0).all(), key  # segments at the rollout start keep the stored state
    # and the warmed state is exactly the encoder run over the 8 preceding steps from their stored state
    b0 = (t0 - cfg.burn_in).clamp(min=0)
    tidx = b0.unsqueeze(0) + torch.arange(cfg.burn_in).view(-1, 1, 1)
    agent.eval()
    with torch.no_grad():
        _, _, manual = agent(buf.gather("obs", tidx), buf.gather_state(b0), buf.gather("starts", tidx))
    for key in stored:
        torch.testing.assert_close(warmed[key][has_burn], manual[key][has_burn])
