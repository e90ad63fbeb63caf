"""GRU, LSTM and LRU encoders: init statistics, known answers, resets, hand-written backwards, errors."""

from __future__ import annotations

import math

import pytest
import torch
from torch.nn import functional as F

from sensorppo.encoders import EncoderConfig, build_encoder
from sensorppo.encoders._recurrent import reset_plan
from sensorppo.encoders.gru import GRUScan
from sensorppo.encoders.lru import linear_scan_forward
from sensorppo.encoders.lstm import LSTMScan
from sensorppo.nn.ensemble import SeedInit

RECURRENT = ["gru", "lstm", "lru"]
D_IN = 5
SMALL = EncoderConfig(hidden_size=16, num_layers=2)
TOL = {"atol": 1e-5, "rtol": 1e-5}


def _make(name: str, cfg: EncoderConfig = SMALL, seeds=(0, 1), in_dim: int = D_IN):
    return build_encoder(name, SeedInit(list(seeds)), in_dim, cfg).eval()


def _starts(t: int, k: int, b: int, at: dict[int, tuple]) -> torch.Tensor:
    s = torch.zeros(t, k, b, dtype=torch.bool)
    for step, index in at.items():
        s[(step, *index)] = True
    return s


def _plan(starts: torch.Tensor, dtype=torch.float32):
    keep, resets = reset_plan(starts)
    return keep.to(dtype), resets


def _is_orthogonal(q: torch.Tensor) -> bool:
    return torch.allclose(q.T @ q, torch.eye(q.shape[1]), atol=1e-5)


# ---- init ----


def test_gru_weights_orthogonal_per_gate_and_seed():
    enc = _make("gru", EncoderConfig(hidden_size=16, num_layers=2), seeds=(0, 1, 2))
    hid = 16
    for cell in enc.cells:
        for k in range(3):
            for g in range(3):
                block = slice(g * hid, (g + 1) * hid)
                assert _is_orthogonal(cell.weight_hh[k, :, block].detach())
                w_in = cell.weight_ih[k, :, block].detach()  # [in, H]: orthonormal rows or columns
                assert _is_orthogonal(w_in if w_in.shape[0] >= hid else w_in.T)
        assert not torch.allclose(cell.weight_hh[0], cell.weight_hh[1])  # seeds draw different weights
        assert torch.all(cell.bias_ih == 0) and torch.all(cell.bias_hh == 0)


def test_lstm_forget_bias_and_orthogonal_recurrence():
    enc = _make("lstm")
    hid = 16
    for cell in enc.cells:
        total = (cell.bias_ih + cell.bias_hh).detach()
        assert torch.all(total[:, hid : 2 * hid] == 1.0)
        assert torch.all(total[:, :hid] == 0) and torch.all(total[:, 2 * hid :] == 0)
        for g in range(4):
            assert _is_orthogonal(cell.weight_hh[1, :, g * hid : (g + 1) * hid].detach())


def test_lru_ring_init_statistics():
    cfg = EncoderConfig(hidden_size=128, num_layers=1)
    lru = _make("lru", cfg, seeds=(7,)).blocks[0].lru
    lam = lru.diag_lambda().detach()
    mod, phase = lam.abs(), torch.exp(lru.theta_log.detach())
    assert mod.min() >= cfg.lru_r_min - 1e-6 and mod.max() <= cfg.lru_r_max + 1e-6
    assert phase.min() >= 0.0 and phase.max() <= cfg.lru_max_phase + 1e-5
    # |lambda|^2 ~ U[r_min^2, r_max^2], phase ~ U[0, max_phase] (128 draws: loose bounds on the mean)
    mid = (cfg.lru_r_min**2 + cfg.lru_r_max**2) / 2
    assert abs(mod.pow(2).mean() - mid) < 0.02
    assert abs(phase.mean() - cfg.lru_max_phase / 2) < 0.8
    torch.testing.assert_close(lru.gamma_log.detach(), torch.log(torch.sqrt(1 - mod**2)), atol=1e-5, rtol=1e-4)
    assert abs(lru.B.std() - 1 / math.sqrt(2 * 128)) < 0.05 / math.sqrt(2 * 128)
    assert abs(lru.C.std() - 1 / math.sqrt(128)) < 0.05 / math.sqrt(128)
    assert abs(lru.D.std() - 1.0) < 0.3


