"""Windowed attention encoders (transformer, units): windows, masks, known answers, settings."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
import torch.nn.functional as F
from torch import nn

import sensorppo.encoders._window as window_mod
import sensorppo.encoders.units as units_mod
from sensorppo.encoders import EncoderConfig, build_encoder
from sensorppo.encoders._window import sinusoid_table, unfold_windows
from sensorppo.encoders.units import _VarAttention
from sensorppo.nn.dropout import DROPPED, Dropout, dropout_mask, dropout_shift
from sensorppo.nn.ensemble import SeedInit

D_IN = 6  # 3 features + 3 mask bits
L = 5
SMALL = EncoderConfig(hidden_size=16, num_heads=2, window=L, dropout=0.0, prompt_tokens=2)


@dataclasses.dataclass(frozen=True)
class _Cfg(EncoderConfig):
    """EncoderConfig plus the encoder-specific settings read with getattr."""

    transformer_align: str = "right"
    units_has_mask: bool = True
    units_mask_as_channel: bool = True
    units_pool: str = "flatten"
    units_checkpoint_windows: int = 0


def _small(**kw) -> _Cfg:
    return _Cfg(**{**dataclasses.asdict(SMALL), **kw})


def _make(name: str, seeds=(3,), in_dim: int = D_IN, cfg: EncoderConfig = SMALL):
    enc = build_encoder(name, SeedInit(list(seeds)), in_dim, cfg)
    return enc.eval()


def _obs(t: int, k: int, b: int, d: int = D_IN, seed: int = 0) -> torch.Tensor:
    """Random observations whose last half is a 0/1 mask, failed features zeroed."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(t, k, b, d, generator=g)
    half = d // 2
    mask = (torch.rand(t, k, b, half, generator=g) > 0.3).float()
    x[..., :half] *= mask
    x[..., half:] = mask
    return x


# ---------------------------------------------------------------- windows


def _naive_windows(x, starts, prev, prev_valid, window):
    """Per-step windows from an explicit buffer of (obs, valid) pairs, one stream at a time."""
    t_len, k, b, d = x.shape
    tokens = torch.zeros(k, b, t_len, window, d)
    valid = torch.zeros(k, b, t_len, window, dtype=torch.bool)
    for kk in range(k):
        for bb in range(b):
            buf = [(prev[kk, bb, j], bool(prev_valid[kk, bb, j])) for j in range(window - 1)]
            for t in range(t_len):
                if starts[t, kk, bb]:
                    buf = [(o, False) for o, _ in buf]
                win = buf + [(x[t, kk, bb], True)]
                for j, (o, v) in enumerate(win):
                    valid[kk, bb, t, j] = v
                    tokens[kk, bb, t, j] = o if v else 0.0
                buf = win[1:]
    return tokens, valid


def test_unfold_windows_equal_per_step_windows():
    k, b, t_len, d = 2, 3, 9, 4
    g = torch.Generator().manual_seed(1)
    x = torch.randn(t_len, k, b, d, generator=g)
    starts = torch.rand(t_len, k, b, generator=g) < 0.2
    starts[2, 0, 0] = True
    prev = torch.randn(k, b, L - 1, d, generator=g)
    prev_valid = torch.zeros(k, b, L - 1)
    prev_valid[:, :, 2:] = 1.0  # carried suffix of 2 valid observations
    prev_valid[1, 2] = 1.0
    prev = prev * prev_valid.unsqueeze(-1)
    state = {"window": prev.reshape(k, b, -1), "valid": prev_valid}
    tokens, valid, new_state = unfold_windows(x, state, starts, L)
    ref_tokens, ref_valid = _naive_windows(x, starts, prev, prev_valid, L)
    assert torch.equal(valid, ref_valid)
    torch.testing.assert_close(tokens, ref_tokens, rtol=0, atol=0)
    assert valid[..., -1].all()
    # valid slots always form a suffix (the left-alignment shift relies on it)
    assert torch.equal(valid, valid.int().cummax(-1).values.bool())
    torch.testing.assert_close(new_state["valid"], ref_valid[:, :, -1, 1:].float())
    torch.testing.assert_close(new_state["window"], ref_tokens[:, :, -1, 1:].reshape(k, b, -1))
    # the rollout path (T = 1) cuts the same windows
    s = state
    for t in range(t_len):
        tok1, val1, s = unfold_windows(x[t : t + 1], s, starts[t : t + 1], L)
        assert torch.equal(val1[:, :, 0], ref_valid[:, :, t])
        torch.testing.assert_close(tok1[:, :, 0], ref_tokens[:, :, t], rtol=0, atol=0)
    for key in s:
        torch.testing.assert_close(s[key], new_state[key])


