"""Mamba encoder: a stack of selective state-space (S6) mixers in pure PyTorch with per-seed weights.

Math, init, carried state and reset rules: ``docs/encoders/mamba.md`` (after Gu & Dao 2023 and the
``state-spaces/mamba`` reference ``Mamba`` module and ``selective_scan_ref``).

Layout inside ``forward``: seeds lead (``[K, T, B, ...]``) so that every per-seed projection is one batched
matmul over all T steps; only the SSM recurrence loops over time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sensorppo.devices import autocast_off
from sensorppo.encoders._recurrent import reset_flags
from sensorppo.encoders.base import Encoder, State, StateSpaceConfig, default, register_encoder
from sensorppo.nn.dropout import Dropout
from sensorppo.nn.ensemble import (
    EnsembleLayerNorm,
    EnsembleLinear,
    InitFn,
    SeedInit,
    constant,
    torch_default_linear,
    uniform,
)

DT_MIN, DT_MAX, DT_FLOOR = 1e-3, 0.1, 1e-4


def _dt_bias_init(dt_min: float = DT_MIN, dt_max: float = DT_MAX, floor: float = DT_FLOOR) -> InitFn:
    """dt ~ logU[dt_min, dt_max] (clamped at ``floor``); the bias is its inverse softplus."""

    def fn(t: Tensor, g: torch.Generator) -> None:
        u = torch.rand(t.shape, generator=g)
        dt = torch.exp(u * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min)).clamp(min=floor)
        t.copy_(dt + torch.log(-torch.expm1(-dt)))

    return fn


def _s4d_real_log(t: Tensor, g: torch.Generator) -> None:
    """A_log[e, n] = log(n + 1), so that A = -exp(A_log) = -(1, ..., N) on every channel (S4D-real)."""
    n = t.shape[-1]
    t.copy_(torch.log(torch.arange(1, n + 1, dtype=t.dtype)).expand_as(t))


def check_inputs(name: str, x: Tensor, state: State, episode_start: Tensor, in_dim: int, like: State) -> None:
    """Raise a ValueError naming the bad input unless x ``[T, K, B, in_dim]``, episode_start ``[T, K, B]``
    bool and every state tensor ``[K, B, ...]`` match the shapes of ``like`` (an ``initial_state(0)``)."""
    k = next(iter(like.values())).shape[0]
    if x.dim() != 4 or x.shape[1] != k or x.shape[3] != in_dim:
        raise ValueError(f"{name}: x must be [T, K={k}, B, D={in_dim}], got {tuple(x.shape)}")
    if episode_start.shape != x.shape[:3] or episode_start.dtype != torch.bool:
        raise ValueError(f"{name}: episode_start must be bool {tuple(x.shape[:3])}, "
                         f"got {episode_start.dtype} {tuple(episode_start.shape)}")
    if state.keys() != like.keys():
        raise ValueError(f"{name}: state keys must be {sorted(like)}, got {sorted(state)}")
    for key, ref in like.items():
        want = (k, x.shape[2], *ref.shape[2:])
        if tuple(state[key].shape) != want:
            raise ValueError(f"{name}: state[{key!r}] must be {want}, got {tuple(state[key].shape)}")


def conv_tap_masks(starts: Tensor, d_conv: int) -> tuple[list[Tensor], Tensor]:
    """Validity of the causal conv taps under episode resets.

    ``starts`` is ``[K, T, B]`` bool. The padded input holds ``d_conv - 1`` carried steps before step 0.
    Returns ``(taps, export)``: ``taps[w]`` ``[K, T, B, 1]`` is 1 where tap ``w`` (input ``x_{t-d_conv+1+w}``)
    belongs to the same episode as step ``t`` (taps ``w < d_conv - 1``; the last tap is step t itself);
    ``export`` ``[K, d_conv - 1, B, 1]`` is 1 where a step kept as the next carried conv state belongs to the
    episode of the last step, so that older episodes never leak into the next call.
    """
    k, t_len, b = starts.shape
    eid = starts.to(torch.int32).cumsum(1)  # episode index of each step; carried steps have index 0
    eid_p = torch.cat([eid.new_zeros(k, d_conv - 1, b), eid], 1)
    taps = [(eid_p[:, w : w + t_len] == eid).unsqueeze(-1).float() for w in range(d_conv - 1)]
    export = (eid_p[:, t_len:] == eid[:, -1:]).unsqueeze(-1).float()
    return taps, export


class _SelectiveScan(torch.autograd.Function):
    """The S6 recurrence with a hand-written backward.

    Inputs are time-major: ``delta``, ``dx`` (= delta * x) ``[T, K, B, E]``; ``a`` (= A <= 0)
    ``[K, E, N]``; ``b_sel``, ``c_sel`` ``[T, K, B, N]``; ``keep`` ``[T, K, B]`` (0 at episode starts);
    ``h0`` ``[K, B, E, N]``. Returns ``(y [T, K, B, E], h_T)``.

    All work on ``[K, B, E, N]`` tensors happens one step at a time, so each step's operands stay in cache.
    It stores the hidden states and the decays ``exp(delta A)`` (recomputing them was ~15% slower here);
    against autograd through the same loop it is about 2x faster.
    """

    @staticmethod
    def forward(ctx, delta, dx, a, b_sel, c_sel, keep, h0):
        delta, dx, b_sel, c_sel, keep = (v.contiguous() for v in (delta, dx, b_sel, c_sel, keep))
        t_len, k, b, e = delta.shape
        n, kb = a.shape[-1], k * b
        a_b = a.unsqueeze(1)  # [K, 1, E, N]
        hs = h0.new_empty((t_len + 1, k, b, e, n))
        hs[0] = h0
        decays = torch.empty_like(hs[1:])
        y = delta.new_empty((t_len, kb, 1, e))
        resets = reset_flags((keep.reshape(t_len, -1) < 1).any(1))  # steps with an episode start somewhere
        h_t, dec_t = hs.unbind(0), decays.unbind(0)
        steps = zip(
            delta.unsqueeze(-1).unbind(0), dx.unsqueeze(-1).unbind(0), b_sel.unsqueeze(-2).unbind(0),
            c_sel.view(t_len, kb, 1, n).unbind(0), keep.view(t_len, k, b, 1, 1).unbind(0), strict=True,
        )
        for t, (d_t, x_t, b_t, c_t, keep_t) in enumerate(steps):
            decay = torch.exp(d_t * a_b, out=dec_t[t])
            if resets[t]:
                decay.mul_(keep_t)
            torch.mul(decay, h_t[t], out=h_t[t + 1])
            h_t[t + 1].addcmul_(x_t, b_t)
            # y_t^T = C_t^T h_t^T: this form of the bmm is ~4x faster here than h_t @ C_t.
            torch.bmm(c_t, h_t[t + 1].view(kb, e, n).transpose(1, 2), out=y[t])
        ctx.save_for_backward(hs, decays, delta, dx, a, b_sel, c_sel)
        return y.view(t_len, k, b, e), hs[t_len].clone()

    @staticmethod
    def backward(ctx, dy, dh_last):
        hs, decays, delta, dx, a, b_sel, c_sel = ctx.saved_tensors
        t_len, k, b, e = delta.shape
        n, kb = a.shape[-1], k * b
        a_b = a.unsqueeze(1)
        dy = torch.zeros_like(delta) if dy is None else dy.contiguous()
        carry = torch.zeros_like(hs[0]) if dh_last is None else dh_last.clone()  # dL/dh_t from later steps
        ddelta, ddx = torch.empty_like(delta), torch.empty_like(dx)
        db, dc = torch.empty_like(b_sel), torch.empty_like(c_sel)
        da_kb = torch.zeros_like(hs[0])  # summed over B at the end
        ones = delta.new_ones(n)
        h_t, dec_t = hs.view(t_len + 1, kb, e, n).unbind(0), decays.unbind(0)
        dy_row, dy_col = dy.view(t_len, kb, 1, e).unbind(0), dy.unsqueeze(-1).unbind(0)
        b_row, c_row = b_sel.view(t_len, kb, 1, n).unbind(0), c_sel.unsqueeze(-2).unbind(0)
        x_row, d_col = dx.view(t_len, kb, 1, e).unbind(0), delta.unsqueeze(-1).unbind(0)
        ddelta_t, ddx_t = ddelta.view(t_len, -1).unbind(0), ddx.view(t_len, kb, 1, e).unbind(0)
        db_t, dc_t = db.view(t_len, kb, 1, n).unbind(0), dc.view(t_len, kb, 1, n).unbind(0)
        for t in range(t_len - 1, -1, -1):
            g = torch.addcmul(carry, dy_col[t], c_row[t]).view(kb, e, n)
            # Every contraction as row vector @ matrix: batched matrix @ column vector is much slower here.
            torch.bmm(dy_row[t], h_t[t + 1], out=dc_t[t])
            torch.bmm(b_row[t], g.transpose(1, 2), out=ddx_t[t])
            torch.bmm(x_row[t], g, out=db_t[t])
            carry = dec_t[t] * g.view(k, b, e, n)  # dL/dh_{t-1}
            dexp = carry * h_t[t].view(k, b, e, n)  # dL/d(delta A): keep * exp(delta A) is its own derivative
            torch.mv((dexp * a_b).view(-1, n), ones, out=ddelta_t[t])  # the sum over N, faster as mv
            da_kb.addcmul_(dexp, d_col[t])
        return ddelta, ddx, da_kb.sum(1), db, dc, None, carry


def selective_scan(
    delta: Tensor, dx: Tensor, a: Tensor, b_sel: Tensor, c_sel: Tensor, keep: Tensor, h0: Tensor
) -> tuple[Tensor, Tensor]:
    """``h_t = keep_t exp(delta_t A) h_{t-1} + (delta_t x_t) B_t^T``, ``y_t = h_t C_t``.

    Shapes and layout as in :class:`_SelectiveScan` (time-major); returns ``(y, h_T)``.
    """
    # The hand-written scan is fp32 throughout: under bf16 autocast its inputs arrive in bf16 and are cast up.
    with autocast_off(delta.device.type):
        low = (torch.bfloat16, torch.float16)  # only half precision is cast up: float64 (gradcheck) stays
        args = (delta, dx, a, b_sel, c_sel, keep, h0)
        return _SelectiveScan.apply(*(v.float() if v.dtype in low else v for v in args))


class MambaMixer(nn.Module):
    """One selective SSM mixer (the ``Mamba`` module of the reference), K seeds at once."""

    def __init__(
        self, seed_init: SeedInit, d_model: int, d_state: int, d_conv: int, expand: int, n_layers: int
    ):
        super().__init__()
        e = expand * d_model
        r = math.ceil(d_model / 16)
        self.d_inner, self.d_state, self.d_conv, self.dt_rank = e, d_state, d_conv, r
        lin = torch_default_linear
        self.in_proj = EnsembleLinear(seed_init, d_model, 2 * e, bias=False, weight_init=lin(d_model))
        # Depthwise conv1d: PyTorch's default init has fan_in = d_conv (one input channel per group).
        self.conv_weight = seed_init.param((e, d_conv), lin(d_conv))
        self.conv_bias = seed_init.param((e,), lin(d_conv))
        self.x_proj = EnsembleLinear(seed_init, e, r + 2 * d_state, bias=False, weight_init=lin(e))
        self.dt_proj = EnsembleLinear(
            seed_init, r, e, weight_init=uniform(-(r**-0.5), r**-0.5), bias_init=_dt_bias_init()
        )
        self.A_log = seed_init.param((e, d_state), _s4d_real_log)
        self.D = seed_init.param((e,), constant(1.0))
        # The reference LM wrapper rescales out_proj by 1/sqrt(n_layer) (GPT-2 style pre-norm residual init).
        bound = 1.0 / math.sqrt(e) / math.sqrt(n_layers)
        self.out_proj = EnsembleLinear(seed_init, e, d_model, bias=False, weight_init=uniform(-bound, bound))

    def _conv(self, xp: Tensor, taps: list[Tensor]) -> Tensor:
        """Causal depthwise conv over ``xp = [carried d_conv-1 steps; x]`` with cross-episode taps masked."""
        k, e, kc = xp.shape[0], self.d_inner, self.d_conv
        t_len = xp.shape[1] - (kc - 1)
        w = self.conv_weight.view(k, 1, 1, e, kc)
        acc = torch.addcmul(self.conv_bias.view(k, 1, 1, e), xp[:, kc - 1 :], w[..., kc - 1])
        for i in range(kc - 1):
            acc = torch.addcmul(acc, xp[:, i : i + t_len] * taps[i], w[..., i])
        return acc

    def forward(
        self, u: Tensor, conv_state: Tensor, h: Tensor, keep: Tensor, taps: list[Tensor], export: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """``u`` [K, T, B, H]; ``conv_state`` [K, d_conv-1, B, E] (pre-conv x); ``h`` [K, B, E, N];
        ``keep`` [K, T, B] (0 at episode starts). Returns (output [K, T, B, H], conv_state, h)."""
        k, t_len, b, _ = u.shape
        e, n = self.d_inner, self.d_state
        x, z = self.in_proj(u).split(e, dim=-1)
        xp = torch.cat([conv_state, x], 1) if self.d_conv > 1 else x
        xc = F.silu(self._conv(xp, taps))
        dt_in, b_sel, c_sel = self.x_proj(xc).split([self.dt_rank, n, n], dim=-1)
        # softplus and exp(delta * A) in fp32 (the encoder is fp32 throughout).
        delta = F.softplus(self.dt_proj(dt_in).float())
        a = -torch.exp(self.A_log.float())
        tm = [v.transpose(0, 1) for v in (delta, delta * xc, b_sel, c_sel, keep)]  # time-major views
        y, h = selective_scan(tm[0], tm[1], a, tm[2], tm[3], tm[4], h)
        y = torch.addcmul(y.transpose(0, 1), xc, self.D.view(k, 1, 1, e))
        out = self.out_proj(y * F.silu(z))
        # The last d_conv-1 pre-conv inputs, zeroed where they precede the last step's episode.
        return out, xp[:, t_len:] * export, h


@dataclass(frozen=True)
class MambaConfig(StateSpaceConfig):
    """The Mamba encoder's knobs."""

    mamba_expand: int = 2
    """Inner width = mamba_expand x hidden_size."""
    mamba_d_conv: int = 4
    """Taps of the causal depthwise convolution."""


