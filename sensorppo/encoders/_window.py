"""Shared pieces of the windowed attention encoders: window unfolding and ensemble attention layers.

Window state. A windowed encoder carries the previous ``L - 1`` observations and their validity:
``{"window": [K, B, (L-1)*D], "valid": [K, B, L-1]}`` (float32, oldest first). A call with ``T`` new
steps concatenates that prefix and the new steps into ``S`` (length ``L - 1 + T``) and cuts the window
``S[t : t + L]`` for every step ``t`` (slot ``L - 1`` is step ``t`` itself). Slot ``j`` is valid when it
holds an observation of the same episode as step ``t`` (no episode start after slot ``j`` up to ``t``) and,
for a carried slot, when it was valid; the current step is always valid. Invalid rows are zeroed. All
``T * B`` windows of all seeds then go through one batched forward pass (exact, unlike a banded single
pass over ``S``; see docs/encoders/transformer.md).

Attention. Projections carry a leading seed axis ``K`` (:class:`EnsembleLinear`); the parameter-free
attention itself runs with the seeds folded into the batch (``[K * N, heads, L, d_h]``) through
``F.scaled_dot_product_attention``, whose bool masks mean True = attend; with dropout active (train mode)
it is written out (:func:`attention_with_dropout`) and the feed-forward keeps only its dropped activations
(:class:`_FeedForward`), so that masks are cheap to draw and apply.
"""

from __future__ import annotations

import contextlib
import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from sensorppo.devices import autocast_off
from sensorppo.encoders.base import State
from sensorppo.nn.dropout import Dropout, dropout_mask
from sensorppo.nn.ensemble import (
    EnsembleLayerNorm,
    EnsembleLinear,
    SeedInit,
    constant,
    torch_default_linear,
    xavier_uniform,
)

# ---------------------------------------------------------------- windows


