"""Mamba and LinOSS: known answers against plain single-seed reference loops, init, stability, resets."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
import torch.nn.functional as F

from sensorppo.encoders import EncoderConfig, build_encoder
from sensorppo.encoders.linoss import IMEX_MAX_DT2A
from sensorppo.encoders.mamba import conv_tap_masks, selective_scan
from sensorppo.nn.ensemble import SeedInit

TOL = {"atol": 1e-5, "rtol": 1e-5}
D_IN, T, B = 5, 10, 2
SEEDS = (3, 4, 5)
MAMBA_CFG = EncoderConfig(hidden_size=16, num_layers=2, state_size=4, mamba_expand=2, mamba_d_conv=4)
LINOSS_CFG = EncoderConfig(hidden_size=12, num_layers=2, state_size=6)


def _build(name: str, cfg: EncoderConfig, seeds=SEEDS):
    enc = build_encoder(name, SeedInit(list(seeds)), D_IN, cfg)
    return enc.eval()


def _inputs(k: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(T, k, B, D_IN, generator=g)


def _segments(starts: torch.Tensor) -> list[tuple[int, int]]:
    """[start, end) of the episodes in one stream's start flags (the first step always opens one)."""
    cuts = [0] + [t for t in range(1, len(starts)) if starts[t]] + [len(starts)]
    return list(zip(cuts[:-1], cuts[1:], strict=True))


def _linear(mod, k: int, v: torch.Tensor) -> torch.Tensor:
    out = v @ mod.weight[k]
    return out if mod.bias is None else out + mod.bias[k]


def _layer_norm(mod, k: int, v: torch.Tensor) -> torch.Tensor:
    if mod.weight is None:
        return F.layer_norm(v, v.shape[-1:], eps=mod.eps)
    return F.layer_norm(v, v.shape[-1:], mod.weight[k], mod.bias[k], eps=mod.eps)


# ---------------------------------------------------------------- Mamba


def mamba_reference(enc, k: int, x: torch.Tensor) -> torch.Tensor:
    """Seed ``k`` of a Mamba encoder on one stream ``x`` [T, D] from zero state, one token at a time.

    Written like the reference ``Mamba.step``: conv_state holds the last d_conv pre-conv inputs (rolled
    left, newest last), ssm_state is h [E, N].
    """
    e, n, kc = enc.d_inner, enc.d_state, enc.d_conv
    conv = [torch.zeros(e, kc) for _ in enc.mixers]
    ssm = [torch.zeros(e, n) for _ in enc.mixers]
    outs = []
    for t in range(x.shape[0]):
        u = _linear(enc.embed, k, x[t])
        for i, (norm, m) in enumerate(zip(enc.norms, enc.mixers, strict=True)):
            xz = _layer_norm(norm, k, u) @ m.in_proj.weight[k]
            xi, z = xz[:e], xz[e:]
            conv[i] = torch.roll(conv[i], -1, dims=1)
            conv[i][:, -1] = xi
            xc = F.silu((conv[i] * m.conv_weight[k]).sum(-1) + m.conv_bias[k])
            dbc = xc @ m.x_proj.weight[k]
            dt, bv, cv = dbc[: m.dt_rank], dbc[m.dt_rank : m.dt_rank + n], dbc[m.dt_rank + n :]
            delta = F.softplus(dt @ m.dt_proj.weight[k] + m.dt_proj.bias[k])
            a = -torch.exp(m.A_log[k])
            ssm[i] = torch.exp(delta[:, None] * a) * ssm[i] + (delta * xc)[:, None] * bv[None, :]
            y = ssm[i] @ cv + m.D[k] * xc
            u = u + (y * F.silu(z)) @ m.out_proj.weight[k]
        outs.append(_layer_norm(enc.norm_f, k, u))
    return torch.stack(outs)


def _check_against_restarts(ref, enc, x, starts, y):
    for k in range(x.shape[1]):
        for b in range(x.shape[2]):
            for lo, hi in _segments(starts[:, k, b]):
                torch.testing.assert_close(y[lo:hi, k, b], ref(enc, k, x[lo:hi, k, b]), **TOL)


