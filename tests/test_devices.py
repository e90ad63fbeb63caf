"""Devices and precision: resolution rules, checkpoints without a device, bf16 autocast, CUDA equivalence.

The ``gpu`` tests run only where CUDA is present (``scripts/gpu-check.sh``); on CUDA the ensemble and
step-by-step properties hold within float tolerance (1e-4), not bitwise: CUDA kernels sum in other orders.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest
import torch

from sensorppo.analysis.evaluate import evaluate_run
from sensorppo.checkpoint import load_checkpoint, load_run
from sensorppo.config import TrainConfig
from sensorppo.devices import ROLLOUT_ON_DEVICE, resolve_device, resolve_rollout_device, to_cpu
from sensorppo.encoders import EncoderConfig, build_encoder, known_encoders
from sensorppo.nn.ensemble import SeedInit
from sensorppo.ppo.buffer import RolloutBuffer
from sensorppo.train import train

TINY = EncoderConfig(hidden_size=16, num_heads=2, window=4, memory_len=4, dropout=0.0, prompt_tokens=2,
                     num_layers=1)


def _cfg(tmp_path, name, **kw):
    base = dict(env="Hopper-v4", encoder="mlp", failure="paper", seed=1, num_seeds=2, total_steps=512,
                num_steps=256, num_minibatches=4, update_epochs=2, checkpoint_every=1,
                run_dir=str(tmp_path / name), progress=False, tensorboard=False)
    base.update(kw)
    return TrainConfig(**base)


# ---------------------------------------------------------------- everywhere


def test_device_names_are_validated():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match="device must be cpu, cuda, cuda:N or auto"):
        TrainConfig(device="gpu")
    with pytest.raises(ValueError, match="rollout_device must be"):
        TrainConfig(rollout_device="gpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            resolve_device("cuda:0")


def test_rollout_device_choice():
    cpu, gpu = torch.device("cpu"), torch.device("cuda", 0)
    assert resolve_rollout_device("auto", "transformer", cpu) == cpu  # nothing to move without a GPU
    for name in known_encoders():
        expected = gpu if name in ROLLOUT_ON_DEVICE else cpu
        assert resolve_rollout_device("auto", name, gpu) == expected, name
    assert resolve_rollout_device("cpu", "transformer", gpu) == cpu
    assert resolve_rollout_device("device", "mlp", gpu) == gpu
    # bf16: one autocast op list for rollout and update, so auto keeps every encoder on the update's device
    for name in ("mlp", "gru", "lstm", "lru", "mamba", "linoss", "transformer"):
        assert resolve_rollout_device("auto", name, gpu, "bf16") == gpu, name
    assert resolve_rollout_device("auto", "transformer", cpu, "bf16") == cpu
    with pytest.raises(ValueError, match="rollout_device"):
        resolve_rollout_device("fast", "mlp", gpu)


def test_device_is_not_part_of_the_experiment(tmp_path):
    a, b = _cfg(tmp_path, "a"), _cfg(tmp_path, "a", device="auto", rollout_device="cpu")
    assert a.comparable() == b.comparable()  # a run may resume on another machine
    assert a.comparable() != _cfg(tmp_path, "a", precision="bf16").comparable()  # precision changes results


def test_checkpoints_hold_only_cpu_tensors(tmp_path):
    nested = to_cpu({"a": [torch.ones(2)], "b": (torch.zeros(1), 3), "c": np.ones(2)})
    assert nested["a"][0].device.type == "cpu" and nested["b"][1] == 3 and isinstance(nested["c"], np.ndarray)
    run = train(_cfg(tmp_path, "ckpt", encoder="gru", arch=TINY))
    data = load_checkpoint(run / "model.pt")

    def tensors(x):
        if isinstance(x, torch.Tensor):
            yield x
        elif isinstance(x, dict):
            for v in x.values():
                yield from tensors(v)
        elif isinstance(x, list | tuple):
            for v in x:
                yield from tensors(v)

    found = list(tensors(data))
    assert found and all(t.device.type == "cpu" for t in found)


def test_buffer_moves_to_a_device_as_a_copy():
    buf = RolloutBuffer(8, 2, 3, 1, {"h": torch.zeros(2, 1, 4)})
    buf.rewards[3] = 1.0
    moved = buf.to("cpu")
    assert moved is not buf and torch.equal(moved.rewards, buf.rewards) and moved.states["h"].shape == (8, 2, 4)


@pytest.mark.parametrize("encoder", ["mlp", "gru", "transformer"])
def test_bf16_keeps_the_first_minibatch_ratio_near_one(tmp_path, encoder):
    """Autocast runs the encoder in bf16 in the rollout and the update alike; losses stay fp32."""
    run = train(_cfg(tmp_path, f"bf16-{encoder}", encoder=encoder, precision="bf16", update_epochs=1,
                     arch=dataclasses.replace(TINY, hidden_size=32)))
    m = pd.read_csv(run / "metrics.csv")
    assert np.isfinite(m.policy_loss).all()
    # Same arithmetic on [1, K, 1] steps and on [L, K, S] segments; bf16 rounding may differ slightly.
    assert (m.first_approx_kl.abs() < 1e-3).all(), m.first_approx_kl.tolist()
    params = load_checkpoint(run / "model.pt")["agent"]
    assert all(v.dtype == torch.float32 for v in params.values())  # weights and optimizer state stay fp32


@pytest.mark.parametrize("encoder", ["mlp", "gru", "transformer", "gtrxl", "units"])
def test_bf16_forward_and_backward_see_weights_changed_in_place(encoder):
    """Inside one long region (the update holds autocast off around all its optimizer steps), a bf16
    forward after an in-place weight change computes with the new weights, and so does its backward:
    autocast's cache of bf16 weight copies would otherwise keep the first minibatch's weights."""
    from sensorppo.agent import Agent

    torch.manual_seed(0)
    agent = Agent([1, 2], in_dim=6, act_dim=2, encoder=encoder, arch=TINY, precision="bf16")
    x = torch.randn(4, 2, 3, 6)
    starts = torch.zeros(4, 2, 3, dtype=torch.bool)
    starts[0] = True

    def forward_and_grads():
        agent.zero_grad(set_to_none=True)
        mean, value, _ = agent(x, agent.initial_state(3), starts)
        (mean.square().sum() + value.sum()).backward()
        return mean.detach(), {n: p.grad.clone() for n, p in agent.named_parameters() if p.grad is not None}

    with torch.autocast("cpu", enabled=False):  # as Trainer.update holds it
        before, _ = forward_and_grads()
        with torch.no_grad():  # an optimizer step
            for p in agent.actor_encoder.parameters():
                p.add_(0.05 * torch.randn_like(p))
        inside, inside_grads = forward_and_grads()
    fresh, fresh_grads = forward_and_grads()  # a new region: nothing cached from before the step
    assert not torch.equal(before, fresh)
    assert torch.equal(inside, fresh)
    assert inside_grads.keys() == fresh_grads.keys()
    for name, grad in inside_grads.items():
        assert torch.equal(grad, fresh_grads[name]), name


def test_bf16_update_computes_every_minibatch_at_its_current_weights(tmp_path, monkeypatch):
    """Every minibatch loss of a bf16 update equals the loss recomputed afresh at the same weights."""
    import sensorppo.ppo.update as update_mod
    from sensorppo.train import Trainer, check_config

    losses = []
    original = update_mod.minibatch_loss

    def spy(agent, buf, cfg, idx):
        terms = original(agent, buf, cfg, idx)
        torch.clear_autocast_cache()  # what a fresh region would see
        with torch.no_grad():
            again = original(agent, buf, cfg, idx)
        losses.append((terms.loss.detach().clone(), again.loss.clone()))
        return terms

    cfg = _cfg(tmp_path, "bf16-fresh", encoder="transformer", precision="bf16", num_seeds=1, update_epochs=2,
               arch=TINY)
    params, _ = check_config(cfg)
    (tmp_path / "bf16-fresh").mkdir()
    trainer = Trainer(cfg, tmp_path / "bf16-fresh", params)
    trainer.rollout()
    monkeypatch.setattr(update_mod, "minibatch_loss", spy)
    trainer.update()
    trainer.pipeline.close()
    assert len(losses) == 8
    for i, (seen, fresh) in enumerate(losses):
        assert torch.equal(seen, fresh), (i, seen, fresh)


# ---------------------------------------------------------------- CUDA only


def _cuda_cfg(tmp_path, name, **kw):
    return _cfg(tmp_path, name, device="cuda", **kw)


@pytest.mark.gpu
@pytest.mark.parametrize("name", known_encoders())
def test_step_equals_sequence_on_cuda(name):
    enc = build_encoder(name, SeedInit([3, 4]), 6, dataclasses.replace(TINY, window=5)).cuda().eval()
    g = torch.Generator().manual_seed(0)
    x = torch.randn(12, 2, 3, 6, generator=g).cuda()
    starts = torch.zeros(12, 2, 3, dtype=torch.bool)
    starts[0], starts[5, 0, 1], starts[7, :, 0] = True, True, True
    starts = starts.cuda()

    def state0():
        return {k: v.cuda() for k, v in enc.initial_state(3).items()}

    with torch.no_grad():
        whole, _ = enc(x, state0(), starts)
        state, outs = state0(), []
        for t in range(12):
            y, state = enc(x[t:t + 1], state, starts[t:t + 1])
            outs.append(y)
    torch.testing.assert_close(whole, torch.cat(outs), atol=1e-4, rtol=1e-4)


@pytest.mark.gpu
@pytest.mark.parametrize("encoder", ["mlp", "gru", "transformer"])
def test_seed_in_ensemble_trains_like_solo_on_cuda(tmp_path, encoder):
    ens = train(_cuda_cfg(tmp_path, "ens", encoder=encoder, arch=TINY, num_seeds=3))
    solo = train(_cuda_cfg(tmp_path, "solo", encoder=encoder, arch=TINY, seed=2, num_seeds=1))
    a, b = load_checkpoint(ens / "model.pt")["agent"], load_checkpoint(solo / "model.pt")["agent"]
    for key in b:
        torch.testing.assert_close(a[key][1:2], b[key], atol=1e-4, rtol=1e-4)


@pytest.mark.gpu
def test_trained_on_cuda_resumes_and_evaluates_on_cpu_and_back(tmp_path):
    cfg = _cuda_cfg(tmp_path, "moving", encoder="gru", arch=TINY, total_steps=768)
    train(cfg, max_iterations=1)
    train(dataclasses.replace(cfg, device="cpu", resume=True), max_iterations=1)  # GPU checkpoint, CPU resume
    run = train(dataclasses.replace(cfg, resume=True))  # and back to the GPU
    assert json.loads((run / "status.json").read_text())["state"] == "done"
    on_cpu = evaluate_run(run, ["paper"], episodes=2, device="cpu")
    on_gpu = evaluate_run(run, ["paper"], episodes=2, device="cuda")
    np.testing.assert_allclose(on_cpu["return"], on_gpu["return"], rtol=1e-3)
    assert load_run(run, device="cuda").agent.device.type == "cuda"


@pytest.mark.gpu
def test_bf16_on_cuda_keeps_the_first_minibatch_ratio_near_one(tmp_path):
    run = train(_cuda_cfg(tmp_path, "bf16", encoder="transformer", arch=TINY, precision="bf16",
                          rollout_device="device", update_epochs=1))
    assert (pd.read_csv(run / "metrics.csv").first_approx_kl.abs() < 1e-3).all()


def test_lstm_and_lru_recurrences_run_in_fp32_under_bf16_autocast(monkeypatch):
    """The recurrences see fp32 inputs with autocast off (CUDA's view_as_complex rejects bf16 outright)."""
    import dataclasses

    from sensorppo.encoders import EncoderConfig, build_encoder, lstm
    from sensorppo.nn.ensemble import SeedInit

    seen: list[tuple[str, torch.dtype, bool]] = []
    view_as_complex, scan = torch.view_as_complex, lstm.lstm_scan_forward

    def strict_view_as_complex(t):
        if t.dtype not in (torch.float32, torch.float64):
            raise RuntimeError(f"view_as_complex got {t.dtype}")
        seen.append(("lru", t.dtype, torch.is_autocast_enabled("cpu")))
        return view_as_complex(t)

    def watched_scan(gi, h0, c0, *args, **kwargs):
        seen.append(("lstm", gi.dtype, torch.is_autocast_enabled("cpu")))
        return scan(gi, h0, c0, *args, **kwargs)

    monkeypatch.setattr(torch, "view_as_complex", strict_view_as_complex)
    monkeypatch.setattr(lstm, "lstm_scan_forward", watched_scan)
    arch = dataclasses.replace(EncoderConfig(), hidden_size=8, num_layers=2)
    x = torch.randn(5, 2, 3, 4)
    starts = torch.zeros(5, 2, 3, dtype=torch.bool)
    for name in ("lstm", "lru"):
        enc = build_encoder(name, SeedInit([1, 2]), 4, arch)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            feat, _ = enc(x, enc.initial_state(3), starts)
        feat.float().sum().backward()
    assert {s[0] for s in seen} == {"lstm", "lru"}
    assert all(dtype == torch.float32 for _, dtype, _ in seen), seen
    assert not any(autocast for name, _, autocast in seen if name == "lstm"), seen