def test_unfold_rejects_bad_shapes():
    x = torch.zeros(4, 1, 2, 3)
    state = {"window": torch.zeros(1, 2, (L - 1) * 3), "valid": torch.zeros(1, 2, L - 1)}
    with pytest.raises(ValueError, match="episode_start"):
        unfold_windows(x, state, torch.zeros(4, 1, 3, dtype=torch.bool), L)
    starts = torch.zeros(4, 1, 2, dtype=torch.bool)
    with pytest.raises(ValueError, match="episode_start"):
        unfold_windows(x, state, starts.float(), L)
    with pytest.raises(ValueError, match="window state"):
        unfold_windows(x, {"valid": state["valid"]}, starts, L)
    with pytest.raises(ValueError, match="'window' must have shape"):
        unfold_windows(x, {**state, "window": torch.zeros(1, 2, L * 3)}, starts, L)
    with pytest.raises(ValueError, match="T >= 1"):
        unfold_windows(x[:0], state, starts[:0], L)


# ---------------------------------------------------------------- transformer known answers


def _torch_encoder(enc) -> nn.TransformerEncoder:
    """A torch.nn.TransformerEncoder holding seed 0's weights of ``enc``."""
    hidden = enc.out_dim
    first = enc.layers[0]
    layer = nn.TransformerEncoderLayer(hidden, first.self_attn.num_heads, first.linear1.out_features,
                                       dropout=0.0, batch_first=True)
    ref = nn.TransformerEncoder(layer, len(enc.layers), enable_nested_tensor=False)
    with torch.no_grad():
        for ours, theirs in zip(enc.layers, ref.layers, strict=True):
            theirs.self_attn.in_proj_weight.copy_(ours.self_attn.in_proj.weight[0].T)
            theirs.self_attn.in_proj_bias.copy_(ours.self_attn.in_proj.bias[0])
            theirs.self_attn.out_proj.weight.copy_(ours.self_attn.out_proj.weight[0].T)
            theirs.self_attn.out_proj.bias.copy_(ours.self_attn.out_proj.bias[0])
            for name in ("linear1", "linear2"):
                getattr(theirs, name).weight.copy_(getattr(ours, name).weight[0].T)
                getattr(theirs, name).bias.copy_(getattr(ours, name).bias[0])
            for name in ("norm1", "norm2"):
                getattr(theirs, name).weight.copy_(getattr(ours, name).weight[0])
                getattr(theirs, name).bias.copy_(getattr(ours, name).bias[0])
    return ref.train()  # train mode with dropout 0: the plain (non fast-path) computation


def test_transformer_layers_match_torch_transformer_encoder():
    enc = _make("transformer", cfg=_small(num_layers=2))
    ref = _torch_encoder(enc)
    x = torch.randn(1, 7, L, enc.out_dim)
    ours = x
    for layer in enc.layers:
        ours = layer(ours, None)
    torch.testing.assert_close(ours[0], ref(x[0]), atol=1e-5, rtol=1e-5)
    # the whole encoder part (W_in, sinusoid, layers) on full windows
    tokens = torch.randn(1, 7, L, D_IN)
    valid = torch.ones(1, 7, L, dtype=torch.bool)
    w_in, b_in = enc.w_in.weight[0], enc.w_in.bias[0]
    expected = ref(tokens[0] @ w_in + b_in + sinusoid_table(L, enc.out_dim))
    torch.testing.assert_close(enc.encode_windows(tokens, valid)[0], expected, atol=1e-5, rtol=1e-5)


def test_layers_are_initialized_independently():
    enc = _make("transformer", cfg=_small(num_layers=2))
    a, b = enc.layers
    assert not torch.equal(a.self_attn.in_proj.weight, b.self_attn.in_proj.weight)
    assert not torch.equal(a.linear1.weight, b.linear1.weight)
    # torch MultiheadAttention init: xavier-uniform in_proj, zero biases
    bound = math.sqrt(6.0 / (4 * enc.out_dim))
    assert a.self_attn.in_proj.weight.abs().max() <= bound
    assert a.self_attn.in_proj.bias.abs().max() == 0 and a.self_attn.out_proj.bias.abs().max() == 0