def test_mamba_matches_reference_without_resets():
    enc = _build("mamba", MAMBA_CFG)
    x = _inputs(len(SEEDS))
    starts = torch.zeros(T, len(SEEDS), B, dtype=torch.bool)
    with torch.no_grad():
        y, _ = enc(x, enc.initial_state(B), starts)
        for k in range(len(SEEDS)):
            for b in range(B):
                torch.testing.assert_close(y[:, k, b], mamba_reference(enc, k, x[:, k, b]), **TOL)


@pytest.mark.parametrize("d_conv", [4, 2, 1])
def test_mamba_resets_equal_restart_from_zero_state(d_conv):
    """A start in mid-segment equals a fresh run: neither h nor conv taps of the old episode leak."""
    enc = _build("mamba", dataclasses.replace(MAMBA_CFG, mamba_d_conv=d_conv))
    x = _inputs(len(SEEDS), seed=1)
    x[:6] *= 10.0  # loud previous episodes so that any leak is visible
    starts = torch.zeros(T, len(SEEDS), B, dtype=torch.bool)
    starts[0] = True
    starts[6, :, 0] = True
    starts[4, 1, 1] = True
    starts[5, 1, 1] = True  # one-step episode
    starts[8, 2, 1] = True
    with torch.no_grad():
        y, _ = enc(x, enc.initial_state(B), starts)
    _check_against_restarts(mamba_reference, enc, x, starts, y)


def test_mamba_carried_conv_state_drops_older_episode():
    """A start near the end of a call: conv taps of the old episode must not reach the next call."""
    enc = _build("mamba", MAMBA_CFG)
    x = _inputs(len(SEEDS), seed=2)
    starts = torch.zeros(T, len(SEEDS), B, dtype=torch.bool)
    starts[0] = True
    starts[4] = True  # the first call covers t < 5, so its last d_conv-1 inputs span two episodes
    with torch.no_grad():
        first, mid = enc(x[:5], enc.initial_state(B), starts[:5])
        second, _ = enc(x[5:], mid, starts[5:])
    _check_against_restarts(mamba_reference, enc, x, starts, torch.cat([first, second]))
    kc, e = enc.d_conv, enc.d_inner
    conv = mid["conv"].view(len(SEEDS), B, enc.num_layers, kc - 1, e)
    assert conv[:, :, :, :-1].abs().max() == 0  # steps 2 and 3 belong to the earlier episode
    assert conv[:, :, :, -1].abs().min() > 0


def test_mamba_conv_taps_match_conv1d_without_resets():
    """The masked tap sum is PyTorch's causal depthwise conv1d (padding d_conv-1, first T outputs)."""
    enc = _build("mamba", MAMBA_CFG)
    m, k = enc.mixers[0], len(SEEDS)
    xi = torch.randn(k, T, B, m.d_inner)
    starts = torch.zeros(k, T, B, dtype=torch.bool)
    taps, _ = conv_tap_masks(starts, m.d_conv)
    with torch.no_grad():
        ours = m._conv(torch.cat([torch.zeros(k, m.d_conv - 1, B, m.d_inner), xi], 1), taps)
        for s in range(k):
            seq = xi[s].permute(1, 2, 0)  # [B, E, T]
            ref = F.conv1d(seq, m.conv_weight[s].unsqueeze(1), m.conv_bias[s], padding=m.d_conv - 1,
                           groups=m.d_inner)[..., :T]
            torch.testing.assert_close(ours[s], ref.permute(2, 0, 1), **TOL)


def test_conv_tap_masks_follow_episode_boundaries():
    starts = torch.tensor([True, False, False, True, False, False]).view(1, 6, 1)
    taps, export = conv_tap_masks(starts, 3)
    # taps[0] is x_{t-2}, taps[1] is x_{t-1}
    assert taps[0].flatten().tolist() == [0, 0, 1, 0, 0, 1]
    assert taps[1].flatten().tolist() == [0, 1, 1, 0, 1, 1]
    assert export.flatten().tolist() == [1, 1]
    late = torch.tensor([False, False, True]).view(1, 3, 1)
    _, export = conv_tap_masks(late, 3)
    assert export.flatten().tolist() == [0, 1]


