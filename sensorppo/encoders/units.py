"""UniTS (Gao et al. 2024) over a window of recent observations, with time key-padding masks.

Each sensor is a variable with its own token sequence ``[prompts (P); data (L); CLS]``. Blocks mix
tokens in time (per variable), across variables (pooled queries/keys) and through a DynamicLinear MLP;
a CLS cross-attention head gives one feature per variable, pooled to ``hidden_size``.
See docs/encoders/units.md for the equations, the masking and every choice.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sensorppo.encoders._window import fold_mask, sinusoid_table, unfold_windows, window_initial_state
from sensorppo.encoders.base import Encoder, State, WindowConfig, default, register_encoder
from sensorppo.nn.dropout import Dropout, dropout_shift, replayable_checkpoint
from sensorppo.nn.ensemble import (
    EnsembleLayerNorm,
    EnsembleLinear,
    SeedInit,
    normal,
    seed_view,
    torch_default_linear,
)

INSTANCE_NORMS = ("none", "masked", "detached")
POOLS = ("flatten", "mean")
HEAD_HEADS = 8  # the CLS head's cross-attention heads, fixed in UniTS
CHUNK_TOKENS = 16384
"""Tokens (windows x variables x tokens per variable, all seeds together) per chunk of windows in a pass."""


def _linear(seed_init: SeedInit, i: int, o: int, bias: bool = True) -> EnsembleLinear:
    """Per-seed linear with PyTorch's default init (UniTS applies no custom init)."""
    return EnsembleLinear(seed_init, i, o, bias=bias, weight_init=torch_default_linear(i),
                          bias_init=torch_default_linear(i))


