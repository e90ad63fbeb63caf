"""GTrXL-specific tests: a plain single-seed reference, memory semantics, gating, masking, detachment."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F

from sensorppo.encoders import EncoderConfig, build_encoder
from sensorppo.encoders.gtrxl import GRUGate, relative_sinusoid
from sensorppo.nn.ensemble import SeedInit

D_IN, H, M, LAYERS = 5, 8, 4, 2
CFG = EncoderConfig(hidden_size=H, num_heads=2, num_layers=LAYERS, memory_len=M, dropout=0.0)


def _make(cfg: EncoderConfig = CFG, seeds=(1, 2)):
    enc = build_encoder("gtrxl", SeedInit(list(seeds)), D_IN, cfg)
    return enc.eval()


def _randomize_biases(enc, gen_seed: int = 0) -> None:
    """Give u, v and b_g non-trivial values so the reference comparison exercises them."""
    g = torch.Generator().manual_seed(gen_seed)
    with torch.no_grad():
        for name, p in enc.named_parameters():
            if name.endswith((".u", ".v")) or name.endswith("gate1.bias") or name.endswith("gate2.bias"):
                p.copy_(torch.randn(p.shape, generator=g))


def _mems(state, k: int, b: int):
    return state["mem"].view(k, b, LAYERS, M, H)


# ---- a plain, one-seed, one-stream, one-step-at-a-time reference ----


def _ref_gate(gate, k, x, y):
    wr, wz, wg = gate.w_y.weight[k].chunk(3, dim=-1)
    ur, uz = gate.u_x.weight[k].chunk(2, dim=-1)
    r = torch.sigmoid(y @ wr + x @ ur)
    z = torch.sigmoid(y @ wz + x @ uz - gate.bias[k])
    hh = torch.tanh(y @ wg + (r * x) @ gate.u_g.weight[k])
    return (1 - z) * x + z * hh


def _ref_layer(layer, k, memory: list[torch.Tensor], e: torch.Tensor) -> torch.Tensor:
    """``memory``: previous inputs of this layer in the current episode, oldest first (at most M)."""
    att = layer.attn
    heads, dh = att.heads, att.head_dim
    rows = torch.stack(memory + [e])  # keys: memory then the current token
    z = F.layer_norm(rows, (H,), layer.norm1.weight[k], layer.norm1.bias[k])
    wq, wk, wv = att.qkv.weight[k].chunk(3, dim=-1)
    q, keys, vals = z[-1] @ wq, z @ wk, z @ wv
    n = rows.shape[0]
    # Distance of each key back from the query: n-1 for the oldest slot, 0 for the token itself.
    angles = torch.tensor([float(n - 1 - j) for j in range(n)]).unsqueeze(1)
    freqs = torch.tensor([10000.0 ** (-2 * i / H) for i in range(H // 2)])
    r = torch.cat([torch.sin(angles * freqs), torch.cos(angles * freqs)], dim=1) @ att.pos.weight[k]
    outs = []
    for hd in range(heads):
        sl = slice(hd * dh, (hd + 1) * dh)
        score = (keys[:, sl] @ (q[sl] + att.u[k, hd]) + r[:, sl] @ (q[sl] + att.v[k, hd])) / math.sqrt(dh)
        outs.append(torch.softmax(score, dim=0) @ vals[:, sl])
    y_bar = torch.cat(outs) @ att.out.weight[k] + att.out.bias[k]
    y = _ref_gate(layer.gate1, k, e, F.relu(y_bar))
    ln2 = F.layer_norm(y, (H,), layer.norm2.weight[k], layer.norm2.bias[k])
    hidden = F.relu(ln2 @ layer.ff1.weight[k] + layer.ff1.bias[k])
    e_bar = hidden @ layer.ff2.weight[k] + layer.ff2.bias[k]
    return _ref_gate(layer.gate2, k, y, F.relu(e_bar))


def _reference(enc, k: int, x: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
    """Seed ``k`` on ``x`` [T, B, D] with ``starts`` [T, B], starting from an empty memory."""
    t_len, b_len, _ = x.shape
    out = torch.zeros(t_len, b_len, H)
    for b in range(b_len):
        memories: list[list[torch.Tensor]] = [[] for _ in enc.layers]
        for t in range(t_len):
            if starts[t, b]:
                memories = [[] for _ in enc.layers]
            e = F.relu(x[t, b] @ enc.embed.weight[k] + enc.embed.bias[k])
            for mem, layer in zip(memories, enc.layers, strict=True):
                new_e = _ref_layer(layer, k, mem[-M:], e)
                mem.append(e)
                e = new_e
            out[t, b] = e
    return out


def _randn(t_len: int, seed: int = 0) -> torch.Tensor:
    return torch.randn(t_len, 2, 3, D_IN, generator=torch.Generator().manual_seed(seed))


def _inputs(t_len=14, k=2, b=3, seed=0):
    x = torch.randn(t_len, k, b, D_IN, generator=torch.Generator().manual_seed(seed))
    starts = torch.zeros(t_len, k, b, dtype=torch.bool)
    starts[0] = True
    starts[6, 0, 1] = True
    starts[9, 1, :] = True
    starts[10, 1, 2] = True
    return x, starts


@pytest.mark.parametrize("gate_bias", [0.0, 2.0])
def test_sequence_pass_matches_plain_reference(gate_bias):
    enc = _make(replace(CFG, gate_bias=gate_bias))
    _randomize_biases(enc)
    x, starts = _inputs()
    with torch.no_grad():
        y, _ = enc(x, enc.initial_state(3), starts)
        for k in range(2):
            ref = _reference(enc, k, x[:, k], starts[:, k])
            torch.testing.assert_close(y[:, k], ref, atol=1e-5, rtol=1e-5)


def test_relative_sinusoid_table():
    table = relative_sinusoid(3, 6)
    assert table.shape == (4, 6)
    torch.testing.assert_close(table[0], torch.tensor([0.0, 0, 0, 1, 1, 1]))
    torch.testing.assert_close(table[2, 1], torch.tensor(math.sin(2 * 10000 ** (-2 / 6))))
    assert relative_sinusoid(2, 5).shape == (3, 5)


# ---- memory semantics ----


def _layer_inputs(enc, x, starts, state):
    """Run ``enc`` once and capture each layer's input tokens E [K, B, T, H] via forward pre-hooks."""
    seen: list[torch.Tensor] = []

    def hook(module, args):
        full, n_query = args[0], args[1]
        seen.append(full[:, :, full.shape[2] - n_query :].clone())

    handles = [layer.register_forward_pre_hook(hook) for layer in enc.layers]
    try:
        with torch.no_grad():
            _, new_state = enc(x, state, starts)
    finally:
        for h in handles:
            h.remove()
    return seen, new_state