def test_lru_state_size_and_default_layers():
    enc = _make("lru", EncoderConfig(hidden_size=16, state_size=6))
    assert len(enc.blocks) == 4 and enc.out_dim == 16
    assert enc.initial_state(3)["h"].shape == (2, 3, 4, 12)
    y, state = enc(torch.randn(3, 2, 3, D_IN), enc.initial_state(3), _starts(3, 2, 3, {0: ()}))
    assert y.shape == (3, 2, 3, 16) and state["h"].shape == (2, 3, 4, 12)


@pytest.mark.parametrize("name", ["gru", "lstm"])
def test_rnn_default_layers_and_state(name):
    enc = _make(name, EncoderConfig(hidden_size=8))
    assert len(enc.cells) == 4
    state = enc.initial_state(2)
    assert set(state) == ({"h"} if name == "gru" else {"h", "c"})
    assert all(v.shape == (2, 2, 4, 8) for v in state.values())


# ---- known answers ----


def _perturb_(module: torch.nn.Module, scale: float = 0.1, seed: int = 0) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g))


@pytest.mark.parametrize("name", ["gru", "lstm"])
def test_matches_torch_rnn_outputs_and_gradients(name):
    hid, layers, t_len, b = 8, 3, 7, 4
    enc = _make(name, EncoderConfig(hidden_size=hid, num_layers=layers), seeds=(5,))
    enc.train()
    _perturb_(enc)  # random biases too, so b_hn's place inside r * (...) matters
    ref = (torch.nn.GRU if name == "gru" else torch.nn.LSTM)(D_IN, hid, num_layers=layers)
    with torch.no_grad():
        for i, cell in enumerate(enc.cells):
            getattr(ref, f"weight_ih_l{i}").copy_(cell.weight_ih[0].T)
            getattr(ref, f"weight_hh_l{i}").copy_(cell.weight_hh[0].T)
            getattr(ref, f"bias_ih_l{i}").copy_(cell.bias_ih[0])
            getattr(ref, f"bias_hh_l{i}").copy_(cell.bias_hh[0])
    g = torch.Generator().manual_seed(1)
    x = torch.randn(t_len, 1, b, D_IN, generator=g)
    state = {key: torch.randn(v.shape, generator=g) for key, v in enc.initial_state(b).items()}
    y, new = enc(x, state, torch.zeros(t_len, 1, b, dtype=torch.bool))
    to_ref = {key: v[0].transpose(0, 1).contiguous() for key, v in state.items()}  # [layers, B, H]
    y_ref, s_ref = ref(x[:, 0], to_ref["h"] if name == "gru" else (to_ref["h"], to_ref["c"]))
    torch.testing.assert_close(y[:, 0], y_ref, **TOL)
    s_ref = {"h": s_ref} if name == "gru" else {"h": s_ref[0], "c": s_ref[1]}
    for key in new:
        torch.testing.assert_close(new[key][0].transpose(0, 1), s_ref[key], **TOL)
    # Gradients through the hand-written backward equal autograd through nn.GRU / nn.LSTM.
    w = torch.randn(y.shape, generator=g)
    (y * w).sum().backward()
    (y_ref * w[:, 0]).sum().backward()
    for i, cell in enumerate(enc.cells):
        torch.testing.assert_close(cell.weight_ih.grad[0].T, getattr(ref, f"weight_ih_l{i}").grad, **TOL)
        torch.testing.assert_close(cell.weight_hh.grad[0].T, getattr(ref, f"weight_hh_l{i}").grad, **TOL)
        torch.testing.assert_close(cell.bias_ih.grad[0], getattr(ref, f"bias_ih_l{i}").grad, **TOL)
        torch.testing.assert_close(cell.bias_hh.grad[0], getattr(ref, f"bias_hh_l{i}").grad, **TOL)


