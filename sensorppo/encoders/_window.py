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
``F.scaled_dot_product_attention``, whose bool masks mean True = attend.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sensorppo.encoders.base import State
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


def unfold_windows(
    x: Tensor, state: State, episode_start: Tensor, window: int
) -> tuple[Tensor, Tensor, State]:
    """Cut one length-``window`` window per step from the carried prefix and ``x``.

    Args:
        x: ``[T, K, B, D]`` new observations.
        state: ``{"window": [K, B, (L-1)*D], "valid": [K, B, L-1]}``.
        episode_start: ``[T, K, B]`` bool.
        window: ``L``.

    Returns:
        ``tokens [K, B, T, L, D]`` (invalid rows zeroed), ``valid [K, B, T, L]`` bool (slot ``L-1``
        always True, valid slots always a suffix), and the new state (the last ``L - 1`` observations,
        validity relative to the last step, invalid rows zeroed).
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
        # Rollout step: S is the window; no unfold needed.
        valid = (exists & (ep == ep_new)).unsqueeze(2)  # [K, B, 1, L]
        tokens = (seq * valid.squeeze(2).unsqueeze(-1)).unsqueeze(2)
    else:
        ep_win = ep.unfold(2, window, 1)  # [K, B, T, L]
        valid = exists.unfold(2, window, 1) & (ep_win == ep_new.unsqueeze(-1))
        tokens = seq.unfold(2, window, 1).transpose(-1, -2) * valid.unsqueeze(-1)
    last_valid = valid[:, :, -1, 1:]  # validity of the kept slots relative to the last step
    new_state = {
        "window": tokens[:, :, -1, 1:].reshape(k, b, (window - 1) * d),
        "valid": last_valid.to(torch.float32),
    }
    return tokens, valid, new_state


def fold_mask(key_valid: Tensor | None) -> Tensor | None:
    """Key validity ``[K, N, L]`` -> SDPA bool mask ``[K*N, 1, 1, L]`` (True = attend); None if all valid."""
    if key_valid is None or bool(key_valid.all()):
        return None
    return key_valid.reshape(-1, 1, 1, key_valid.shape[-1])


# ---------------------------------------------------------------- attention layers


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
        self.dropout = dropout
        self.in_proj = EnsembleLinear(seed_init, dim, 3 * dim, weight_init=xavier_uniform())
        self.out_proj = EnsembleLinear(seed_init, dim, dim, weight_init=torch_default_linear(dim),
                                       bias_init=constant(0.0))

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        """Self-attention over axis -2 of ``x [K, N, L, dim]``; ``mask``: SDPA bool mask (True = attend)
        broadcastable to ``[K*N, heads, L, L]`` (e.g. from :func:`fold_mask`)."""
        k, n, length, _ = x.shape
        qkv = self.in_proj(x).view(k * n, length, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(
            qkv[0], qkv[1], qkv[2], attn_mask=mask, dropout_p=self.dropout if self.training else 0.0
        )
        return self.out_proj(out.transpose(1, 2).reshape(k, n, length, self.dim))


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
        self.drop = nn.Dropout(dropout)

    def _ff(self, x: Tensor) -> Tensor:
        return self.drop(self.linear2(self.drop(torch.relu(self.linear1(x)))))

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        """``x [K, N, L, dim]``; ``mask`` as in :meth:`EnsembleMultiheadAttention.forward`."""
        if self.norm_first:
            x = x + self.drop(self.self_attn(self.norm1(x), mask))
            return x + self._ff(self.norm2(x))
        x = self.norm1(x + self.drop(self.self_attn(x, mask)))
        return self.norm2(x + self._ff(x))