def test_state_holds_exactly_the_last_m_layer_inputs():
    enc = _make()
    t_len = M + 3
    x = _randn(t_len)
    starts = torch.zeros(t_len, 2, 3, dtype=torch.bool)
    starts[0] = True
    inputs, state = _layer_inputs(enc, x, starts, enc.initial_state(3))
    mem = _mems(state, 2, 3)
    for layer in range(LAYERS):
        torch.testing.assert_close(mem[:, :, layer], inputs[layer][:, :, -M:], atol=0, rtol=0)
    assert torch.equal(state["valid"], torch.ones(2, 3, M))
    # Stepping gives the same memory, one slot appended per step.
    stepped = enc.initial_state(3)
    with torch.no_grad():
        for t in range(t_len):
            _, stepped = enc(x[t : t + 1], stepped, starts[t : t + 1])
    torch.testing.assert_close(stepped["mem"], state["mem"], atol=1e-6, rtol=1e-6)


def test_memory_after_a_start_inside_the_segment():
    enc = _make()
    t_len = 9
    x = _randn(t_len)
    starts = torch.zeros(t_len, 2, 3, dtype=torch.bool)
    starts[0] = True
    starts[7, 0, 1] = True  # stream (0, 1): only steps 7, 8 belong to the current episode
    inputs, state = _layer_inputs(enc, x, starts, enc.initial_state(3))
    assert state["valid"][0, 1].tolist() == [0.0, 0.0, 1.0, 1.0]
    assert state["valid"][1, 1].tolist() == [1.0] * M
    mem = _mems(state, 2, 3)
    for layer in range(LAYERS):
        assert torch.all(mem[0, 1, layer, :2] == 0), "invalid slots are stored as zeros"
        torch.testing.assert_close(mem[0, 1, layer, 2:], inputs[layer][0, 1, -2:], atol=0, rtol=0)