def sinusoid_table(length: int, dim: int) -> Tensor:
    """Sinusoid ``[length, dim]``: ``P[j, 2i] = sin(j * 10^(-4*2i/dim))``, ``P[j, 2i+1] = cos(...)``."""
    pos = torch.arange(length, dtype=torch.float32).unsqueeze(1)
    div = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    table = torch.zeros(length, dim)
    table[:, 0::2] = torch.sin(pos * div)
    table[:, 1::2] = torch.cos(pos * div)[:, : dim // 2]
    return table


def window_initial_state(k: int, batch: int, window: int, dim: int) -> State:
    """Empty window state: ``L - 1`` zero observations, all invalid."""
    return {
        "window": torch.zeros(k, batch, (window - 1) * dim),
        "valid": torch.zeros(k, batch, window - 1),
    }


def window_sequence(
    x: Tensor, state: State, episode_start: Tensor, window: int
) -> tuple[Tensor, Tensor, State]:
    """The carried prefix and ``x`` as one sequence ``S``, the validity of every window cut from it.

    Args:
        x: ``[T, K, B, D]`` new observations.
        state: ``{"window": [K, B, (L-1)*D], "valid": [K, B, L-1]}``.
        episode_start: ``[T, K, B]`` bool.
        window: ``L``.

    Returns:
        ``seq [K, B, L-1+T, D]`` (carried rows as stored, invalid ones zero), ``valid [K, B, T, L]`` bool
        (window ``t`` is ``seq[:, :, t : t + L]``; slot ``L-1`` always True, valid slots always a suffix),
        and the new state (the last ``L - 1`` observations, validity relative to the last step, invalid rows
        zeroed).
    """
    if x.dim() != 4 or x.shape[0] < 1:
        raise ValueError(f"x must be [T >= 1, K, B, D], got shape {tuple(x.shape)}")
    t_len, k, b, d = x.shape
    if episode_start.shape != (t_len, k, b) or episode_start.dtype != torch.bool:
        raise ValueError(
            f"episode_start must be a bool tensor [T, K, B] = {(t_len, k, b)}, "
            f"got {episode_start.dtype} {tuple(episode_start.shape)}"
        )
    missing = {"window", "valid"} - state.keys()
    if missing:
        raise ValueError(f"window state lacks {sorted(missing)}; build it with initial_state()")
    want = {"window": (k, b, (window - 1) * d), "valid": (k, b, window - 1)}
    for key, shape in want.items():
        if tuple(state[key].shape) != shape:
            raise ValueError(f"window state {key!r} must have shape {shape}, got {tuple(state[key].shape)}")
    prev = state["window"].view(k, b, window - 1, d)
    prev_valid = state["valid"] > 0.5
    seq = torch.cat([prev, x.permute(1, 2, 0, 3)], dim=2)  # S: [K, B, L-1+T, D]
    # Episode id of each slot of S: carried slots 0, step t = number of starts up to t.
    ep_new = episode_start.permute(1, 2, 0).to(torch.int32).cumsum(2)
    ep = torch.cat([ep_new.new_zeros(k, b, window - 1), ep_new], dim=2)
    exists = torch.cat([prev_valid, prev_valid.new_ones(k, b, t_len)], dim=2)
    if t_len == 1:
        valid = (exists & (ep == ep_new)).unsqueeze(2)  # rollout step: S is the one window
    else:
        valid = exists.unfold(2, window, 1) & (ep.unfold(2, window, 1) == ep_new.unsqueeze(-1))
        valid = valid.contiguous()  # ops on overlapping views may pick a permuted layout
    last_valid = valid[:, :, -1, 1:]  # validity of the kept slots relative to the last step
    kept = seq[:, :, seq.shape[2] - (window - 1) :] * last_valid.unsqueeze(-1)
    new_state = {"window": kept.reshape(k, b, (window - 1) * d), "valid": last_valid.to(torch.float32)}
    return seq, valid, new_state


def unfold_windows(
    x: Tensor, state: State, episode_start: Tensor, window: int
) -> tuple[Tensor, Tensor, State]:
    """Cut one length-``window`` window per step from the carried prefix and ``x``.

    Arguments as in :func:`window_sequence`. Returns ``tokens [K, B, T, L, D]`` (invalid rows zeroed),
    ``valid [K, B, T, L]`` bool and the new state of :func:`window_sequence`.
    """
    seq, valid, new_state = window_sequence(x, state, episode_start, window)
    tokens = seq.unfold(2, window, 1).transpose(-1, -2) * valid.unsqueeze(-1)
    return tokens, valid, new_state


def window_views(seq_features: Tensor, window: int) -> Tensor:
    """Per-observation features ``[K, B, S, F]`` -> the windows' rows ``[K, B, S - L + 1, L, F]`` (a view)."""
    return seq_features.unfold(2, window, 1).transpose(-1, -2)


def fold_mask(key_valid: Tensor | None) -> Tensor | None:
    """Key validity ``[K, N, L]`` -> SDPA bool mask ``[K*N, 1, 1, L]`` (True = attend); None if all valid.

    Whether all are valid is read on the CPU only: on a GPU the read would wait for the device every
    forward, and an all-True mask gives the same attention.
    """
    if key_valid is None or (key_valid.device.type == "cpu" and bool(key_valid.all())):
        return None
    return key_valid.reshape(-1, 1, 1, key_valid.shape[-1])


# ---------------------------------------------------------------- attention layers


def attention_with_dropout(qkv: Tensor, heads: int, key_valid: Tensor | None, drop: Dropout) -> Tensor:
    """Multi-head ``softmax(q k^T / sqrt(d_h)) v`` with inverted dropout on the attention weights.

    ``qkv [B, L, 3 dim]`` (q | k | v, each in contiguous head chunks), ``key_valid``: bool ``[B, L]``
    (True = attend) or None; returns the heads side by side, ``[B, L, dim]``. The same function as
    ``F.scaled_dot_product_attention(..., dropout_p=p)``, which on CPU takes its unfused path with dropout
    anyway. Written out per head on strided views of ``qkv`` (no head-major copies of q, k and v), with the
    key mask as an additive bias of the score matmul and the dropout mask from :func:`dropout_mask`.
    """
    b, length, width = qkv.shape
    dh = width // (3 * heads)
    parts = qkv.split(dh, dim=-1)  # one backward concatenation, not a zero-filled gradient per slice
    bias = None
    if key_valid is not None:  # every row keeps its own step, so no row is all -inf
        bias = torch.zeros(b, 1, length, dtype=qkv.dtype, device=qkv.device)
        bias.masked_fill_(~key_valid.view(b, 1, length), float("-inf"))
    outs = []
    for i in range(heads):
        q, k, v = parts[i], parts[heads + i], parts[2 * heads + i]
        if bias is None:
            scores = torch.bmm(q, k.transpose(1, 2)).mul_(dh**-0.5)
        else:
            scores = torch.baddbmm(bias, q, k.transpose(1, 2), alpha=dh**-0.5)
        weights = torch.softmax(scores, dim=-1)
        outs.append(torch.bmm(drop(weights), v))
    return torch.cat(outs, dim=-1)


class _FeedForward(torch.autograd.Function):
    """``b2 + scale * (relu(x W1 + b1) * keep) W2`` (``keep`` a 0/1 mask, or None for no dropout) that keeps
    only ``x`` and the masked activations ``y`` for backward.

    ``relu`` and the mask apply in place on the first matmul's output (no second wide tensor), and ``y > 0``
    exactly where both pass the gradient, so neither the pre-activation nor the mask is stored. The dropout
    scale ``1 / (1 - p)`` goes into the second matmul (``alpha``) and, in backward, onto the narrow incoming
    gradient instead of the wide activations. ``x [K, M, D]``, ``w1 [K, D, F]``, ``b1 [K, F]``, ``keep
    [K, M, F]``, ``w2 [K, F, D]``, ``b2 [K, D]``.
    """

    @staticmethod
    def forward(ctx, x: Tensor, w1: Tensor, b1: Tensor, w2: Tensor, b2: Tensor, keep: Tensor | None,  # noqa: D102
                scale: float) -> Tensor:
        y = torch.baddbmm(b1.unsqueeze(1), x, w1).clamp_min_(0.0)
        if keep is not None:
            y.mul_(keep)
        ctx.save_for_backward(x, w1, y, w2)
        ctx.scale = scale
        # Under autocast (bf16) the matmuls above ran in the autocast dtype; the backward's do too.
        device = x.device.type
        ctx.autocast = ((device, torch.get_autocast_dtype(device), torch.is_autocast_enabled(device))
                        if torch.amp.is_autocast_available(device) else None)
        return torch.baddbmm(b2.unsqueeze(1), y, w2, alpha=scale)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor) -> tuple[Tensor | None, ...]:  # noqa: D102
        x, w1, y, w2 = ctx.saved_tensors
        with (contextlib.nullcontext() if ctx.autocast is None
              else torch.autocast(ctx.autocast[0], dtype=ctx.autocast[1], enabled=ctx.autocast[2],
                                  cache_enabled=False)):  # no stale weight copies (devices.encoder_autocast)
            scaled = grad * ctx.scale if ctx.scale != 1.0 else grad
            d_a = torch.ops.aten.threshold_backward(torch.bmm(scaled, w2.transpose(1, 2)).to(y.dtype), y, 0)
            needs = ctx.needs_input_grad
            d_x = torch.bmm(d_a, w1.transpose(1, 2)) if needs[0] else None
            d_w1 = torch.bmm(x.transpose(1, 2), d_a) if needs[1] else None
            d_b1 = d_a.sum(1) if needs[2] else None
            d_w2 = torch.bmm(y.transpose(1, 2), scaled) if needs[3] else None
            d_b2 = grad.sum(1) if needs[4] else None
        return d_x, d_w1, d_b1, d_w2, d_b2, None, None