class MambaEncoder(Encoder):
    """Linear(in -> H), ``num_layers`` x [x <- x + Mixer(LayerNorm(x))], final LayerNorm; ``out_dim = H``.

    State: ``conv`` ``[K, B, layers, (d_conv-1)*E]`` (the last d_conv-1 pre-conv inputs of each layer,
    oldest first, zeroed where they belong to an earlier episode than the last step) and ``ssm``
    ``[K, B, layers, E*N]`` (h, row-major over [E, N]).
    """

    stateless = False
    needs_burn_in = True

    def __init__(self, seed_init: SeedInit, in_dim: int, cfg: MambaConfig):
        super().__init__()
        h = cfg.hidden_size
        layers = default(cfg.num_layers, 2)
        n = default(cfg.state_size, 16)
        expand, d_conv = cfg.mamba_expand, cfg.mamba_d_conv
        p = default(cfg.dropout, 0.0)
        for field, value in (("hidden_size", h), ("num_layers", layers), ("state_size", n),
                             ("mamba_expand", expand), ("mamba_d_conv", d_conv)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"mamba: {field} must be an integer >= 1, got {value!r}")
        if not 0.0 <= p < 1.0:
            raise ValueError(f"mamba: dropout must be in [0, 1), got {p!r}")
        self.k, self.in_dim, self.num_layers, self.d_conv = seed_init.k, in_dim, layers, d_conv
        self.d_inner, self.d_state = expand * h, n
        self.embed = EnsembleLinear(seed_init, in_dim, h, weight_init=torch_default_linear(in_dim),
                                    bias_init=torch_default_linear(in_dim))
        self.norms = nn.ModuleList(EnsembleLayerNorm(seed_init, h) for _ in range(layers))
        self.mixers = nn.ModuleList(
            MambaMixer(seed_init, h, n, d_conv, expand, layers) for _ in range(layers)
        )
        self.norm_f = EnsembleLayerNorm(seed_init, h)
        self.drop = Dropout(p)
        self.out_dim = h

    def initial_state(self, batch: int) -> State:
        k, L, e = self.k, self.num_layers, self.d_inner
        return {
            "conv": torch.zeros(k, batch, L, (self.d_conv - 1) * e),
            "ssm": torch.zeros(k, batch, L, e * self.d_state),
        }

    def forward(self, x: Tensor, state: State, episode_start: Tensor) -> tuple[Tensor, State]:
        check_inputs("mamba", x, state, episode_start, self.in_dim, self.initial_state(0))
        t_len, k, b, _ = x.shape
        e, n, kc = self.d_inner, self.d_state, self.d_conv
        starts = episode_start.transpose(0, 1)  # [K, T, B]
        keep = (~starts).float()
        taps, export = conv_tap_masks(starts, kc)
        conv_all = state["conv"].reshape(k, b, self.num_layers, kc - 1, e)
        ssm_all = state["ssm"].reshape(k, b, self.num_layers, e, n)
        hid = self.embed(x.transpose(0, 1))
        convs, ssms = [], []
        for i, (norm, mixer) in enumerate(zip(self.norms, self.mixers, strict=True)):
            out, conv_i, h_i = mixer(norm(hid), conv_all[:, :, i].transpose(1, 2), ssm_all[:, :, i],
                                     keep, taps, export)
            hid = hid + self.drop(out)
            convs.append(conv_i.transpose(1, 2).reshape(k, b, (kc - 1) * e))
            ssms.append(h_i.reshape(k, b, e * n))
        new_state = {"conv": torch.stack(convs, 2), "ssm": torch.stack(ssms, 2)}
        return self.norm_f(hid).transpose(0, 1), new_state


register_encoder("mamba", config=MambaConfig)(MambaEncoder)