def test_transformer_forward_matches_torch_reference_with_padding():
    """Full forward (windows, key padding, pooling) against torch modules step by step."""
    enc = _make("transformer", cfg=_small(num_layers=2))
    ref = _torch_encoder(enc)
    t_len, b = 8, 2
    x = _obs(t_len, 1, b)
    starts = torch.zeros(t_len, 1, b, dtype=torch.bool)
    starts[0] = True
    starts[5, 0, 1] = True
    with torch.no_grad():
        y, _ = enc(x, enc.initial_state(b), starts)
        _, valid, _ = unfold_windows(x, enc.initial_state(b), starts, L)
        w_in, b_in, w_pool = enc.w_in.weight[0], enc.w_in.bias[0], enc.pool[0]
        pe = sinusoid_table(L, enc.out_dim)
        for bb in range(b):
            ep_begin = 0
            for t in range(t_len):
                if starts[t, 0, bb]:
                    ep_begin = t
                rows = [x[s, 0, bb] if s >= ep_begin else torch.zeros(D_IN) for s in range(t - L + 1, t + 1)]
                v = torch.tensor([s >= ep_begin for s in range(t - L + 1, t + 1)])
                assert torch.equal(v, valid[0, bb, t])
                h = ref(torch.stack(rows)[None] @ w_in + b_in + pe, src_key_padding_mask=~v[None])[0]
                alpha = torch.softmax((h @ w_pool)[v], dim=0)
                torch.testing.assert_close(y[t, 0, bb], alpha @ h[v], atol=1e-5, rtol=1e-5)