def test_mamba_init_follows_reference():
    cfg = dataclasses.replace(MAMBA_CFG, hidden_size=40, state_size=None)
    enc = _build("mamba", cfg)
    m = enc.mixers[0]
    r, n, e = math.ceil(40 / 16), 16, 80
    assert (m.dt_rank, m.d_state, m.d_inner) == (r, n, e)
    assert m.x_proj.weight.shape == (len(SEEDS), e, r + 2 * n)
    dt = F.softplus(m.dt_proj.bias)
    assert dt.min() >= 1e-3 * (1 - 1e-5) and dt.max() <= 0.1 * (1 + 1e-5)
    assert dt.max() / dt.min() > 10  # log-uniform over two decades, not a constant
    assert m.dt_proj.weight.abs().max() <= r**-0.5
    torch.testing.assert_close(-torch.exp(m.A_log), -torch.arange(1.0, n + 1).expand(len(SEEDS), e, n))
    assert torch.equal(m.D, torch.ones(len(SEEDS), e))
    assert m.out_proj.weight.abs().max() <= 1 / math.sqrt(e) / math.sqrt(2)
    assert m.conv_weight.abs().max() <= 0.5 and m.conv_weight.abs().max() > 0.3  # U(+-1/sqrt(4))


def test_mamba_state_layout():
    enc = _build("mamba", MAMBA_CFG)
    state = enc.initial_state(B)
    e = 2 * 16
    assert state["conv"].shape == (len(SEEDS), B, 2, 3 * e)
    assert state["ssm"].shape == (len(SEEDS), B, 2, e * 4)


@pytest.mark.parametrize("field,value", [("mamba_d_conv", 0), ("mamba_expand", 0), ("state_size", 0),
                                         ("num_layers", 0), ("dropout", 1.0)])
def test_mamba_rejects_bad_settings(field, value):
    with pytest.raises(ValueError, match=field):
        _build("mamba", dataclasses.replace(MAMBA_CFG, **{field: value}))


# ---------------------------------------------------------------- LinOSS


def linoss_reference(enc, k: int, x: torch.Tensor) -> torch.Tensor:
    """Seed ``k`` of a LinOSS encoder on one stream ``x`` [T, D] from zero state, in complex arithmetic.

    Each step is solved from its definition (IM: z_t = z + dt(-A y_t + Bu), y_t = y + dt z_t, solved for
    z_t; IMEX: the same with y_{t-1} in the force term), not from the transition matrix.
    """
    hid = _linear(enc.embed, k, x)  # [T, H]
    for blk in enc.blocks:
        ssm = blk.ssm
        b_c, c_c = (p[k] for p in ssm.complex_params())
        dt, a = torch.sigmoid(ssm.step[k]), F.relu(ssm.a[k])
        if ssm.discretization == "imex":
            a = torch.minimum(a, IMEX_MAX_DT2A / dt**2)
        u = _layer_norm(blk.norm, k, hid)
        z = torch.zeros(ssm.state, dtype=torch.complex64)
        y = torch.zeros_like(z)
        outs = []
        for t in range(x.shape[0]):
            bu = b_c @ u[t].to(torch.complex64)
            if ssm.discretization == "im":
                z = (z - dt * a * y + dt * bu) / (1 + dt**2 * a)
            else:
                z = z + dt * (-a * y + bu)
            y = y + dt * z
            outs.append((c_c @ y).real + ssm.D[k] * u[t])
        v = F.gelu(torch.stack(outs), approximate="tanh")
        g = _linear(blk.glu, k, v)
        hid = hid + g[:, : hid.shape[1]] * torch.sigmoid(g[:, hid.shape[1] :])
    return hid


@pytest.mark.parametrize("disc", ["im", "imex"])
def test_linoss_matches_reference_with_resets(disc):
    enc = _build("linoss", dataclasses.replace(LINOSS_CFG, linoss_discretization=disc))
    x = _inputs(len(SEEDS), seed=3)
    x[:5] *= 10.0
    starts = torch.zeros(T, len(SEEDS), B, dtype=torch.bool)
    starts[0] = True
    starts[5, :, 0] = True
    starts[2, 2, 1] = True
    starts[3, 2, 1] = True
    with torch.no_grad():
        y, _ = enc(x, enc.initial_state(B), starts)
    _check_against_restarts(linoss_reference, enc, x, starts, y)


