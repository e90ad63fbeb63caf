"""Gated Transformer-XL encoder (Parisotto et al. 2019) with a sliding per-layer memory.

Each layer attends from the current tokens over ``[sg(memory); tokens]``, where the memory holds the
``M`` previous *inputs* of that same layer. A sequence of ``T`` steps is computed in one pass per layer
with a banded causal mask (token ``t`` sees the ``M`` previous tokens of its own episode and itself),
which is exactly the function computed by ``T`` single steps. Equations, init and every choice are in
docs/encoders/gtrxl.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sensorppo.encoders.base import AttentionConfig, Encoder, State, default, register_encoder
from sensorppo.nn.dropout import Dropout
from sensorppo.nn.ensemble import (
    EnsembleLayerNorm,
    EnsembleLinear,
    InitFn,
    SeedInit,
    constant,
    orthogonal,
    seed_view,
    torch_default_linear,
    xavier_uniform,
)


def blockwise(init: InitFn, blocks: int) -> InitFn:
    """Apply ``init`` to each of ``blocks`` equal column blocks of an ``[in, blocks*out]`` slice.

    Fused projections (Q|K|V, W_r|W_z|W_g) are then initialized as if they were separate square layers.
    """

    def fn(t: Tensor, g: torch.Generator) -> None:
        for chunk in t.chunk(blocks, dim=-1):
            init(chunk, g)

    return fn


def relative_sinusoid(max_distance: int, dim: int) -> Tensor:
    """Fixed table ``[max_distance + 1, dim]``, row ``d`` = ``[sin(d w), cos(d w)]``, ``w_i = 1e4^(-2i/dim)``.

    Odd ``dim`` drops the last cosine column.
    """
    inv_freq = 1.0 / (10000.0 ** (torch.arange(0, dim, 2, dtype=torch.float64) / dim))
    angles = torch.arange(max_distance + 1, dtype=torch.float64).unsqueeze(1) * inv_freq
    return torch.cat([angles.sin(), angles.cos()], dim=-1)[:, :dim].float()


class GRUGate(nn.Module):
    """GTrXL's GRU-type gate ``g(x, y)``: ``x`` is the skip stream, ``y`` the sublayer output.

    ``r = s(W_r y + U_r x)``, ``z = s(W_z y + U_z x - b_g)``, ``h = tanh(W_g y + U_g (r * x))``,
    ``g = (1 - z) * x + z * h``. The six matrices are bias-free, xavier-uniform; ``b_g`` is learned.
    """

    def __init__(self, seed_init: SeedInit, dim: int, gate_bias: float):
        super().__init__()
        self.dim = dim
        square = xavier_uniform()
        self.w_y = EnsembleLinear(seed_init, dim, 3 * dim, bias=False, weight_init=blockwise(square, 3))
        self.u_x = EnsembleLinear(seed_init, dim, 2 * dim, bias=False, weight_init=blockwise(square, 2))
        self.u_g = EnsembleLinear(seed_init, dim, dim, bias=False, weight_init=square)
        self.bias = seed_init.param((dim,), constant(gate_bias))

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        wr, wz, wg = self.w_y(y).chunk(3, dim=-1)
        ur, uz = self.u_x(x).chunk(2, dim=-1)
        r = torch.sigmoid(wr + ur)
        z = torch.sigmoid(wz + uz - seed_view(self.bias, x))
        h = torch.tanh(wg + self.u_g(r * x))
        return x + z * (h - x)


class RelativeAttention(nn.Module):
    """Multi-head attention with Transformer-XL relative positions (Dai et al. 2019, §3.3).

    ``score(t, j) = [(q_t + u) . k_j + (q_t + v) . W_R r_{d}] / sqrt(d_head)`` where ``d`` is the distance
    from query ``t`` back to key ``j`` and ``r_d`` a fixed sinusoid. Queries come from the last ``T`` rows.
    """

    def __init__(self, seed_init: SeedInit, dim: int, heads: int):
        super().__init__()
        self.dim, self.heads, self.head_dim = dim, heads, dim // heads
        self.scale = 1.0 / math.sqrt(self.head_dim)
        qkv_init = blockwise(xavier_uniform(), 3)
        self.qkv = EnsembleLinear(seed_init, dim, 3 * dim, bias=False, weight_init=qkv_init)
        self.pos = EnsembleLinear(seed_init, dim, dim, bias=False, weight_init=xavier_uniform())
        self.out = EnsembleLinear(seed_init, dim, dim, weight_init=torch_default_linear(dim))
        self.u = seed_init.param((heads, self.head_dim), constant(0.0))
        self.v = seed_init.param((heads, self.head_dim), constant(0.0))

    def forward(self, z: Tensor, n_query: int, table: Tensor, dist: Tensor, mask: Tensor) -> Tensor:
        """``z`` [K, B, S, D] normalized keys (queries = last ``n_query`` rows) -> [K, B, T, D].

        ``table`` [M+1, D] sinusoid of distances 0..M; ``dist`` [T, S] long distance index per
        (query, key), clamped to 0..M; ``mask`` [K, B, 1, T, S] additive (0 or -inf).
        """
        k_, b, s, _ = z.shape
        h, dh = self.heads, self.head_dim
        q, key, val = self.qkv(z).view(k_, b, s, 3, h, dh).permute(3, 0, 1, 4, 2, 5)  # each [K,B,h,S,dh]
        q = q[:, :, :, s - n_query :]
        # W_R r_d depends only on the weights: one small matmul per forward, shared by every query.
        rel = self.pos(table.expand(k_, -1, -1)).view(k_, 1, -1, h, dh)
        rel = rel.permute(0, 1, 3, 4, 2)  # [K, 1, h, dh, M+1]
        content = (q + self.u.view(k_, 1, h, 1, dh)) @ key.transpose(-1, -2)  # [K,B,h,T,S]
        position = (q + self.v.view(k_, 1, h, 1, dh)) @ rel  # [K,B,h,T,M+1], column = distance
        position = position.gather(-1, dist.expand(k_, b, h, -1, -1))
        attn = torch.softmax((content + position) * self.scale + mask, dim=-1)
        y = (attn @ val).transpose(2, 3).reshape(k_, b, n_query, self.dim)
        return self.out(y)


class GTrXLLayer(nn.Module):
    """One identity-map-reordered GTrXL layer: pre-LN attention and FFN, each joined by a GRU gate."""

    def __init__(self, seed_init: SeedInit, dim: int, heads: int, ff: int, gate_bias: float, dropout: float):
        super().__init__()
        self.drop = Dropout(dropout)
        self.norm1 = EnsembleLayerNorm(seed_init, dim)
        self.attn = RelativeAttention(seed_init, dim, heads)
        self.gate1 = GRUGate(seed_init, dim, gate_bias)
        self.norm2 = EnsembleLayerNorm(seed_init, dim)
        self.ff1 = EnsembleLinear(seed_init, dim, ff, weight_init=torch_default_linear(dim),
                                  bias_init=torch_default_linear(dim))
        self.ff2 = EnsembleLinear(seed_init, ff, dim, weight_init=torch_default_linear(ff),
                                  bias_init=torch_default_linear(ff))
        self.gate2 = GRUGate(seed_init, dim, gate_bias)

    def forward(self, full: Tensor, n_query: int, table: Tensor, dist: Tensor, mask: Tensor) -> Tensor:
        """``full`` = ``[sg(memory); E]`` [K, B, M+T, D] -> ``E'`` [K, B, T, D]."""
        e = full[:, :, full.shape[2] - n_query :]
        y_bar = self.attn(self.norm1(full), n_query, table, dist, mask)
        y = self.gate1(e, F.relu(self.drop(y_bar)))
        e_bar = self.ff2(F.relu(self.ff1(self.norm2(y))))
        return self.gate2(y, F.relu(self.drop(e_bar)))