def test_left_alignment_equals_rolled_tokens():
    """'left': valid tokens take positions 0..n-1, the same as rolling them to the front of the window."""
    left = _make("transformer", cfg=_small(transformer_align="left"))
    right = _make("transformer", cfg=_small(transformer_align="right"))
    right.load_state_dict(left.state_dict())
    n_valid = torch.tensor([1, 2, 3, 5])
    valid = (torch.arange(L) >= L - n_valid[:, None]).unsqueeze(0)  # [1, 4, L], valid suffix
    tokens = torch.randn(1, 4, L, D_IN) * valid.unsqueeze(-1)
    rolled_tokens = torch.stack([tokens[0, i].roll(int(n), 0) for i, n in enumerate(n_valid)])[None]
    rolled_valid = torch.stack([valid[0, i].roll(int(n), 0) for i, n in enumerate(n_valid)])[None]
    with torch.no_grad():
        z_left = left.pool_windows(left.encode_windows(tokens, valid), valid)
        z_roll = right.pool_windows(right.encode_windows(rolled_tokens, rolled_valid), rolled_valid)
        z_right = right.pool_windows(right.encode_windows(tokens, valid), valid)
    torch.testing.assert_close(z_left, z_roll, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(z_left[:, -1], z_right[:, -1], atol=1e-5, rtol=1e-5)  # full window: same
    assert not torch.allclose(z_left[:, 0], z_right[:, 0], atol=1e-4)  # partial window: the setting matters


# ---------------------------------------------------------------- masks (both encoders)

UNITS_VARIANTS = [
    _small(),
    _small(units_mask_as_channel=False, units_pool="mean"),
    _small(units_has_mask=False),
    _small(units_instance_norm="detached"),
]


def _encoders():
    yield "transformer-right", _make("transformer", seeds=(3, 4), cfg=_small())
    yield "transformer-left", _make("transformer", seeds=(3, 4), cfg=_small(transformer_align="left"))
    for i, cfg in enumerate(UNITS_VARIANTS):
        yield f"units-{i}", _make("units", seeds=(3, 4), cfg=cfg)


@pytest.mark.parametrize("label", [label for label, _ in _encoders()])
def test_invalid_window_contents_do_not_matter(label):
    """Garbage in invalid slots (which reach the layers as tokens) leaves every output unchanged."""
    enc = dict(_encoders())[label]
    n_valid = torch.tensor([1, 2, 4, 5, 3, 1])
    valid = (torch.arange(L) >= L - n_valid[:, None]).expand(2, -1, -1)
    tokens = _obs(1, 2, 6 * L).view(2, 6, L, D_IN) * valid.unsqueeze(-1)
    garbage = tokens + 7.0 * torch.randn_like(tokens) * (~valid).unsqueeze(-1)
    with torch.no_grad():
        if label.startswith("transformer"):
            a = enc.pool_windows(enc.encode_windows(tokens, valid), valid)
            b = enc.pool_windows(enc.encode_windows(garbage, valid), valid)
        else:
            a, b = enc.encode_windows(tokens, valid), enc.encode_windows(garbage, valid)
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("label", [label for label, _ in _encoders()])
def test_step_equals_sequence_with_carried_prefix(label):
    enc = dict(_encoders())[label]
    x = _obs(10, 2, 3, seed=2)
    starts = torch.zeros(10, 2, 3, dtype=torch.bool)
    starts[0, :, 0] = True
    starts[3, 1, 1] = True
    starts[4, 0, 2] = True
    with torch.no_grad():
        _, warm = enc(_obs(3, 2, 3, seed=5), enc.initial_state(3), torch.zeros(3, 2, 3, dtype=torch.bool))
        whole, s_whole = enc(x, warm, starts)
        outs, s = [], warm
        for t in range(10):
            y, s = enc(x[t : t + 1], s, starts[t : t + 1])
            outs.append(y)
    torch.testing.assert_close(torch.cat(outs), whole, atol=1e-5, rtol=1e-5)
    for key in s:
        torch.testing.assert_close(s[key], s_whole[key])


@pytest.mark.parametrize("name", ["transformer", "units"])
def test_dropout_only_in_train_mode(name):
    enc = _make(name, cfg=_small(dropout=0.3))
    x = _obs(4, 1, 2)
    starts = torch.zeros(4, 1, 2, dtype=torch.bool)
    state = enc.initial_state(2)
    with torch.no_grad():
        e1, _ = enc(x, state, starts)
        e2, _ = enc(x, state, starts)
        enc.train()
        t1, _ = enc(x, state, starts)
    torch.testing.assert_close(e1, e2, rtol=0, atol=0)
    assert not torch.allclose(t1, e1, atol=1e-4)
    no_drop = _make(name, cfg=_small(dropout=0.0))
    with torch.no_grad():
        ev, _ = no_drop(x, state, starts)
        tr, _ = no_drop.train()(x, state, starts)
    torch.testing.assert_close(ev, tr, rtol=0, atol=0)


@pytest.mark.parametrize("name", ["transformer", "units"])
def test_window_state_and_flags(name):
    enc = _make(name, seeds=(1, 2))
    assert enc.needs_burn_in is False and enc.stateless is False
    state = enc.initial_state(3)
    assert state["window"].shape == (2, 3, (L - 1) * D_IN) and state["valid"].shape == (2, 3, L - 1)
    with pytest.raises(ValueError, match="input features"):
        enc(torch.zeros(1, 2, 3, D_IN + 2), state, torch.zeros(1, 2, 3, dtype=torch.bool))


# ---------------------------------------------------------------- units


def _ref_var_attention(mod: _VarAttention, u: torch.Tensor) -> torch.Tensor:
    """UniTS VarAttention (no mask) on ``[B, V, T, D]`` with seed 0's weights, laid out as in UniTS."""
    b, v, t, d = u.shape
    h, dh = mod.heads, d // mod.heads
    qkv = (u @ mod.qkv.weight[0]).reshape(b, v, t, 3, h, dh).permute(3, 0, 2, 4, 1, 5)
    q, k, val = qkv.unbind(0)  # [B, T, h, V, dh]
    q, k = q.mean(1), k.mean(1)
    val = val.permute(0, 2, 3, 4, 1).reshape(b, h, v, -1)
    out = F.scaled_dot_product_attention(q, k, val)
    out = out.view(b, h, v, -1, t).permute(0, 2, 4, 1, 3).reshape(b, v, t, d)
    return out @ mod.proj.weight[0] + mod.proj.bias[0]


def test_var_attention_matches_units_layout_and_is_permutation_equivariant():
    enc = _make("units", cfg=_small())
    mod = enc.blocks[0].var
    u = torch.randn(1, 3, 4, 7, 16)  # [K, N, V, T, D]
    ones = torch.ones(1, 3, 1, 7, 1)
    with torch.no_grad():
        out = mod(u, ones)
        torch.testing.assert_close(out[0], _ref_var_attention(mod, u[0]), atol=1e-5, rtol=1e-5)
        perm = torch.tensor([2, 0, 3, 1])
        torch.testing.assert_close(mod(u[:, :, perm], ones), out[:, :, perm], atol=1e-5, rtol=1e-5)
        # masked means: tokens with weight 0 do not enter the pooled queries and keys
        w = ones.clone()
        w[:, :, :, 1:3] = 0.0
        u2 = u.clone()
        u2[:, :, :, 1:3] += 5.0
        keep = [0, 3, 4, 5, 6]
        torch.testing.assert_close(mod(u, w)[..., keep, :], mod(u2, w)[..., keep, :], atol=1e-5, rtol=1e-5)


def test_units_permuting_sensors_permutes_nothing_but_prompts():
    """With mean pooling, relabelling the sensors (and their prompt/CLS tokens) leaves the output unchanged:
    variable identity comes only from the per-variable prompt and CLS tokens."""
    enc = _make("units", cfg=_small(units_pool="mean"))
    perm = torch.tensor([2, 0, 1])
    permuted = _make("units", cfg=_small(units_pool="mean"))
    permuted.load_state_dict(enc.state_dict())
    with torch.no_grad():
        permuted.prompt.copy_(enc.prompt[:, perm])
        permuted.cls.copy_(enc.cls[:, perm])
    x = _obs(6, 1, 2)
    cols = torch.cat([perm, perm + 3])
    starts = torch.zeros(6, 1, 2, dtype=torch.bool)
    with torch.no_grad():
        y, _ = enc(x, enc.initial_state(2), starts)
        y_perm, _ = permuted(x[..., cols], permuted.initial_state(2), starts)
        y_plain, _ = enc(x[..., cols], enc.initial_state(2), starts)
    torch.testing.assert_close(y_perm, y, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(y_plain, y, atol=1e-4)  # the prompts do break the symmetry


def test_units_dynamic_linear_matches_reference_resize():
    enc = _make("units", cfg=_small())
    mlp = enc.blocks[0].mlp
    p, length = mlp.prompts, mlp.window
    h = torch.randn(p + length + 1, 5)  # tokens x channels
    mix, bias = mlp.token_mixer()
    ours = mix[0] @ h + bias[0].unsqueeze(-1)

    def resize(m, rows, cols):
        return F.interpolate(m[None, None], size=(rows, cols), mode="bilinear", align_corners=False)[0, 0]

    def dyn_linear(w, b, x, out):  # UniTS DynamicLinear on the token axis (x: channels x tokens)
        wt = torch.cat([resize(w[:, :p], out, p), resize(w[:, p:], out, x.shape[-1] - p)], 1)
        bt = b if out == b.shape[0] else resize(b[None], 1, out)[0]
        return F.linear(x, wt, bt)

    x_seq = h[: p + length].T
    expected = torch.cat([dyn_linear(mlp.prompt_w[0], mlp.prompt_b[0], x_seq, p),
                          dyn_linear(mlp.seq_w[0], mlp.seq_b[0], x_seq, length), h[-1:].T], 1).T
    torch.testing.assert_close(ours, expected, atol=1e-5, rtol=1e-5)


def test_units_masked_instance_norm_removes_affine_changes():
    """'masked' standardizes each sensor over its valid, working entries: a positive affine change of a
    sensor's values leaves the features unchanged; 'detached' has the same forward; 'none' keeps levels."""
    encs = {m: _make("units", cfg=_small(units_instance_norm=m)) for m in ("masked", "detached", "none")}
    for m in ("detached", "none"):
        encs[m].load_state_dict(encs["masked"].state_dict())
    x = _obs(7, 1, 2)
    starts = torch.zeros(7, 1, 2, dtype=torch.bool)
    starts[0] = True
    x2 = x.clone()
    x2[..., 1] = (3.0 * x[..., 1] + 2.0) * x[..., 4]  # failed entries stay zero
    out = {}
    with torch.no_grad():
        for m, enc in encs.items():
            out[m] = (enc(x, enc.initial_state(2), starts)[0], enc(x2, enc.initial_state(2), starts)[0])
    torch.testing.assert_close(out["masked"][0], out["masked"][1], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(out["masked"][0], out["detached"][0], atol=1e-6, rtol=1e-6)
    assert not torch.allclose(out["none"][0], out["none"][1], atol=1e-3)


@pytest.mark.parametrize(
    ("name", "in_dim", "cfg", "match"),
    [
        ("units", 5, _small(), "even in_dim"),
        ("units", D_IN, _small(units_instance_norm="zscore"), "units_instance_norm"),
        ("units", D_IN, _small(units_pool="max"), "units_pool"),
        ("units", D_IN, _small(hidden_size=12, num_heads=2), "divisible by 8"),
        ("units", D_IN, _small(ff_size=8, prompt_tokens=2), "ff_size"),
        ("units", D_IN, _small(units_checkpoint_windows=-1), "units_checkpoint_windows"),
        ("transformer", D_IN, _small(num_heads=3), "divisible by num_heads"),
        ("transformer", D_IN, _small(transformer_align="center"), "transformer_align"),
        ("transformer", D_IN, _small(window=0), "window"),
    ],
)
def test_bad_settings_are_rejected(name, in_dim, cfg, match):
    with pytest.raises(ValueError, match=match):
        build_encoder(name, SeedInit([0]), in_dim, cfg)


def test_units_without_mask_uses_every_input_as_a_variable():
    enc = _make("units", in_dim=5, cfg=_small(units_has_mask=False))
    assert enc.n_vars == 5 and enc.prompt.shape[1] == 5
    y, _ = enc(torch.randn(3, 1, 2, 5), enc.initial_state(2), torch.zeros(3, 1, 2, dtype=torch.bool))
    assert y.shape == (3, 1, 2, 16) and torch.isfinite(y).all()
    assert _make("units", cfg=_small()).n_vars == D_IN // 2
    assert _make("units", cfg=_small(units_mask_as_channel=False)).n_vars == D_IN


def _saved_bytes(fn) -> int:
    """Bytes of the tensors autograd keeps for backward while ``fn`` runs (outside checkpointed regions)."""
    seen: dict[int, int] = {}

    def pack(t):
        seen[t.untyped_storage().data_ptr()] = t.untyped_storage().nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        fn()
    return sum(seen.values())


def _units_loss(enc, x, starts):
    y, _ = enc(x, enc.initial_state(x.shape[2]), starts)
    return (y * torch.linspace(-1.0, 1.0, y.numel()).view(y.shape)).sum()


def test_units_checkpointing_gives_the_same_gradients_and_keeps_less():
    x = _obs(6, 2, 3, seed=4)
    starts = torch.zeros(6, 2, 3, dtype=torch.bool)
    starts[2, 0, 1] = True
    plain = _make("units", seeds=(3, 4)).train()
    ckpt = _make("units", seeds=(3, 4), cfg=_small(units_checkpoint_windows=4)).train()  # 18 windows: 5 chunks
    ckpt.load_state_dict(plain.state_dict())
    grads = []
    for enc in (plain, ckpt):
        _units_loss(enc, x, starts).backward()
        grads.append({n: p.grad for n, p in enc.named_parameters()})
    for name, g in grads[0].items():
        torch.testing.assert_close(grads[1][name], g, atol=1e-5, rtol=1e-5, msg=name)
    kept_plain = _saved_bytes(lambda: _units_loss(plain, x, starts))
    kept_ckpt = _saved_bytes(lambda: _units_loss(ckpt, x, starts))
    assert kept_ckpt < kept_plain / 5
    with torch.no_grad():  # no gradient: one plain pass, same features
        torch.testing.assert_close(ckpt(x, ckpt.initial_state(3), starts)[0],
                                   plain(x, plain.initial_state(3), starts)[0], atol=1e-5, rtol=1e-5)


def test_units_checkpoint_recompute_replays_the_dropout_masks():
    """With dropout on, the recomputed chunks draw the masks of the first pass: the gradients equal those of
    the same chunks run without checkpointing from the same RNG state."""
    cfg = _small(dropout=0.3, units_checkpoint_windows=4)
    enc = _make("units", seeds=(3, 4), cfg=cfg).train()
    tokens = _obs(1, 2, 10 * L, seed=6).view(2, 10, L, D_IN)
    valid = torch.ones(2, 10, L, dtype=torch.bool)
    weight = torch.randn(2, 10, enc.out_dim)
    grads = []
    for run in ("checkpointed", "plain chunks"):
        enc.zero_grad()
        torch.manual_seed(11)
        if run == "checkpointed":
            out = enc.encode_windows(tokens, valid)
        else:
            out = torch.cat([enc._encode(tokens[:, i : i + 4], valid[:, i : i + 4]) for i in range(0, 10, 4)], 1)
        (out * weight).sum().backward()
        grads.append({n: p.grad.clone() for n, p in enc.named_parameters()})
    for name, g in grads[1].items():
        torch.testing.assert_close(grads[0][name], g, atol=1e-5, rtol=1e-5, msg=name)


def test_dropout_is_inverted_dropout_with_independent_elements():
    p = 0.25
    x = torch.randn(4, 50_000, requires_grad=True)  # a seed axis of 4
    drop = Dropout(p).train()
    torch.manual_seed(2)
    y = drop(x)
    kept = y != 0
    torch.testing.assert_close(y[kept], x[kept] * (1 / (1 - p)), rtol=0, atol=0)
    rate = 1.0 - kept.float().mean(1)  # per seed: ~ p, sd sqrt(p(1-p)/n) ~ 0.002
    assert (rate - p).abs().max() < 0.01, rate.tolist()
    same = (kept[0] == kept[1]).float().mean()  # independent seeds agree with prob p^2 + (1-p)^2
    assert abs(same.item() - (p * p + (1 - p) ** 2)) < 0.01
    g = torch.randn_like(y)
    (gx,) = torch.autograd.grad(y, x, g)
    torch.testing.assert_close(gx, g * kept / (1 - p), rtol=0, atol=1e-6)
    torch.manual_seed(2)
    torch.testing.assert_close(drop(x), y, rtol=0, atol=0)  # the default generator drives it
    assert drop.eval()(x) is x and Dropout(0.0).train()(x) is x
    m = dropout_mask((3, 7), 0.5, keep_value=1.0)
    assert m.dtype == torch.float32 and set(m.unique().tolist()) <= {0.0, 1.0}


@pytest.mark.parametrize("act", [F.gelu, torch.relu])
def test_dropout_shift_equals_a_mask_after_the_activation(act):
    """act(a + shift) == act(a) * keep, gradients included, for activations flat at 0 far left."""
    torch.manual_seed(3)
    a = (torch.randn(3, 4000) * 30).requires_grad_()  # wide range, far negative values included
    shift = dropout_shift(a.shape, 0.3)
    keep = (shift == 0).float()
    assert abs(1 - keep.mean().item() - 0.3) < 0.02
    assert set(shift.unique().tolist()) <= {0.0, torch.tensor(DROPPED).item()}
    ours, ref = act(a + shift), act(a) * keep
    torch.testing.assert_close(ours, ref, rtol=0, atol=0)
    g = torch.randn_like(ours)
    torch.testing.assert_close(torch.autograd.grad(ours, a, g)[0], torch.autograd.grad(ref, a, g)[0], rtol=0, atol=0)


def test_dropout_mask_rate_is_exact_for_extreme_p():
    assert (dropout_mask((1000,), 0.0) == 1.0).all()
    assert (dropout_mask((1001,), 1e-9) == 1.0 / (1 - 1e-9)).float().mean() > 0.999


@pytest.mark.parametrize("align", ["right", "left"])
def test_transformer_forward_equals_per_window_encoding(align):
    """forward() computes layer 1's rows and Q/K/V per observation; the per-window path gives the same
    features and the same gradients."""
    enc = _make("transformer", seeds=(3, 4), cfg=_small(transformer_align=align)).train()
    x = _obs(9, 2, 3, seed=3)
    starts = torch.zeros(9, 2, 3, dtype=torch.bool)
    starts[4, 0, 1] = True
    starts[2, 1, 2] = True
    _, warm = enc(_obs(3, 2, 3, seed=5), enc.initial_state(3), torch.zeros(3, 2, 3, dtype=torch.bool))
    weight = torch.randn(9, 2, 3, enc.out_dim)
    grads = []
    for path in ("forward", "windows"):
        enc.zero_grad()
        if path == "forward":
            y, _ = enc(x, warm, starts)
        else:
            tokens, valid, _ = unfold_windows(x, warm, starts, L)
            n = 3 * 9
            valid = valid.reshape(2, n, L)
            z = enc.pool_windows(enc.encode_windows(tokens.reshape(2, n, L, D_IN), valid), valid)
            y = z.view(2, 3, 9, -1).permute(2, 0, 1, 3)
        (y * weight).sum().backward()
        grads.append((y.detach(), {name: q.grad.clone() for name, q in enc.named_parameters()}))
    torch.testing.assert_close(grads[0][0], grads[1][0], atol=1e-5, rtol=1e-5)
    for name, g in grads[1][1].items():
        torch.testing.assert_close(grads[0][1][name], g, atol=1e-5, rtol=1e-5, msg=name)


def _record_masks(monkeypatch) -> list[torch.Tensor]:
    """Record every dropout mask the windowed layers draw (in draw order)."""
    drawn: list[torch.Tensor] = []

    def recording(*args, **kwargs):
        m = dropout_mask(*args, **kwargs)
        drawn.append(m.clone())
        return m

    monkeypatch.setattr(window_mod, "dropout_mask", recording)
    monkeypatch.setattr(Dropout, "mask", lambda self, like: recording(like.shape, self.p, like.device))
    return drawn


def test_transformer_layer_dropout_masks_enter_where_nn_dropout_does(monkeypatch):
    """Train mode with dropout: the layer equals nn.TransformerEncoderLayer's formula evaluated with the
    masks it drew (attention weights, residual branches, inside the feed-forward), gradients included."""
    p = 0.3
    enc = _make("transformer", seeds=(3, 4), cfg=_small(dropout=p)).train()
    layer = enc.layers[0]
    x = torch.randn(2, 5, L, enc.out_dim, requires_grad=True)
    valid = torch.rand(2, 5, L) > 0.3
    valid[..., -1] = True
    mask = valid.reshape(-1, 1, 1, L)
    drawn = _record_masks(monkeypatch)
    out = layer(x, mask)
    heads, dh, hid = layer.self_attn.num_heads, layer.self_attn.head_dim, enc.out_dim
    m_attn, m_res1, m_ff, m_res2 = drawn[:heads], drawn[heads], drawn[heads + 1], drawn[heads + 2]

    def lin(mod, u):
        return torch.einsum("k...i,kio->k...o", u, mod.weight) + mod.bias.view(2, *([1] * (u.dim() - 2)), -1)

    def ln(mod, u):
        return F.layer_norm(u, (hid,)) * mod.weight.view(2, 1, 1, -1) + mod.bias.view(2, 1, 1, -1)

    qkv = lin(layer.self_attn.in_proj, x).reshape(10, L, 3 * hid)
    outs = []
    for i in range(heads):
        q, k, v = (qkv[..., (j * heads + i) * dh : (j * heads + i + 1) * dh] for j in range(3))
        s = (q @ k.transpose(1, 2)) / math.sqrt(dh)
        s = s.masked_fill(~valid.reshape(10, 1, L), float("-inf"))
        outs.append((torch.softmax(s, -1) * m_attn[i]) @ v)
    sa = lin(layer.self_attn.out_proj, torch.cat(outs, -1).view(2, 5, L, hid))
    h = ln(layer.norm1, x + sa * m_res1)
    ff = lin(layer.linear2, torch.relu(lin(layer.linear1, h)) * m_ff.view(2, 5, L, -1) / (1 - p))
    ref = ln(layer.norm2, h + ff * m_res2)
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)
    g = torch.randn_like(out)
    ours = torch.autograd.grad(out, [x, *layer.parameters()], g)
    theirs = torch.autograd.grad(ref, [x, *layer.parameters()], g)
    for a, b in zip(ours, theirs, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_units_chunked_windows_give_the_same_features_and_gradients(monkeypatch):
    x = _obs(6, 2, 3, seed=4)
    starts = torch.zeros(6, 2, 3, dtype=torch.bool)
    starts[2, 0, 1] = True
    enc = _make("units", seeds=(3, 4)).train()
    results = []
    for budget in (10**9, 2 * 3 * (2 + L + 1) * 4):  # one chunk; chunks of 4 windows per seed
        monkeypatch.setattr(units_mod, "CHUNK_TOKENS", budget)
        enc.zero_grad()
        y, _ = enc(x, enc.initial_state(3), starts)
        (y * torch.linspace(-1.0, 1.0, y.numel()).view(y.shape)).sum().backward()
        results.append((y.detach(), {n: q.grad.clone() for n, q in enc.named_parameters()}))
    torch.testing.assert_close(results[0][0], results[1][0], atol=1e-5, rtol=1e-5)
    for name, g in results[0][1].items():
        torch.testing.assert_close(results[1][1][name], g, atol=1e-5, rtol=1e-5, msg=name)
