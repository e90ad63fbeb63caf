"""Invariants every registered encoder must satisfy (see sensorppo.encoders.base)."""

from __future__ import annotations

import pytest
import torch

from sensorppo.encoders import EncoderConfig, build_encoder, known_encoders
from sensorppo.nn.ensemble import SeedInit

D_IN = 6
T = 12
B = 3
SMALL = EncoderConfig(hidden_size=16, num_heads=2, window=5, memory_len=4, dropout=0.0, prompt_tokens=2)


def _make(name: str, seeds=(3, 4)):
    torch.manual_seed(0)
    enc = build_encoder(name, SeedInit(list(seeds)), D_IN, SMALL)
    enc.eval()
    return enc


def _inputs(k: int, gen_seed: int = 0):
    g = torch.Generator().manual_seed(gen_seed)
    x = torch.randn(T, k, B, D_IN, generator=g)
    starts = torch.zeros(T, k, B, dtype=torch.bool)
    starts[0] = True
    starts[5, 0, 1] = True
    starts[7, :, 0] = True
    starts[8, 1, 2] = True
    return x, starts


def _step_by_step(enc, x, starts, state):
    outs = []
    for t in range(x.shape[0]):
        y, state = enc(x[t : t + 1], state, starts[t : t + 1])
        outs.append(y)
    return torch.cat(outs), state


@pytest.fixture(params=known_encoders())
def name(request):
    return request.param


def test_step_equals_sequence(name):
    enc = _make(name)
    x, starts = _inputs(2)
    with torch.no_grad():
        whole, s_whole = enc(x, enc.initial_state(B), starts)
        steps, s_steps = _step_by_step(enc, x, starts, enc.initial_state(B))
    assert whole.shape == (T, 2, B, enc.out_dim)
    torch.testing.assert_close(whole, steps, atol=1e-5, rtol=1e-5)
    assert s_whole.keys() == s_steps.keys()
    for key in s_whole:
        torch.testing.assert_close(s_whole[key], s_steps[key], atol=1e-5, rtol=1e-5)


def test_split_sequence_carries_state(name):
    """Two halves with the carried state equal one whole pass (what rollout + training rely on)."""
    enc = _make(name)
    x, starts = _inputs(2)
    with torch.no_grad():
        whole, _ = enc(x, enc.initial_state(B), starts)
        first, mid = enc(x[:4], enc.initial_state(B), starts[:4])
        second, _ = enc(x[4:], mid, starts[4:])
    torch.testing.assert_close(torch.cat([first, second]), whole, atol=1e-5, rtol=1e-5)


def test_no_dependence_before_episode_start(name):
    enc = _make(name)
    x, starts = _inputs(2)
    x2 = x.clone()
    x2[:7] = torch.randn_like(x2[:7]) * 5  # change everything before the start at t=7 (stream k, b=0)
    with torch.no_grad():
        y1, _ = enc(x, enc.initial_state(B), starts)
        y2, _ = enc(x2, enc.initial_state(B), starts)
    torch.testing.assert_close(y1[7:, :, 0], y2[7:, :, 0], atol=1e-5, rtol=1e-5)
    # and the carried-in state is ignored at a start as well
    state = enc.initial_state(B)
    with torch.no_grad():
        _, warm = enc(torch.randn(4, 2, B, D_IN) * 3, state, torch.zeros(4, 2, B, dtype=torch.bool))
        y3, _ = enc(x, warm, starts)
        y4, _ = enc(x, enc.initial_state(B), starts)
    torch.testing.assert_close(y3, y4, atol=1e-5, rtol=1e-5)


def test_gradients_reach_every_parameter(name):
    enc = _make(name)
    enc.train()
    x, starts = _inputs(2)
    y, _ = enc(x, enc.initial_state(B), starts)
    y.pow(2).mean().backward()
    missing = [n for n, p in enc.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()
               or p.grad.abs().sum() == 0]
    assert not missing, f"no gradient for {missing}"


def test_no_nan_from_first_step(name):
    enc = _make(name)
    x, _ = _inputs(2)
    starts = torch.ones(T, 2, B, dtype=torch.bool)  # every step is a fresh episode: only the current step valid
    with torch.no_grad():
        y, _ = enc(x, enc.initial_state(B), starts)
        y1, _ = enc(x[:1], enc.initial_state(B), starts[:1])
    assert torch.isfinite(y).all() and torch.isfinite(y1).all()


def test_seed_in_ensemble_equals_solo(name):
    ens = _make(name, seeds=(3, 4, 5))
    solo = _make(name, seeds=(4,))
    x, starts = _inputs(3)
    with torch.no_grad():
        y_ens, _ = ens(x, ens.initial_state(B), starts)
        y_solo, _ = solo(x[:, 1:2], solo.initial_state(B), starts[:, 1:2])
    torch.testing.assert_close(y_ens[:, 1:2], y_solo, atol=1e-5, rtol=1e-5)


def test_state_tensors_are_float32_with_seed_and_batch_axes(name):
    enc = _make(name)
    state = enc.initial_state(B)
    for key, value in state.items():
        assert value.dtype == torch.float32, key
        assert value.shape[:2] == (2, B), key