class EnsembleMultiheadAttention(nn.Module):
    """Multi-head attention with per-seed projections, initialized like ``nn.MultiheadAttention``.

    ``in_proj`` (``dim -> 3 dim``, q|k|v, each split into contiguous head chunks): xavier-uniform weight,
    zero bias; ``out_proj``: ``U(+-1/sqrt(dim))`` weight, zero bias. Input ``[K, N, L, dim]``.
    """

    def __init__(self, seed_init: SeedInit, dim: int, num_heads: int, dropout: float = 0.0):
        super().__init__()
        if dim % num_heads != 0:
            raise ValueError(f"hidden_size {dim} must be divisible by num_heads {num_heads}")
        self.dim = dim
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.drop = Dropout(dropout)
        self.in_proj = EnsembleLinear(seed_init, dim, 3 * dim, weight_init=xavier_uniform())
        self.out_proj = EnsembleLinear(seed_init, dim, dim, weight_init=torch_default_linear(dim),
                                       bias_init=constant(0.0))

    fp32_core = False
    """Under autocast, compute the attention itself (scores, softmax, weighted sum, and their backward) in
    fp32 from the projected q, k, v; the projections stay under autocast. Set by the encoder that owns it."""

    def forward(self, x: Tensor, mask: Tensor | None = None, qkv: Tensor | None = None) -> Tensor:
        """Self-attention over axis -2 of ``x [K, N, L, dim]``; ``mask``: SDPA bool mask (True = attend)
        of shape ``[K*N, 1, 1, L]`` (from :func:`fold_mask`). ``qkv``: ``in_proj(x)`` when the caller has it
        already (``[K, N, L, 3 dim]``)."""
        k, n, length, _ = x.shape
        if qkv is None:
            qkv = self.in_proj(x)
        if self.fp32_core:  # autocast off, or it would cast q, k, v back to bf16 for SDPA and the bmm's
            with autocast_off(qkv.device.type):
                out = self._attend(qkv.float(), mask, k, n, length)
        else:
            out = self._attend(qkv, mask, k, n, length)
        return self.out_proj(out)

    def _attend(self, qkv: Tensor, mask: Tensor | None, k: int, n: int, length: int) -> Tensor:
        """The heads' attention of ``qkv [K, N, L, 3 dim]``, side by side: ``[K, N, L, dim]``."""
        if self.drop.active:
            key_valid = None if mask is None else mask.view(k * n, length)
            out = attention_with_dropout(qkv.reshape(k * n, length, 3 * self.dim), self.num_heads, key_valid,
                                         self.drop)
            return out.view(k, n, length, self.dim)
        q, key, value = qkv.reshape(k * n, length, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, key, value, attn_mask=mask)
        return out.transpose(1, 2).reshape(k, n, length, self.dim)