def _matrices(layer) -> tuple[torch.Tensor, torch.Tensor]:
    """Transition matrices [K, P, 2, 2] and the Schur complement S [K, P] of one layer."""
    m11, m12, m21, m22, _, _ = layer.transition()
    m = torch.stack([torch.stack([m11, m12], -1), torch.stack([m21, m22], -1)], -2)
    dt, a = torch.sigmoid(layer.step), F.relu(layer.a)
    return m.detach(), (1.0 / (1.0 + dt**2 * a)).detach()


def test_linoss_im_is_dissipative_with_s_on_the_diagonal():
    enc = _build("linoss", LINOSS_CFG)
    for blk in enc.blocks:
        m, s = _matrices(blk.ssm)
        lam = torch.linalg.eigvals(m.double()).abs()
        assert lam.max() < 1.0
        torch.testing.assert_close(lam, s.double().sqrt().unsqueeze(-1).expand_as(lam), **TOL)
        torch.testing.assert_close(m[..., 0, 0], s, **TOL)
        dt, a = torch.sigmoid(blk.ssm.step), F.relu(blk.ssm.a)
        torch.testing.assert_close(m[..., 0, 0], (1 - dt**2 * a * s).detach(), **TOL)  # [LO]'s form


def test_linoss_imex_is_conservative_and_clamped():
    enc = _build("linoss", dataclasses.replace(LINOSS_CFG, linoss_discretization="imex"))
    layer = enc.blocks[0].ssm
    m, _ = _matrices(layer)
    dt = torch.sigmoid(layer.step)
    assert (dt**2 * F.relu(layer.a)).max() <= 4.0
    lam = torch.linalg.eigvals(m.double()).abs()
    torch.testing.assert_close(lam, torch.ones_like(lam), **TOL)
    torch.testing.assert_close(torch.linalg.det(m.double()), torch.ones(m.shape[:2], dtype=torch.double))
    # Push half the states past dt^2 A = 4: unclamped, IMEX would have |lambda| > 1; clamped it stays on
    # the unit circle.
    with torch.no_grad():
        layer.a[:, ::2] = 100.0
    m, _ = _matrices(layer)
    lam = torch.linalg.eigvals(m.double()).abs()
    torch.testing.assert_close(lam, torch.ones_like(lam), **TOL)
    assert 4.0 * (1 - 2e-3) < (-m[..., 1, 0] * m[..., 0, 1]).max() <= 4.0  # dt^2 A clamped just below 4
    dt2a = dt.detach().double() ** 2 * 100.0
    raw = torch.stack([torch.stack([torch.ones_like(dt2a), -dt2a / dt.detach().double()], -1),
                       torch.stack([dt.detach().double(), 1 - dt2a], -1)], -2)
    assert torch.linalg.eigvals(raw).abs().max() > 1.5


def test_linoss_reset_sets_transition_to_zero():
    """At a start the carried (z, y) is dropped: w_t = F_t, the same as from the zero state."""
    enc = _build("linoss", LINOSS_CFG)
    x = _inputs(len(SEEDS), seed=4)[:1]
    start = torch.ones(1, len(SEEDS), B, dtype=torch.bool)
    warm = {"w": torch.randn_like(enc.initial_state(B)["w"]) * 5}
    with torch.no_grad():
        y_warm, s_warm = enc(x, warm, start)
        y_zero, s_zero = enc(x, enc.initial_state(B), start)
        y_cont, _ = enc(x, warm, ~start)
    torch.testing.assert_close(y_warm, y_zero, **TOL)
    torch.testing.assert_close(s_warm["w"], s_zero["w"], **TOL)
    assert (y_cont - y_zero).abs().max() > 1e-2  # without the start the warm state does matter


def test_linoss_init_ranges_and_state_layout():
    enc = _build("linoss", LINOSS_CFG)
    layer = enc.blocks[0].ssm
    dt = torch.sigmoid(layer.step)
    assert dt.min() >= 0.5 and dt.max() < 1 / (1 + math.exp(-1))
    assert layer.a.min() >= 0 and layer.a.max() < 1
    b_c, c_c = layer.complex_params()
    assert b_c.shape == (len(SEEDS), 6, 12) and c_c.shape == (len(SEEDS), 12, 6)
    assert layer.B.abs().max() <= 1 / math.sqrt(12) and layer.C.abs().max() <= 1 / math.sqrt(6)
    assert enc.initial_state(B)["w"].shape == (len(SEEDS), B, 2, 4 * 6)
    default_p = _build("linoss", dataclasses.replace(LINOSS_CFG, state_size=None))
    assert default_p.state_size == 12