def _reference_lru(enc, x: torch.Tensor, starts: torch.Tensor, h0: torch.Tensor):
    """Plain single-seed LRU stack, one step and one stream at a time, with complex matrices."""
    hid = enc.hidden_size
    t_len, b = x.shape[0], x.shape[2]
    ys = torch.zeros(t_len, b, hid)
    h_out = torch.zeros(len(enc.blocks), b, enc.state_size, dtype=torch.complex64)
    for j in range(b):
        z = x[:, 0, j] @ enc.encoder.weight[0] + enc.encoder.bias[0]
        for i, block in enumerate(enc.blocks):
            p = block.lru
            lam = torch.exp(-torch.exp(p.nu_log[0]) + 1j * torch.exp(p.theta_log[0]))
            b_mat = torch.exp(p.gamma_log[0]).unsqueeze(1) * (p.B_re[0] + 1j * p.B_im[0])  # [N, H]
            c_mat = p.C_re[0] + 1j * p.C_im[0]  # [H, N]
            u = F.layer_norm(z, (hid,), block.norm.weight[0], block.norm.bias[0])
            h = h0[i, j]
            outs = []
            for t in range(t_len):
                h = (0.0 if starts[t, 0, j] else 1.0) * lam * h + b_mat @ u[t].to(torch.complex64)
                outs.append((c_mat @ h).real + p.D[0] * u[t])
            h_out[i, j] = h
            v = F.gelu(torch.stack(outs))
            w1, w2 = block.glu.weight[0].chunk(2, dim=1)
            b1, b2 = block.glu.bias[0].chunk(2)
            z = z + (v @ w1 + b1) * torch.sigmoid(v @ w2 + b2)
        ys[:, j] = z
    return ys, h_out


def test_lru_matches_plain_reference():
    enc = _make("lru", EncoderConfig(hidden_size=8, state_size=6, num_layers=2), seeds=(3,))
    _perturb_(enc, 0.2)  # gamma_log moves away from log sqrt(1 - |lambda|^2): it must be used as is
    t_len, b = 9, 3
    g = torch.Generator().manual_seed(2)
    x = torch.randn(t_len, 1, b, D_IN, generator=g)
    starts = _starts(t_len, 1, b, {4: (0, 1), 6: (0, 2)})
    state = {"h": torch.randn(1, b, 2, 12, generator=g)}
    with torch.no_grad():
        y, new = enc(x, state, starts)
        h0 = torch.view_as_complex(state["h"][0].reshape(b, 2, 6, 2)).transpose(0, 1)
        y_ref, h_ref = _reference_lru(enc, x, starts, h0)
    torch.testing.assert_close(y[:, 0], y_ref, **TOL)
    got = torch.view_as_complex(new["h"][0].reshape(b, 2, 6, 2)).transpose(0, 1)
    torch.testing.assert_close(got, h_ref, **TOL)


def test_linear_scan_equals_closed_form():
    """``h = K b`` with ``K_ts = lambda^(t-s) 1[no reset in (s, t]]`` (the alternative to the loop)."""
    k, t_len, b, n = 2, 6, 3, 4
    g = torch.Generator().manual_seed(0)
    lam = torch.polar(torch.rand(k, n, generator=g), 6 * torch.rand(k, n, generator=g))
    bu = torch.randn(k, t_len, b, n, 2, generator=g)
    bu = torch.view_as_complex(bu)
    h0 = torch.view_as_complex(torch.randn(k, b, n, 2, generator=g))
    starts = _starts(t_len, k, b, {2: (0, 1), 4: (1, 0)})
    keep, resets = _plan(starts)
    hs = linear_scan_forward(bu, h0, lam, keep, resets)
    seg = starts.long().cumsum(0).permute(1, 2, 0)  # [k, b, t]: episode index of each step
    want = torch.zeros_like(hs)
    for t in range(t_len):
        for s in range(t + 1):
            same = (seg[..., t] == seg[..., s]).unsqueeze(-1)  # [k, b, 1]
            want[:, t] += same * lam.unsqueeze(1) ** (t - s) * bu[:, s]
        want[:, t] += (seg[..., t] == 0).unsqueeze(-1) * lam.unsqueeze(1) ** (t + 1) * h0
    torch.testing.assert_close(hs, want, **TOL)


# ---- hand-written backwards ----


def test_gru_scan_gradcheck_with_resets():
    k, t_len, b, hid = 2, 5, 3, 4
    d = torch.float64
    args = [torch.randn(s, dtype=d, requires_grad=True) for s in
            [(k, t_len, b, 3 * hid), (k, b, hid), (k, hid, 3 * hid), (k, 3 * hid)]]
    keep, resets = _plan(_starts(t_len, k, b, {0: (1,), 2: (0, 1)}), d)
    assert torch.autograd.gradcheck(lambda *a: GRUScan.apply(*a, keep, resets), args)


