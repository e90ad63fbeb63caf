"""Transformer encoder with attention pooling over a window of recent observations (paper §4.1).

Per step ``t``: window ``X_t`` of the last ``L`` observations (invalid slots zeroed and key-masked),
``H = Enc(X_t W_in + b_in + P)``, ``alpha = softmax over valid slots of w^T h_j``,
``z_t = sum_j alpha_j h_j``.

A call with ``T`` steps computes ``T`` windows cut from the ``L - 1 + T`` observations of the carried prefix
and the new steps. Layer 1's input rows and its Q/K/V projections are affine in the observation, apart
from a per-slot constant: ``h_j = v_j (x W_in) + (b_in + P_j)`` and ``[q|k|v]_j = v_j (x W_in W_qkv) +
((b_in + P_j) W_qkv + b_qkv)`` (``v_j`` the 0/1 validity of slot ``j``), so the two matmuls run once per
observation, not once per window slot (``L`` times fewer rows), and each window gathers its rows. A
single step (``T = 1``, the rollout) has one window per stream and takes the per-window path.
See docs/encoders/transformer.md for every choice.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from sensorppo.devices import autocast_off
from sensorppo.encoders._window import (
    EnsembleTransformerEncoderLayer,
    fold_mask,
    sinusoid_table,
    window_initial_state,
    window_sequence,
    window_views,
)
from sensorppo.encoders.base import Encoder, State, WindowConfig, default, register_encoder
from sensorppo.nn.ensemble import EnsembleLinear, SeedInit, torch_default_linear

ALIGNMENTS = ("right", "left")
PRECISION_STAGES = ("input", "attention", "layers", "pool")
_NEG = -1e9  # finite fill for masked pooling scores (never -inf: no NaN even if misused)


@dataclass(frozen=True)
class TransformerConfig(WindowConfig):
    """The Transformer encoder's knobs."""

    transformer_align: str = "right"
    """Transformer window slot alignment: right ("now" is slot L-1) | left (valid tokens first, the paper's
    rolled buffer)."""
    transformer_fp32_stages: str = ""
    """Under --precision bf16, the Transformer stages computed in fp32 (comma-separated; empty: all under
    autocast): input (input projection + positional encoding), attention (each layer's attention itself:
    scores, softmax and weighted sum, from bf16 projections), layers (the encoder layers whole), pool (the
    attention pooling, whose output feeds the fp32 heads). No effect in fp32."""

    def check(self) -> None:
        super().check()
        stages = fp32_stage_set(self.transformer_fp32_stages)
        bad = sorted(stages - set(PRECISION_STAGES))
        if bad:
            raise ValueError(f"transformer_fp32_stages: unknown stage(s) {bad}; known: {', '.join(PRECISION_STAGES)}")


def fp32_stage_set(text: str) -> set[str]:
    """The stage names of a comma-separated ``transformer_fp32_stages`` value."""
    return {part.strip() for part in text.split(",") if part.strip()}