def test_linoss_rejects_unknown_discretization():
    with pytest.raises(ValueError, match="linoss_discretization.*allowed: im, imex"):
        _build("linoss", dataclasses.replace(LINOSS_CFG, linoss_discretization="zoh"))


@pytest.mark.parametrize("name,cfg", [("mamba", MAMBA_CFG), ("linoss", LINOSS_CFG)])
def test_dropout_only_in_train_mode(name, cfg):
    plain = _build(name, cfg)
    dropped = _build(name, dataclasses.replace(cfg, dropout=0.3))
    x = _inputs(len(SEEDS), seed=5)
    starts = torch.zeros(T, len(SEEDS), B, dtype=torch.bool)
    with torch.no_grad():
        y_plain, _ = plain(x, plain.initial_state(B), starts)
        y_eval, _ = dropped(x, dropped.initial_state(B), starts)
        dropped.train()
        y_train, _ = dropped(x, dropped.initial_state(B), starts)
    torch.testing.assert_close(y_eval, y_plain, **TOL)
    assert (y_train - y_plain).abs().max() > 1e-3


def _scan_by_autograd(delta, dx, a, b_sel, c_sel, keep, h):
    """The selective scan as a plain loop that autograd differentiates."""
    ys = []
    for t in range(delta.shape[0]):
        decay = torch.exp(delta[t].unsqueeze(-1) * a.unsqueeze(1)) * keep[t][..., None, None]
        h = decay * h + dx[t].unsqueeze(-1) * b_sel[t].unsqueeze(-2)
        ys.append((h * c_sel[t].unsqueeze(-2)).sum(-1))
    return torch.stack(ys), h


def test_selective_scan_backward_matches_autograd():
    g = torch.Generator().manual_seed(7)
    t_len, k, b, e, n = 6, 2, 3, 5, 4
    shapes = [(t_len, k, b, e), (t_len, k, b, e), (k, e, n), (t_len, k, b, n), (t_len, k, b, n)]
    args = [torch.randn(s, generator=g, dtype=torch.double) for s in shapes]
    args[0] = args[0].abs() * 0.3  # delta > 0
    args[2] = -args[2].abs()  # A < 0
    keep = torch.ones(t_len, k, b, dtype=torch.double)
    keep[2, 0, 1] = keep[4, 1, 2] = 0.0
    h0 = torch.randn(k, b, e, n, generator=g, dtype=torch.double)
    leaves = [v.requires_grad_() for v in (*args, h0)]

    def ours(d, x, a, bs, cs, h):
        return selective_scan(d, x, a, bs, cs, keep, h)

    assert torch.autograd.gradcheck(ours, leaves)
    y1, h1 = ours(*leaves)
    y2, h2 = _scan_by_autograd(*leaves[:5], keep, leaves[5])
    torch.testing.assert_close(y1, y2)
    torch.testing.assert_close(h1, h2)
    w = torch.randn(y1.shape, generator=g, dtype=torch.double)
    g1 = torch.autograd.grad((y1 * w).sum() + h1.sum(), leaves)
    g2 = torch.autograd.grad((y2 * w).sum() + h2.sum(), leaves)
    for a, b_ in zip(g1, g2, strict=True):
        torch.testing.assert_close(a, b_)


@pytest.mark.parametrize("name,cfg", [("mamba", MAMBA_CFG), ("linoss", LINOSS_CFG)])
def test_bad_inputs_are_named(name, cfg):
    enc = _build(name, cfg)
    x = _inputs(len(SEEDS))
    starts = torch.zeros(T, len(SEEDS), B, dtype=torch.bool)
    state = enc.initial_state(B)
    with pytest.raises(ValueError, match="x must be"):
        enc(x[..., :-1], state, starts)
    with pytest.raises(ValueError, match="episode_start must be"):
        enc(x, state, starts.float())
    with pytest.raises(ValueError, match="state"):
        enc(x, enc.initial_state(B + 1), starts)
    with pytest.raises(ValueError, match="state keys"):
        enc(x, {}, starts)
