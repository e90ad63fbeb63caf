"""No tensor on a per-step path is created without an explicit device.

With torch's default device set to ``meta`` while the agent lives on the CPU, a factory call without
``device=`` makes a meta tensor, and mixing it with the CPU tensors fails at once. This catches, on every
CPU run, the bugs that would otherwise only show on a GPU (a CPU index into CUDA attention scores, a CPU mask
on CUDA activations). Construction (building the agent, loading a run) happens outside the meta block, as
it happens on the CPU before an agent is moved.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from sensorppo.analysis.evaluate import make_eval_pipeline, run_episodes
from sensorppo.checkpoint import load_run
from sensorppo.config import TrainConfig
from sensorppo.deploy.export import PolicyStep
from sensorppo.encoders import EncoderConfig, build_encoder, known_encoders
from sensorppo.nn.dropout import DropoutStreams, dropout_streams
from sensorppo.nn.ensemble import SeedInit
from sensorppo.policy import load
from sensorppo.ppo.update import ppo_update
from sensorppo.train import Trainer, check_config, train

ARCH = dataclasses.replace(EncoderConfig(), hidden_size=8, num_layers=2, num_heads=2, ff_size=16, window=4,
                           prompt_tokens=2, memory_len=4, dropout=0.1)


def _meta():
    return torch.device("meta")


@pytest.mark.parametrize("name", known_encoders())
def test_encoder_forward_backward_and_steps_make_no_tensor_without_a_device(name):
    enc = build_encoder(name, SeedInit([1, 2]), 4, ARCH)
    x = torch.cat([torch.randn(5, 2, 3, 2), torch.ones(5, 2, 3, 2)], -1)
    starts = torch.zeros(5, 2, 3, dtype=torch.bool)
    starts[2, :, 1] = True
    state0 = enc.initial_state(3)
    with _meta():
        enc.train()
        with dropout_streams(DropoutStreams([1, 2])):
            feat, _ = enc(x, state0, starts)
            feat.sum().backward()
        enc.eval()
        with torch.no_grad():
            state = state0
            for t in range(5):
                out, state = enc(x[t:t + 1], state, starts[t:t + 1])
    assert out.device.type == "cpu" and all(v.device.type == "cpu" for v in state.values())


def _cfg(tmp_path, encoder: str, name: str) -> TrainConfig:
    return TrainConfig(env="Hopper-v4", encoder=encoder, failure="paper", seed=1, num_seeds=2, total_steps=32,
                       num_steps=32, num_minibatches=2, update_epochs=1, arch=ARCH, run_dir=str(tmp_path / name),
                       progress=False, tensorboard=False)


@pytest.mark.parametrize("name", known_encoders())
def test_rollout_update_and_evaluation_make_no_tensor_without_a_device(tmp_path, name):
    cfg = _cfg(tmp_path, name, "run")
    params, _ = check_config(cfg)
    (tmp_path / "run").mkdir()
    trainer = Trainer(cfg, tmp_path / "run", params)
    trainer.failed_seeds[2] = "frozen for the test"  # the frozen-seed branches run too
    with _meta():
        trainer.rollout()
        stats = ppo_update(trainer.agent, trainer.optimizer, trainer.buffer, cfg, trainer.mb_rngs, 1, trainer.active)
    assert np.isfinite(stats.policy_loss[0])
    run = load_run(train(_cfg(tmp_path, name, "done")))
    pipe = make_eval_pipeline(run, "paper", 1_000_000)
    with _meta():
        results = run_episodes(run, pipe, episodes=1, max_steps=40)
    assert len(results) == 2


@pytest.mark.parametrize("name", known_encoders())
def test_an_export_step_makes_no_tensor_without_a_device(tmp_path, name):
    step = PolicyStep(load(train(_cfg(tmp_path, name, "done")), seed=1), with_value=True)
    inputs = step.example_inputs(2)
    with _meta(), torch.no_grad():
        outs = step(*inputs)
    assert all(o.device.type == "cpu" for o in outs)


@pytest.mark.parametrize("name", known_encoders())
def test_encoder_forward_and_backward_never_wait_for_the_device(name):
    """Everything on ``meta``: reading a value on the host (``.tolist()``, ``bool(t)``, ``.item()``) raises
    there, as it would stall a GPU on every forward."""
    enc = build_encoder(name, SeedInit([1, 2]), 4, dataclasses.replace(ARCH, dropout=0.0)).to_empty(device="meta")
    x = torch.empty(5, 2, 3, 4, device="meta")
    starts = torch.zeros(5, 2, 3, dtype=torch.bool, device="meta")
    with torch.device("meta"):
        state = enc.initial_state(3)
    feat, new_state = enc(x, state, starts)
    feat.sum().backward()
    with torch.no_grad():
        out, _ = enc(x[:1], new_state, starts[:1])
    assert out.device.type == "meta"