@dataclass(frozen=True)
class GTrXLConfig(AttentionConfig):
    """The GTrXL encoder's knobs."""

    memory_len: int = 8
    """GTrXL memory length (detached per-layer hidden states)."""
    gate_bias: float = 2.0
    """GTrXL GRU-gate bias b_g (2.0 as in the GTrXL paper; 0 as in some PPO references)."""

    def check(self) -> None:
        super().check()
        if self.memory_len < 1:
            raise ValueError(f"memory_len must be >= 1, got {self.memory_len}")


class GTrXLEncoder(Encoder):
    """Embedding (Linear + ReLU) then ``num_layers`` GTrXL layers; features = top-layer output (H).

    Carried state: ``mem`` [K, B, layers*M*H] (the last M inputs of each layer, zero where invalid) and
    ``valid`` [K, B, M] (1 iff the slot belongs to the current episode), oldest slot first.

    ``state_horizon`` = layers * M: the state entering step t is a function of the weights and of the
    steps t - layers*M .. t-1 only (layer l's memory holds outputs of layer l-1, each of which saw M
    earlier steps), so a burn-in of that many steps rebuilds it exactly after a weight change.
    """

    stateless = False
    needs_burn_in = True

    def __init__(self, seed_init: SeedInit, in_dim: int, cfg: GTrXLConfig):
        super().__init__()
        hidden, heads = cfg.hidden_size, cfg.num_heads
        layers = default(cfg.num_layers, 2)
        ff = default(cfg.ff_size, 4 * hidden)
        dropout = default(cfg.dropout, 0.0)
        _check_config(in_dim, hidden, heads, layers, ff, cfg.memory_len, dropout)
        self.k, self.in_dim, self.hidden = seed_init.k, in_dim, hidden
        self.num_layers, self.memory_len = layers, cfg.memory_len
        self.out_dim = hidden
        self.state_horizon: int = layers * cfg.memory_len
        self.embed = EnsembleLinear(seed_init, in_dim, hidden, weight_init=orthogonal(math.sqrt(2)))
        self.layers = nn.ModuleList(
            GTrXLLayer(seed_init, hidden, heads, ff, cfg.gate_bias, dropout) for _ in range(layers)
        )
        self.register_buffer("table", relative_sinusoid(cfg.memory_len, hidden), persistent=False)

    def initial_state(self, batch: int) -> State:
        return {
            "mem": torch.zeros(self.k, batch, self.num_layers * self.memory_len * self.hidden),
            "valid": torch.zeros(self.k, batch, self.memory_len),
        }

    def forward(self, x: Tensor, state: State, episode_start: Tensor) -> tuple[Tensor, State]:
        self._check_inputs(x, state, episode_start)
        t_len, k_, b = x.shape[:3]
        m, h = self.memory_len, self.hidden
        mem = state["mem"].detach().view(k_, b, self.num_layers, m, h)
        valid = state["valid"].detach() > 0.5
        mask, dist, new_valid = _attention_masks(valid, episode_start.permute(1, 2, 0), m)
        keep = new_valid.unsqueeze(-1).to(x.dtype)

        e = F.relu(self.embed(x.permute(1, 2, 0, 3)))  # [K, B, T, H]
        new_mem = []
        for i, layer in enumerate(self.layers):
            full = torch.cat([mem[:, :, i], e], dim=2)
            # Invalid slots are stored as zeros so the state has one canonical form.
            new_mem.append(full[:, :, -m:].detach() * keep)
            e = layer(full, t_len, self.table, dist, mask)
        new_state = {
            "mem": torch.stack(new_mem, dim=2).reshape(k_, b, -1),
            "valid": new_valid.to(torch.float32),
        }
        return e.permute(2, 0, 1, 3), new_state

    def _check_inputs(self, x: Tensor, state: State, episode_start: Tensor) -> None:
        if x.dim() != 4 or x.shape[1] != self.k or x.shape[3] != self.in_dim or x.shape[0] < 1:
            raise ValueError(
                f"gtrxl: x must be [T>=1, K={self.k}, B, D={self.in_dim}], got {tuple(x.shape)}"
            )
        if episode_start.shape != x.shape[:3] or episode_start.dtype != torch.bool:
            raise ValueError(
                f"gtrxl: episode_start must be a bool tensor of shape {tuple(x.shape[:3])}, "
                f"got {episode_start.dtype} {tuple(episode_start.shape)}"
            )
        b = x.shape[2]
        expected = {
            "mem": (self.k, b, self.num_layers * self.memory_len * self.hidden),
            "valid": (self.k, b, self.memory_len),
        }
        if set(state) != set(expected):
            raise ValueError(f"gtrxl: state must have keys {sorted(expected)}, got {sorted(state)}")
        for key, shape in expected.items():
            if tuple(state[key].shape) != shape:
                raise ValueError(f"gtrxl: state[{key!r}] must be {shape}, got {tuple(state[key].shape)}")