def _heads(x: Tensor, heads: int) -> Tensor:
    """``[K, N, V, T, D] -> [K*N*V, heads, T, D/heads]``."""
    t, d = x.shape[-2:]
    return x.reshape(-1, t, heads, d // heads).transpose(1, 2)


class _Gate(nn.Module):
    """``G(u) = sigmoid(w^T u + b) * u`` (UniTS ``GateLayer``)."""

    def __init__(self, seed_init: SeedInit, dim: int):
        super().__init__()
        self.lin = _linear(seed_init, dim, 1)

    def forward(self, u: Tensor) -> Tensor:
        return torch.sigmoid(self.lin(u)) * u


class _SeqAttention(nn.Module):
    """Self-attention over the tokens of each variable separately, key-masked on invalid time tokens."""

    def __init__(self, seed_init: SeedInit, dim: int, heads: int, dropout: float):
        super().__init__()
        self.heads = heads
        self.qkv = _linear(seed_init, dim, 3 * dim, bias=False)
        self.proj = _linear(seed_init, dim, dim)
        self.drop = Dropout(dropout)

    def forward(self, u: Tensor, mask: Tensor | None) -> Tensor:
        q, k, v = self.qkv(u).chunk(3, dim=-1)
        h = self.heads
        out = F.scaled_dot_product_attention(_heads(q, h), _heads(k, h), _heads(v, h), attn_mask=mask)
        return self.drop(self.proj(out.transpose(1, 2).reshape(u.shape)))


class _VarAttention(nn.Module):
    """Attention across variables: per head, ``softmax(mean_t q mean_t k^T / sqrt(d_h))`` mixes the
    variables' whole token sequences; the means run over valid tokens (prompts and CLS always valid)."""

    def __init__(self, seed_init: SeedInit, dim: int, heads: int, dropout: float):
        super().__init__()
        self.heads = heads
        self.qkv = _linear(seed_init, dim, 3 * dim, bias=False)
        self.proj = _linear(seed_init, dim, dim)
        self.drop = Dropout(dropout)

    def forward(self, u: Tensor, tok_weight: Tensor) -> Tensor:
        """``u [K, N, V, T, D]``; ``tok_weight [K, N, 1, T, 1]`` float 0/1 token validity."""
        k_, n, v_, t, d = u.shape
        h, dh = self.heads, d // self.heads
        w = self.qkv.weight  # [K, D, 3D], columns q | k | v
        # The projections have no bias, so mean_t(q_t) = W_q^T mean_t(u_t): pool first, project V vectors.
        u_mean = (u * tok_weight).sum(3) / tok_weight.sum(3)  # [K, N, V, D]
        qk = torch.bmm(u_mean.reshape(k_, n * v_, d), w[..., : 2 * d]).view(k_ * n, v_, 2, h, dh)
        q, k = qk.permute(2, 0, 3, 1, 4)  # [K*N, h, V, dh]
        val = torch.bmm(u.reshape(k_, -1, d), w[..., 2 * d :]).view(k_ * n, v_, t, h, dh)
        val = val.permute(0, 3, 1, 2, 4).reshape(k_ * n, h, v_, t * dh)
        out = F.scaled_dot_product_attention(q, k, val, scale=dh**-0.5)
        out = out.view(k_, n, h, v_, t, dh).permute(0, 1, 3, 4, 2, 5).reshape(u.shape)
        return self.drop(self.proj(out))


class _DynamicMlp(nn.Module):
    """UniTS ``DynamicLinearMlp``: Conv1d(k=3) over tokens, DynamicLinear token mixing on half the
    channels, GELU, Linear back to ``dim``. Masked token columns are zeroed before the conv and before the
    token mixing so that invalid tokens never reach valid ones."""

    def __init__(self, seed_init: SeedInit, dim: int, hidden: int, prompts: int, window: int, dropout: float):
        super().__init__()
        self.prompts, self.window, self.hidden = prompts, window, hidden
        # The kernel-3 conv over tokens, as one linear map of [u_{t-1}, u_t, u_{t+1}].
        self.conv = _linear(seed_init, 3 * dim, hidden)
        quarter = hidden // 4
        bound = torch_default_linear(quarter)
        # DynamicLinear weights at their stored size; resized to the token counts in token_mixer().
        self.seq_w = seed_init.param((quarter, quarter), bound)
        self.seq_b = seed_init.param((quarter,), bound)
        self.prompt_w = seed_init.param((prompts, quarter), bound)
        self.prompt_b = seed_init.param((prompts,), bound)
        self.fc2 = _linear(seed_init, hidden, dim)
        self.drop = Dropout(dropout)

    def token_mixer(self) -> tuple[Tensor, Tensor]:
        """The ``[K, T, T]`` token-mixing matrix and ``[K, T]`` bias of DynamicLinear, CLS passed through."""
        p, length = self.prompts, self.window

        def resize(w: Tensor, rows: int, cols: int) -> Tensor:
            if w.shape[-2:] == (rows, cols):
                return w
            out = F.interpolate(w.unsqueeze(1), size=(rows, cols), mode="bilinear", align_corners=False)
            return out.squeeze(1)

        seq = torch.cat([resize(self.seq_w[..., :p], length, p), resize(self.seq_w[..., p:], length, length)],
                        -1)
        prm = torch.cat([resize(self.prompt_w[..., :p], p, p), resize(self.prompt_w[..., p:], p, length)], -1)
        seq_b = resize(self.seq_b.unsqueeze(1), 1, length).squeeze(1)
        k = seq.shape[0]
        t = p + length + 1
        mix = torch.zeros(k, t, t, dtype=seq.dtype, device=seq.device)
        mix[:, :p, : p + length] = prm
        mix[:, p : p + length, : p + length] = seq
        mix[:, -1, -1] = 1.0
        bias = torch.cat([self.prompt_b, seq_b, seq_b.new_zeros(k, 1)], -1)
        return mix, bias

    def forward(self, u: Tensor, tok_weight: Tensor) -> Tensor:
        """``u [K, N, V, T, D]`` (LN output); ``tok_weight [K, N, 1, T, 1]`` float 0/1 token validity."""
        k, n, v, t, d = u.shape
        u = u * tok_weight
        padded = F.pad(u, (0, 0, 1, 1))
        taps = torch.cat([padded[..., :-2, :], u, padded[..., 2:, :]], -1).view(k, -1, 3 * d)
        half = self.hidden // 2
        w, b = self.conv.weight, self.conv.bias
        # One GEMM per half of the conv output rather than slicing one wide result: the backward of a
        # slice zero-fills and copies a full-width gradient, and the mixed half comes out contiguous.
        h_mix = torch.baddbmm(b[:, None, :half], taps, w[..., :half]).view(k, n, v, t, half)
        h_pass = torch.baddbmm(b[:, None, half:], taps, w[..., half:])
        mix, bias = self.token_mixer()
        # Zeroing the masked conv columns before the token mixing = zeroing those columns of the mixing
        # matrix (per window, [K, N, T, T], broadcast over variables); the other half needs no zeroing.
        mix = mix.unsqueeze(1) * tok_weight.view(k, n, 1, t)
        mixed = torch.matmul(mix.unsqueeze(2), h_mix).add_(bias.view(k, 1, 1, t, 1))
        # GELU, dropout and fc2 on the two halves separately (no concatenated copy of the wide activation).
        # Dropout shifts the dropped pre-activations far left (GELU 0, slope 0 there), so no mask is kept for
        # backward; its 1 / (1 - p) scales the fc2 matmul.
        mixed = mixed.view(k, -1, half)
        scale = 1.0
        if self.drop.active:
            p = self.drop.p
            mixed = mixed + dropout_shift(mixed.shape, p, mixed.device).to(mixed.dtype)
            h_pass = h_pass + dropout_shift(h_pass.shape, p, h_pass.device).to(h_pass.dtype)
            scale = 1.0 / (1.0 - p)
        w2 = self.fc2.weight
        out = torch.baddbmm(self.fc2.bias.unsqueeze(1), F.gelu(mixed), w2[:, :half], alpha=scale)
        out = torch.baddbmm(out, F.gelu(h_pass), w2[:, half:], alpha=scale)
        return self.drop(out.view(u.shape))


class _Block(nn.Module):
    """UniTS ``BasicBlock``: gated pre-LN residuals around SeqAttn, VarAttn and the DynamicLinear MLP."""

    def __init__(self, seed_init: SeedInit, dim: int, heads: int, ff: int, prompts: int, window: int,
                 dropout: float):
        super().__init__()
        self.norm_seq, self.norm_var, self.norm_mlp = (EnsembleLayerNorm(seed_init, dim) for _ in range(3))
        self.seq = _SeqAttention(seed_init, dim, heads, dropout)
        self.gate_seq = _Gate(seed_init, dim)
        self.var = _VarAttention(seed_init, dim, heads, dropout)
        self.gate_var = _Gate(seed_init, dim)
        self.mlp = _DynamicMlp(seed_init, dim, ff, prompts, window, dropout)
        self.gate_mlp = _Gate(seed_init, dim)

    def forward(self, z: Tensor, mask: Tensor | None, tok_weight: Tensor) -> Tensor:
        z = z + self.gate_seq(self.seq(self.norm_seq(z), mask))
        z = z + self.gate_var(self.var(self.norm_var(z), tok_weight))
        return z + self.gate_mlp(self.mlp(self.norm_mlp(z), tok_weight))


class _ClsHead(nn.Module):
    """UniTS ``CLSHead`` (``return_feature=True``): cross-attention from each variable's CLS token to its
    valid tokens, then a gated pre-LN MLP; one feature ``[K, N, V, D]`` per variable."""

    def __init__(self, seed_init: SeedInit, dim: int, dropout: float):
        super().__init__()
        self.proj_in = _linear(seed_init, dim, dim)
        self.q = _linear(seed_init, dim, dim, bias=False)
        self.kv = _linear(seed_init, dim, 2 * dim, bias=False)
        self.proj = _linear(seed_init, dim, dim)
        self.norm = EnsembleLayerNorm(seed_init, dim)
        self.fc1 = _linear(seed_init, dim, 8 * dim)
        self.fc2 = _linear(seed_init, 8 * dim, dim)
        self.gate = _Gate(seed_init, dim)
        self.drop = Dropout(dropout)

    def forward(self, z: Tensor, mask: Tensor | None) -> Tensor:
        z = self.proj_in(z)
        keys, values = self.kv(z).chunk(2, dim=-1)
        q = _heads(self.q(z[..., -1:, :]), HEAD_HEADS)
        keys, values = _heads(keys, HEAD_HEADS), _heads(values, HEAD_HEADS)
        c = F.scaled_dot_product_attention(q, keys, values, attn_mask=mask)
        c = self.proj(c.transpose(1, 2).reshape(z.shape[:-2] + (z.shape[-1],)))
        mlp = self.drop(self.fc2(self.drop(F.gelu(self.fc1(self.norm(c))))))
        return c + self.gate(mlp)


@dataclass(frozen=True)
class UnitsConfig(WindowConfig):
    """The UniTS encoder's knobs."""

    prompt_tokens: int = 6
    """UniTS learnable prompt tokens per variable."""
    units_instance_norm: str = "none"
    """UniTS per-window instance norm: none | masked | detached (see docs/encoders/units.md)."""
    units_has_mask: bool = True
    """UniTS: the input is [features; mask] (set from the run's append_mask); False: no mask half."""
    units_mask_as_channel: bool = True
    """UniTS: one variable per sensor with a (value, mask) 2-channel patch; False: every input column is a variable."""
    units_pool: str = "flatten"
    """UniTS output: flatten (learned projection of the V*D per-variable features) | mean."""
    units_checkpoint_windows: int = 0
    """UniTS: if > 0, training passes recompute activations in backward, this many windows per seed at a time
    (memory ~ K*c windows, about +30% time); 0 = keep them."""


class UnitsEncoder(Encoder):
    """UniTS over the window of the last ``L`` observations; ``out_dim = hidden_size``.

    Settings: hidden_size (d_model), num_layers (default 2), num_heads, ff_size (DynamicLinear-MLP width,
    default 8 x hidden as in UniTS), dropout (default 0.1), window, prompt_tokens, units_instance_norm,
    ``units_has_mask`` (True: the input is [features; mask]),
    ``units_mask_as_channel`` (True: one variable per sensor with a 2-channel (value, mask) embedding),
    ``units_pool`` ("flatten": learned projection of the V x D features; "mean": mean over variables),
    ``units_checkpoint_windows`` (0: keep activations for backward; n > 0: recompute them in backward,
    n windows per seed at a time).
    """

    stateless = False
    needs_burn_in = False

    def __init__(self, seed_init: SeedInit, in_dim: int, cfg: UnitsConfig):
        super().__init__()
        dim = cfg.hidden_size
        self.k, self.in_dim, self.window, self.prompts = seed_init.k, in_dim, cfg.window, cfg.prompt_tokens
        self.has_mask = bool(cfg.units_has_mask)
        self.mask_as_channel = bool(cfg.units_mask_as_channel) and self.has_mask
        self.pool = cfg.units_pool
        self.checkpoint_windows = int(cfg.units_checkpoint_windows)
        self.norm_mode = cfg.units_instance_norm
        ff = default(cfg.ff_size, 8 * dim)
        dropout = default(cfg.dropout, 0.1)
        layers = default(cfg.num_layers, 2)
        _validate(in_dim, cfg, dim, ff, dropout, layers, self.has_mask, self.pool, self.checkpoint_windows)
        self.n_values = in_dim // 2 if self.has_mask else in_dim
        self.n_vars = self.n_values if self.mask_as_channel else in_dim
        channels = 2 if self.mask_as_channel else 1
        self.embed = _linear(seed_init, channels, dim, bias=False)
        self.pos = seed_init.param((cfg.window, dim), _sinusoid_init)
        self.prompt = seed_init.param((self.n_vars, cfg.prompt_tokens, dim), normal(0.0, 0.02))
        self.cls = seed_init.param((self.n_vars, 1, dim), normal(0.0, 0.02))
        self.embed_drop = Dropout(dropout)
        self.blocks = nn.ModuleList(
            _Block(seed_init, dim, cfg.num_heads, ff, cfg.prompt_tokens, cfg.window, dropout)
            for _ in range(layers)
        )
        self.head = _ClsHead(seed_init, dim, dropout)
        self.out_proj = _linear(seed_init, self.n_vars * dim, dim) if self.pool == "flatten" else None
        self.out_dim = dim

    def initial_state(self, batch: int) -> State:
        return window_initial_state(self.k, batch, self.window, self.in_dim)

    def forward(self, x: Tensor, state: State, episode_start: Tensor) -> tuple[Tensor, State]:
        if x.shape[-1] != self.in_dim:
            raise ValueError(f"units expects {self.in_dim} input features, got {x.shape[-1]}")
        tokens, valid, new_state = unfold_windows(x, state, episode_start, self.window)
        t_len, k, b, _ = x.shape
        n = b * t_len
        windows = tokens.reshape(k, n, self.window, self.in_dim)
        feats = self.encode_windows(windows, valid.reshape(k, n, self.window))
        return feats.view(k, b, t_len, -1).permute(2, 0, 1, 3), new_state

    def encode_windows(self, tokens: Tensor, valid: Tensor) -> Tensor:
        """Windows ``[K, N, L, in_dim]`` (invalid rows zeroed), validity ``[K, N, L]`` -> ``[K, N, H]``.

        Windows are independent, so they go through in chunks of windows without changing the function:
        chunks of about :data:`CHUNK_TOKENS` tokens (all seeds together) by default, which keeps each
        chunk's working set near the cache sizes (a K = 8 training minibatch in one piece took 1.4-1.7x the
        CPU time of chunks of 8 windows per seed; its peak resident memory was about a fifth lower, the
        allocator's share). With ``units_checkpoint_windows = c > 0`` and gradients enabled, chunks of ``c``
        windows per seed do not keep their activations but recompute them in backward (the dropout streams
        are replayed, so the masks match).
        """
        k, n = tokens.shape[:2]
        if self.checkpoint_windows > 0 and torch.is_grad_enabled():
            chunk = self.checkpoint_windows
            if chunk >= n:
                return self._encode(tokens, valid)
            parts = [replayable_checkpoint(self._encode, tokens[:, i : i + chunk], valid[:, i : i + chunk])
                     for i in range(0, n, chunk)]
            return torch.cat(parts, 1)
        chunk = max(1, CHUNK_TOKENS // (k * self.n_vars * (self.prompts + self.window + 1)))
        if chunk >= n or tokens.device.type != "cpu":  # the chunks fit CPU caches; a GPU wants one launch
            return self._encode(tokens, valid)
        return torch.cat([self._encode(tokens[:, i : i + chunk], valid[:, i : i + chunk])
                          for i in range(0, n, chunk)], 1)

    def _encode(self, tokens: Tensor, valid: Tensor) -> Tensor:
        k, n = tokens.shape[:2]
        z = self.tokenize(tokens, valid)
        tok_valid = torch.cat([valid.new_ones(k, n, self.prompts), valid, valid.new_ones(k, n, 1)], -1)
        tok_weight = tok_valid.to(z.dtype).view(k, n, 1, -1, 1)
        # Key mask for per-variable attention, [K*N*V, 1, 1, T] with True = attend (None when all valid).
        mask = fold_mask(tok_valid.unsqueeze(2).expand(k, n, self.n_vars, tok_valid.shape[-1]))
        for block in self.blocks:
            z = block(z, mask, tok_weight)
        per_var = self.head(z, mask)  # [K, N, V, D]
        if self.out_proj is None:
            return per_var.mean(2)
        return self.out_proj(per_var.reshape(k, n, -1))

    def tokenize(self, tokens: Tensor, valid: Tensor) -> Tensor:
        """Window -> ``Z [K, N, V, P + L + 1, D]`` = [prompts; embedded data + positions; CLS]."""
        k, n = tokens.shape[:2]
        values = tokens[..., : self.n_values]
        ok = tokens[..., self.n_values :] if self.has_mask else None
        if self.norm_mode != "none":
            values = self._instance_norm(values, valid, ok)
        if self.mask_as_channel:
            series = torch.stack([values, ok], -1).transpose(2, 3)  # [K, N, V, L, 2]
        else:
            full = values if ok is None else torch.cat([values, ok], -1)
            series = full.transpose(2, 3).unsqueeze(-1)  # [K, N, V, L, 1]
        data = self.embed_drop(self.embed(series)) + seed_view(self.pos, series)
        prompt = self.prompt.unsqueeze(1).expand(k, n, -1, -1, -1)
        cls = self.cls.unsqueeze(1).expand(k, n, -1, -1, -1)
        return torch.cat([prompt, data, cls], dim=3)

    def _instance_norm(self, values: Tensor, valid: Tensor, ok: Tensor | None) -> Tensor:
        """Per-window, per-variable standardization over the valid (and working) entries, re-zeroed after."""
        w = valid.unsqueeze(-1).to(values.dtype)
        if ok is not None:
            w = w * ok
        count = w.sum(2, keepdim=True).clamp(min=1.0)
        mean = ((values * w).sum(2, keepdim=True) / count).detach()
        std = torch.sqrt(((values - mean).pow(2) * w).sum(2, keepdim=True) / count + 1e-5)
        if self.norm_mode == "detached":
            std = std.detach()
        return (values - mean) / std * w


def _sinusoid_init(t: Tensor, g: torch.Generator) -> None:
    # LearnablePositionalEmbedding: trainable, initialized with the fixed sinusoid (no randomness).
    t.copy_(sinusoid_table(t.shape[0], t.shape[1]))


def _validate(in_dim: int, cfg: UnitsConfig, dim: int, ff: int, dropout: float, layers: int, has_mask: bool,
              pool: str, checkpoint_windows: int) -> None:
    if in_dim < 1:
        raise ValueError(f"units in_dim must be >= 1, got {in_dim}")
    if has_mask and in_dim % 2 != 0:
        raise ValueError(
            f"units expects [features; mask] (even in_dim) unless units_has_mask=False, got {in_dim}"
        )
    if cfg.window < 1:
        raise ValueError(f"window must be >= 1, got {cfg.window}")
    if cfg.num_heads < 1 or dim % cfg.num_heads != 0:
        raise ValueError(f"hidden_size {dim} must be divisible by num_heads {cfg.num_heads} (>= 1)")
    if dim % HEAD_HEADS != 0:
        raise ValueError(f"units hidden_size must be divisible by {HEAD_HEADS} (CLS-head heads), got {dim}")
    if cfg.prompt_tokens < 1:
        raise ValueError(f"units prompt_tokens must be >= 1, got {cfg.prompt_tokens}")
    if ff % 4 != 0 or ff // 4 <= cfg.prompt_tokens:
        raise ValueError(f"units ff_size must be a multiple of 4 with ff_size/4 > prompt_tokens "
                         f"({cfg.prompt_tokens}), got {ff}")
    if layers < 1:
        raise ValueError(f"units num_layers must be >= 1, got {layers}")
    if not 0.0 <= dropout < 1.0:
        raise ValueError(f"dropout must be in [0, 1), got {dropout}")
    if cfg.units_instance_norm not in INSTANCE_NORMS:
        raise ValueError(
            f"units_instance_norm must be one of {INSTANCE_NORMS}, got {cfg.units_instance_norm!r}"
        )
    if pool not in POOLS:
        raise ValueError(f"units_pool must be one of {POOLS}, got {pool!r}")
    if checkpoint_windows < 0:
        raise ValueError(f"units_checkpoint_windows must be >= 0 (0 = off), got {checkpoint_windows}")


register_encoder("units", config=UnitsConfig)(UnitsEncoder)