class TransformerEncoder(Encoder):
    """Windowed Transformer (post-LN encoder layers) + learned attention pooling; ``out_dim = hidden_size``.

    Settings read from ``cfg``: hidden_size, num_layers (default 2), num_heads, ff_size (default
    4 x hidden), dropout (default 0.1), window ``L``, and ``transformer_align`` (``"right"``: "now" is slot
    ``L-1``, the default; ``"left"``: valid tokens take positions ``0..n-1`` as in the paper's rolled buffer).
    """

    stateless = False
    needs_burn_in = False

    def __init__(self, seed_init: SeedInit, in_dim: int, cfg: TransformerConfig):
        super().__init__()
        hidden = cfg.hidden_size
        self.k = seed_init.k
        self.in_dim = in_dim
        self.window = cfg.window
        self.align = cfg.transformer_align
        dropout = default(cfg.dropout, 0.1)
        layers = default(cfg.num_layers, 2)
        _validate(in_dim, cfg.window, hidden, cfg.num_heads, layers, dropout, self.align)
        self.w_in = EnsembleLinear(seed_init, in_dim, hidden, weight_init=torch_default_linear(in_dim),
                                   bias_init=torch_default_linear(in_dim))
        # Each layer draws its own weights from the seed generators (no deep-copied identical layers).
        ff = default(cfg.ff_size, 4 * hidden)
        self.layers = nn.ModuleList(
            EnsembleTransformerEncoderLayer(seed_init, hidden, cfg.num_heads, ff, dropout)
            for _ in range(layers)
        )
        # Pooling score e_j = w^T h_j; its bias b is dropped because it cancels in the softmax.
        self.pool = seed_init.param((hidden,), torch_default_linear(hidden))
        self.register_buffer("pe", sinusoid_table(cfg.window, hidden), persistent=False)
        self.out_dim = hidden
        self.fp32_stages = frozenset(fp32_stage_set(cfg.transformer_fp32_stages))
        for layer in self.layers:
            layer.self_attn.fp32_core = "attention" in self.fp32_stages

    def _stage(self, name: str, device: torch.device) -> contextlib.AbstractContextManager:
        """Autocast switched off for a stage kept in fp32 (a no-op in fp32 runs and for the other stages)."""
        return autocast_off(device.type) if name in self.fp32_stages else contextlib.nullcontext()

    def _layer(self, layer: nn.Module, h: Tensor, mask: Tensor | None, qkv: Tensor | None = None) -> Tensor:
        if "layers" not in self.fp32_stages:
            return layer(h, mask, qkv)
        with autocast_off(h.device.type):
            return layer(h.float(), mask, None if qkv is None else qkv.float())

    def initial_state(self, batch: int) -> State:
        return window_initial_state(self.k, batch, self.window, self.in_dim)

    def forward(self, x: Tensor, state: State, episode_start: Tensor) -> tuple[Tensor, State]:
        if x.shape[-1] != self.in_dim:
            raise ValueError(f"transformer expects {self.in_dim} input features, got {x.shape[-1]}")
        seq, valid, new_state = window_sequence(x, state, episode_start, self.window)
        t_len, k, b, _ = x.shape
        n = b * t_len
        if t_len == 1:  # a rollout step: one window per stream, nothing shared between windows
            tokens = seq * valid.view(k, b, self.window, 1)
            valid = valid.reshape(k, n, self.window)
            h = self.encode_windows(tokens.view(k, n, self.window, self.in_dim), valid)
        else:
            h, qkv = self.first_layer_inputs(seq, valid)
            valid = valid.reshape(k, n, self.window)
            mask = fold_mask(valid)
            h = self._layer(self.layers[0], h, mask, qkv)
            for layer in self.layers[1:]:
                h = self._layer(layer, h, mask)
        with self._stage("pool", x.device):
            z = self.pool_windows(h.float() if "pool" in self.fp32_stages else h, valid)
        return z.view(k, b, t_len, -1).permute(2, 0, 1, 3), new_state

    def first_layer_inputs(self, seq: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
        """Layer 1's input rows ``[K, N, L, H]`` and their Q/K/V ``[K, N, L, 3H]`` for the windows of ``seq``.

        ``seq [K, B, S, D]`` and ``valid [K, B, T, L]`` as from :func:`window_sequence`. The same values as
        ``w_in(tokens) + positions`` and ``in_proj`` of that, with both matmuls done per observation.
        """
        k, b, s, d = seq.shape
        t, length = valid.shape[2], self.window
        proj = self.layers[0].self_attn.in_proj
        hidden = self.out_dim
        with self._stage("input", seq.device):
            a = torch.bmm(seq.reshape(k, b * s, d), self.w_in.weight)  # x W_in per observation
            slot_const = self.w_in.bias.unsqueeze(1) + self.pe  # [K, L, H]: b_in + P_j
        with self._stage("layers", seq.device):
            a_in = a.float() if "layers" in self.fp32_stages else a
            aq = torch.bmm(a_in, proj.weight).view(k, b, s, 3 * hidden)  # x W_in W_qkv
            slot_qkv = torch.baddbmm(proj.bias.unsqueeze(1), slot_const, proj.weight)  # [K, L, 3H]
        weight = valid.unsqueeze(-1).to(seq.dtype)  # [K, B, T, L, 1]
        if self.align == "right":
            shape = (k, 1, 1, length)
            const, const_qkv = slot_const.view(*shape, hidden), slot_qkv.view(*shape, 3 * hidden)
        else:  # per-window slot positions: gather the per-position constants
            idx = self.slot_index(valid.reshape(k, b * t, length)).view(k, b, t, length)
            seeds = torch.arange(k, device=idx.device).view(k, 1, 1, 1)
            const, const_qkv = slot_const[seeds, idx], slot_qkv[seeds, idx]
        # The validity factor goes first: its strides fix a row-major layout for the result (the window
        # views have equal strides along their step and slot axes).
        h = torch.addcmul(const, weight, window_views(a.view(k, b, s, hidden), length))
        qkv = torch.addcmul(const_qkv, weight, window_views(aq, length))
        return h.view(k, b * t, length, hidden), qkv.view(k, b * t, length, 3 * hidden)

    def encode_windows(self, tokens: Tensor, valid: Tensor) -> Tensor:
        """Windows ``[K, N, L, in_dim]`` (invalid rows zeroed), validity ``[K, N, L]`` -> ``[K, N, L, H]``.

        The per-window form of what :meth:`forward` computes (it reaches the same values through
        :meth:`first_layer_inputs`); for windows that were not cut from one sequence.
        """
        with self._stage("input", tokens.device):
            h = self.w_in(tokens) + self.positions(valid)
        mask = fold_mask(valid)
        for layer in self.layers:
            h = self._layer(layer, h, mask)
        return h

    def slot_index(self, valid: Tensor) -> Tensor:
        """Left alignment: the position of slot ``j`` is ``j - #invalid`` (clamped at 0), ``[K, N, L]``."""
        # Valid slots are a suffix, so shifting the positions equals rolling the tokens to the front.
        n_invalid = self.window - valid.sum(-1, keepdim=True)
        return (torch.arange(self.window, device=valid.device) - n_invalid).clamp(min=0)

    def positions(self, valid: Tensor) -> Tensor:
        """Sinusoid per slot: slot ``j`` for right alignment, ``j - #invalid`` for left alignment."""
        if self.align == "right":
            return self.pe
        return self.pe[self.slot_index(valid)]

    def pool_windows(self, h: Tensor, valid: Tensor) -> Tensor:
        """Attention pooling over valid slots: ``[K, N, L, H] -> [K, N, H]``."""
        scores = torch.einsum("knlh,kh->knl", h, self.pool).masked_fill(~valid, _NEG)
        alpha = torch.softmax(scores, dim=-1)
        return torch.einsum("knl,knlh->knh", alpha, h)


def _validate(
    in_dim: int, window: int, hidden: int, heads: int, layers: int, dropout: float, align: str
) -> None:
    if in_dim < 1:
        raise ValueError(f"transformer in_dim must be >= 1, got {in_dim}")
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    if heads < 1 or hidden % heads != 0:
        raise ValueError(f"hidden_size {hidden} must be divisible by num_heads {heads} (>= 1)")
    if layers < 1:
        raise ValueError(f"transformer num_layers must be >= 1, got {layers}")
    if not 0.0 <= dropout < 1.0:
        raise ValueError(f"dropout must be in [0, 1), got {dropout}")
    if align not in ALIGNMENTS:
        raise ValueError(f"transformer_align must be one of {ALIGNMENTS}, got {align!r}")


register_encoder("transformer", config=TransformerConfig)(TransformerEncoder)
