"""Transformer encoder with attention pooling over a window of recent observations (paper §4.1).

Per step ``t``: window ``X_t`` of the last ``L`` observations (invalid slots zeroed and key-masked),
``H = Enc(X_t W_in + b_in + P)``, ``alpha = softmax over valid slots of w^T h_j``,
``z_t = sum_j alpha_j h_j``.
See docs/encoders/transformer.md for every choice.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from sensorppo.encoders._window import (
    EnsembleTransformerEncoderLayer,
    fold_mask,
    sinusoid_table,
    unfold_windows,
    window_initial_state,
)
from sensorppo.encoders.base import Encoder, EncoderConfig, State, default, register_encoder
from sensorppo.nn.ensemble import EnsembleLinear, SeedInit, torch_default_linear

ALIGNMENTS = ("right", "left")
_NEG = -1e9  # finite fill for masked pooling scores (never -inf: no NaN even if misused)


class TransformerEncoder(Encoder):
    """Windowed Transformer (post-LN encoder layers) + learned attention pooling; ``out_dim = hidden_size``.

    Settings read from ``cfg``: hidden_size, num_layers (default 2), num_heads, ff_size (default
    4 x hidden), dropout (default 0.1), window ``L``, and ``transformer_align`` (``"right"``: "now" is slot
    ``L-1``, the default; ``"left"``: valid tokens take positions ``0..n-1`` as in the paper's rolled buffer).
    """

    stateless = False
    needs_burn_in = False

    def __init__(self, seed_init: SeedInit, in_dim: int, cfg: EncoderConfig):
        super().__init__()
        hidden = cfg.hidden_size
        self.k = seed_init.k
        self.in_dim = in_dim
        self.window = cfg.window
        self.align = getattr(cfg, "transformer_align", "right")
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

    def initial_state(self, batch: int) -> State:
        return window_initial_state(self.k, batch, self.window, self.in_dim)

    def forward(self, x: Tensor, state: State, episode_start: Tensor) -> tuple[Tensor, State]:
        if x.shape[-1] != self.in_dim:
            raise ValueError(f"transformer expects {self.in_dim} input features, got {x.shape[-1]}")
        tokens, valid, new_state = unfold_windows(x, state, episode_start, self.window)
        t_len, k, b, _ = x.shape
        n = b * t_len
        valid = valid.reshape(k, n, self.window)
        h = self.encode_windows(tokens.reshape(k, n, self.window, self.in_dim), valid)
        z = self.pool_windows(h, valid)
        return z.view(k, b, t_len, -1).permute(2, 0, 1, 3), new_state

    def encode_windows(self, tokens: Tensor, valid: Tensor) -> Tensor:
        """Windows ``[K, N, L, in_dim]`` (invalid rows zeroed), validity ``[K, N, L]`` -> ``[K, N, L, H]``."""
        h = self.w_in(tokens) + self.positions(valid)
        mask = fold_mask(valid)
        for layer in self.layers:
            h = layer(h, mask)
        return h

    def positions(self, valid: Tensor) -> Tensor:
        """Sinusoid per slot: slot ``j`` for right alignment, ``j - #invalid`` for left alignment."""
        if self.align == "right":
            return self.pe
        # Valid slots are a suffix, so shifting the positions equals rolling the tokens to the front.
        n_invalid = self.window - valid.sum(-1, keepdim=True)
        idx = (torch.arange(self.window, device=valid.device) - n_invalid).clamp(min=0)
        return self.pe[idx]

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


register_encoder("transformer")(TransformerEncoder)