class EnsembleTransformerEncoderLayer(nn.Module):
    """``nn.TransformerEncoderLayer`` (ReLU, batch-first) with per-seed weights and the same init.

    Post-LN (``norm_first=False``, PyTorch's default): ``x = LN1(x + drop(SA(x)))``,
    ``x = LN2(x + drop(W2 drop(relu(W1 x))))``. Pre-LN with ``norm_first=True``. Dropout acts on the
    attention weights, inside the feed-forward and on both residual branches, in train mode only.
    """

    def __init__(self, seed_init: SeedInit, dim: int, num_heads: int, ff_size: int, dropout: float,
                 norm_first: bool = False):
        super().__init__()
        self.norm_first = norm_first
        self.self_attn = EnsembleMultiheadAttention(seed_init, dim, num_heads, dropout)
        self.linear1 = EnsembleLinear(seed_init, dim, ff_size, weight_init=torch_default_linear(dim),
                                      bias_init=torch_default_linear(dim))
        self.linear2 = EnsembleLinear(seed_init, ff_size, dim, weight_init=torch_default_linear(ff_size),
                                      bias_init=torch_default_linear(ff_size))
        self.norm1 = EnsembleLayerNorm(seed_init, dim)
        self.norm2 = EnsembleLayerNorm(seed_init, dim)
        self.drop = Dropout(dropout)

    def _ff(self, x: Tensor) -> Tensor:
        k, width = x.shape[0], x.shape[-1]
        flat = x.reshape(k, -1, width)
        keep, scale = None, 1.0
        if self.drop.active:
            p = self.drop.p
            keep = dropout_mask((k, flat.shape[1], self.linear1.out_features), p, x.device, keep_value=1.0)
            scale = 1.0 / (1.0 - p)
        out = _FeedForward.apply(flat, self.linear1.weight, self.linear1.bias, self.linear2.weight,
                                 self.linear2.bias, keep, scale)
        return out.view(x.shape)

    def _residual(self, x: Tensor, branch: Tensor) -> Tensor:
        """``x + drop(branch)``, as one ``addcmul`` when dropping."""
        if not self.drop.active:
            return x + branch
        return torch.addcmul(x, branch, self.drop.mask(branch))

    def forward(self, x: Tensor, mask: Tensor | None = None, qkv: Tensor | None = None) -> Tensor:
        """``x [K, N, L, dim]``; ``mask`` as in :meth:`EnsembleMultiheadAttention.forward`; ``qkv``: the
        attention's input projection if already computed (of ``x``, or of ``norm1(x)`` for pre-LN)."""
        if self.norm_first:
            x = self._residual(x, self.self_attn(self.norm1(x), mask, qkv))
            return self._residual(x, self._ff(self.norm2(x)))
        x = self.norm1(self._residual(x, self.self_attn(x, mask, qkv)))
        return self.norm2(self._residual(x, self._ff(x)))