def _attention_masks(valid: Tensor, starts: Tensor, m: int) -> tuple[Tensor, Tensor, Tensor]:
    """Masks shared by all layers for ``S = M + T`` keys (memory slots first, oldest first).

    ``valid`` [K, B, M] bool, ``starts`` [K, B, T] bool. Returns the additive mask [K, B, 1, T, S],
    the distance index [T, S] into the positional table and the next ``valid`` [K, B, M].
    """
    t_len = starts.shape[-1]
    # Episode id per step: 0 = the episode the memory belongs to, +1 at every start.
    ep = starts.cumsum(-1)
    key_ep = torch.cat([torch.where(valid, 0, -1), ep], dim=-1)  # invalid slots match no query
    dev = starts.device  # every mask lives where the activations do (a CPU index into CUDA scores fails)
    q_pos = torch.arange(t_len, device=dev).unsqueeze(1) + m  # query t sits at key position M + t
    distance = q_pos - torch.arange(m + t_len, device=dev).unsqueeze(0)  # [T, S]
    band = (distance >= 0) & (distance <= m)
    allowed = (key_ep.unsqueeze(-2) == ep.unsqueeze(-1)) & band
    mask = torch.zeros(allowed.shape, device=dev).masked_fill_(~allowed, float("-inf")).unsqueeze(2)
    new_valid = key_ep[..., -m:] == ep[..., -1:]
    return mask, distance.clamp(0, m), new_valid


def _check_config(in_dim: int, hidden: int, heads: int, layers: int, ff: int, memory: int, dropout: float):
    problems = []
    if in_dim < 1:
        problems.append(f"in_dim must be >= 1, got {in_dim}")
    if hidden < 1 or heads < 1 or hidden % heads:
        problems.append(f"hidden_size ({hidden}) must be a positive multiple of num_heads ({heads})")
    if layers < 1:
        problems.append(f"num_layers must be >= 1, got {layers}")
    if ff < 1:
        problems.append(f"ff_size must be >= 1, got {ff}")
    if memory < 1:
        problems.append(f"memory_len must be >= 1, got {memory}")
    if not 0.0 <= dropout < 1.0:
        problems.append(f"dropout must be in [0, 1), got {dropout}")
    if problems:
        raise ValueError("gtrxl: " + "; ".join(problems))


register_encoder("gtrxl", config=GTrXLConfig)(GTrXLEncoder)