def test_lstm_scan_gradcheck_with_resets():
    k, t_len, b, hid = 2, 5, 3, 4
    d = torch.float64
    args = [torch.randn(s, dtype=d, requires_grad=True) for s in
            [(k, t_len, b, 4 * hid), (k, b, hid), (k, b, hid), (k, hid, 4 * hid)]]
    keep, resets = _plan(_starts(t_len, k, b, {0: (1,), 3: (0, 2)}), d)
    assert torch.autograd.gradcheck(lambda *a: LSTMScan.apply(*a, keep, resets), args)


# ---- resets, modes ----


@pytest.mark.parametrize("name", RECURRENT)
def test_reset_mid_sequence_equals_fresh_start_from_zero(name):
    enc = _make(name)
    t_len, b, cut = 8, 3, 5
    g = torch.Generator().manual_seed(4)
    x = torch.randn(t_len, 2, b, D_IN, generator=g)
    warm = {key: torch.randn(v.shape, generator=g) for key, v in enc.initial_state(b).items()}
    starts = _starts(t_len, 2, b, {cut: (0, 1)})  # only seed 0, stream 1 restarts at step `cut`
    with torch.no_grad():
        y, s_whole = enc(x, warm, starts)
        y_fresh, s_fresh = enc(x[cut:], enc.initial_state(b), torch.zeros(t_len - cut, 2, b, dtype=torch.bool))
    torch.testing.assert_close(y[cut:, 0, 1], y_fresh[:, 0, 1], **TOL)
    for key in s_whole:
        torch.testing.assert_close(s_whole[key][0, 1], s_fresh[key][0, 1], **TOL)
    # streams without a reset still remember the warm state (so the check above is not vacuous)
    assert not torch.allclose(y[cut:, 0, 0], y_fresh[:, 0, 0], atol=1e-3)


@pytest.mark.parametrize("name", RECURRENT)
def test_dropout_only_in_train_mode(name):
    x = torch.randn(6, 2, 3, D_IN)
    starts = _starts(6, 2, 3, {0: ()})
    plain = _make(name)
    dropped = _make(name, EncoderConfig(hidden_size=16, num_layers=2, dropout=0.5))
    with torch.no_grad():
        y_plain, _ = plain(x, plain.initial_state(3), starts)
        y_eval, _ = dropped(x, dropped.initial_state(3), starts)
        y_train, _ = dropped.train()(x, dropped.initial_state(3), starts)
        y_plain_train, _ = plain.train()(x, plain.initial_state(3), starts)
    torch.testing.assert_close(y_eval, y_plain, **TOL)
    torch.testing.assert_close(y_plain_train, y_plain, **TOL)  # dropout 0: train == eval
    assert not torch.allclose(y_train, y_plain, atol=1e-3)


# ---- bad input ----


@pytest.mark.parametrize("name", RECURRENT)
def test_bad_inputs_raise_clear_errors(name):
    enc = _make(name)
    state = enc.initial_state(3)
    starts = torch.zeros(4, 2, 3, dtype=torch.bool)
    with pytest.raises(ValueError, match="x must be"):
        enc(torch.randn(4, 2, 3, D_IN + 1), state, starts)
    with pytest.raises(ValueError, match="x must be"):
        enc(torch.randn(4, 3, 3, D_IN), state, starts)
    with pytest.raises(ValueError, match="episode_start"):
        enc(torch.randn(4, 2, 3, D_IN), state, starts.float())
    with pytest.raises(ValueError, match="state keys"):
        enc(torch.randn(4, 2, 3, D_IN), {}, starts)
    with pytest.raises(ValueError, match=r"state\['h'\] must be"):
        enc(torch.randn(4, 2, 3, D_IN), {**state, "h": state["h"][:, :2]}, starts)


@pytest.mark.parametrize(
    ("name", "cfg", "match"),
    [
        ("gru", EncoderConfig(num_layers=0), "num_layers"),
        ("lstm", EncoderConfig(dropout=1.0), "dropout"),
        ("gru", EncoderConfig(hidden_size=0), "hidden_size"),
        ("lru", EncoderConfig(lru_r_min=0.99, lru_r_max=0.9), "lru_r_min"),
        ("lru", EncoderConfig(lru_r_max=1.0), "lru_r_max"),
        ("lru", EncoderConfig(lru_max_phase=0.0), "lru_max_phase"),
        ("lru", EncoderConfig(state_size=0), "state_size"),
    ],
)
def test_bad_config_rejected(name, cfg, match):
    with pytest.raises(ValueError, match=match):
        build_encoder(name, SeedInit([0]), D_IN, cfg)