def test_short_history_leaves_old_slots_invalid():
    enc = _make()
    x = _randn(2)
    starts = torch.zeros(2, 2, 3, dtype=torch.bool)
    starts[0] = True
    with torch.no_grad():
        _, state = enc(x, enc.initial_state(3), starts)
    assert torch.equal(state["valid"], torch.tensor([0.0, 0.0, 1.0, 1.0]).expand(2, 3, M))


# ---- gating ----


def test_gate_with_large_bias_is_close_to_identity():
    gate = GRUGate(SeedInit([0, 1]), H, gate_bias=30.0)
    g = torch.Generator().manual_seed(1)
    x, y = torch.randn(2, 7, H, generator=g), torch.randn(2, 7, H, generator=g) * 3
    with torch.no_grad():
        torch.testing.assert_close(gate(x, y), x, atol=1e-6, rtol=0)
        loose = GRUGate(SeedInit([0, 1]), H, gate_bias=0.0)
        assert (loose(x, y) - x).abs().max() > 0.1  # without the bias the gate does move x


def test_large_gate_bias_makes_the_encoder_pass_the_embedding_through():
    x, starts = _inputs()
    outs = {}
    for bias in (20.0, 0.0):
        enc = _make(replace(CFG, gate_bias=bias))
        with torch.no_grad():
            y, _ = enc(x, enc.initial_state(3), starts)
            emb = F.relu(enc.embed(x.transpose(0, 1))).transpose(0, 1)
        outs[bias] = (y - emb).abs().max()
    assert outs[20.0] < 1e-5
    assert outs[0.0] > 0.1


# ---- episode starts ----


def _warm_state(enc, b=3, seed=5):
    g = torch.Generator().manual_seed(seed)
    state = enc.initial_state(b)
    return {"mem": torch.randn(state["mem"].shape, generator=g), "valid": torch.ones_like(state["valid"])}


def test_nothing_before_a_start_influences_later_outputs():
    enc = _make()
    x = _randn(10)
    starts = torch.zeros(10, 2, 3, dtype=torch.bool)
    starts[5, 0, 1] = True  # carried-in episode continues, then a new one starts at t=5
    state = _warm_state(enc)
    x2, state2 = x.clone(), {key: v.clone() for key, v in state.items()}
    x2[:5, 0, 1] += 3 * torch.randn(5, D_IN)
    state2["mem"][0, 1] = torch.randn_like(state2["mem"][0, 1]) * 4
    with torch.no_grad():
        y1, s1 = enc(x, state, starts)
        y2, s2 = enc(x2, state2, starts)
    torch.testing.assert_close(y1[5:, 0, 1], y2[5:, 0, 1], atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(s1["mem"], s2["mem"], atol=1e-6, rtol=1e-6)
    assert (y1[:5, 0, 1] - y2[:5, 0, 1]).abs().max() > 1e-3  # the carried memory did matter before
    torch.testing.assert_close(y1[:, 1], y2[:, 1], atol=0, rtol=0)  # other streams untouched


def test_invalid_memory_slots_are_ignored():
    enc = _make()
    x = _randn(3)
    starts = torch.zeros(3, 2, 3, dtype=torch.bool)
    state = _warm_state(enc)
    state["valid"][:, :, :2] = 0.0
    other = {"mem": state["mem"].clone(), "valid": state["valid"].clone()}
    other["mem"].view(2, 3, LAYERS, M, H)[:, :, :, :2] += 5.0
    with torch.no_grad():
        y1, _ = enc(x, state, starts)
        y2, _ = enc(x, other, starts)
    torch.testing.assert_close(y1, y2, atol=1e-6, rtol=1e-6)


# ---- gradients ----


def test_memory_is_detached_and_segment_tokens_keep_gradient():
    enc = _make().train()
    x = _randn(6)
    x.requires_grad_(True)
    starts = torch.zeros(6, 2, 3, dtype=torch.bool)
    starts[3, 0, 0] = True
    state = {key: v.clone().requires_grad_(True) for key, v in _warm_state(enc).items()}
    y, new_state = enc(x, state, starts)
    assert not any(v.requires_grad for v in new_state.values())
    y[-1].sum().backward()
    assert state["mem"].grad is None and state["valid"].grad is None
    grad = x.grad.abs().sum(-1)  # [T, K, B]
    assert grad[2, 1, 0] > 0 and grad[4, 0, 0] > 0  # earlier tokens of the same episode as keys
    assert grad[2, 0, 0] == 0  # before the start at t=3


def test_dropout_only_in_train_mode():
    enc = _make(replace(CFG, dropout=0.5))
    x, starts = _inputs()
    with torch.no_grad():
        e1, _ = enc(x, enc.initial_state(3), starts)
        e2, _ = enc(x, enc.initial_state(3), starts)
        enc.train()
        t1, _ = enc(x, enc.initial_state(3), starts)
        t2, _ = enc(x, enc.initial_state(3), starts)
    torch.testing.assert_close(e1, e2, atol=0, rtol=0)
    assert (t1 - t2).abs().max() > 1e-3


# ---- init and validation ----


def test_init():
    enc = _make(replace(CFG, gate_bias=1.5))
    w = enc.embed.weight.detach()  # [K, in, out], in < out: rows orthogonal with norm sqrt 2
    for k in range(2):
        torch.testing.assert_close(w[k] @ w[k].T, 2 * torch.eye(D_IN), atol=1e-5, rtol=0)
    assert torch.all(enc.embed.bias == 0)
    for layer in enc.layers:
        assert torch.all(layer.gate1.bias == 1.5) and torch.all(layer.gate2.bias == 1.5)
        assert torch.all(layer.attn.u == 0) and torch.all(layer.attn.v == 0)
        assert layer.ff1.out_features == 4 * H
    assert enc.out_dim == H and enc.needs_burn_in and not enc.stateless
    assert _make(replace(CFG, num_layers=None)).initial_state(1)["mem"].shape == (2, 1, 2 * M * H)


@pytest.mark.parametrize(
    "change, text",
    [
        ({"num_heads": 3}, "multiple of num_heads"),
        ({"memory_len": 0}, "memory_len"),
        ({"num_layers": 0}, "num_layers"),
        ({"dropout": 1.0}, "dropout"),
        ({"ff_size": 0}, "ff_size"),
    ],
)
def test_bad_config_is_rejected(change, text):
    with pytest.raises(ValueError, match=text):
        _make(replace(CFG, **change))


def test_bad_inputs_are_rejected():
    enc = _make()
    x = _randn(2)
    starts = torch.zeros(2, 2, 3, dtype=torch.bool)
    state = enc.initial_state(3)
    with pytest.raises(ValueError, match="x must be"):
        enc(x[..., :-1], state, starts)
    with pytest.raises(ValueError, match="episode_start"):
        enc(x, state, starts.float())
    with pytest.raises(ValueError, match="state\\['valid'\\]"):
        enc(x, {"mem": state["mem"], "valid": state["valid"][..., :-1]}, starts)
    with pytest.raises(ValueError, match="keys"):
        enc(x, {"mem": state["mem"]}, starts)
