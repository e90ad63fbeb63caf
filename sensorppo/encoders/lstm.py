"""Stacked LSTM encoder (PyTorch's ``nn.LSTM`` equations, gate order i, f, g, o).

Per layer, with ``h <- (1 - d_t) h`` and ``c <- (1 - d_t) c`` applied first:

    [a_i, a_f, a_g, a_o] = W_i x + b_i + W_h h + b_h
    c' = sigma(a_f) * c + sigma(a_i) * tanh(a_g)
    h' = sigma(a_o) * tanh(c')

As for the GRU, the hidden-to-hidden loop has a hand-written backward (:class:`LSTMScan`) whose
weight gradient is one batched matmul over all steps.
See docs/encoders/lstm.md for the init (forget-gate bias 1.0) and the choices made.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from sensorppo.devices import autocast_off
from sensorppo.encoders._recurrent import GateWeights, StackedCellEncoder, needs_grad, previous_states
from sensorppo.encoders.base import CommonConfig, register_encoder
from sensorppo.nn.ensemble import InitFn

FORGET_BIAS = 1.0
"""Default initial forget-gate bias (``cfg.lstm_forget_bias``); it goes in ``bias_ih``, ``bias_hh`` starts at 0."""


def _forget_bias_init(value: float) -> InitFn:
    def fn(t: Tensor, g: torch.Generator) -> None:
        t.zero_()
        t.chunk(4)[1].fill_(value)

    return fn


def lstm_scan_forward(
    gi: Tensor, h: Tensor, c: Tensor, w_hh: Tensor, keep: Tensor, resets: list[bool], keep_gates: bool = False
) -> tuple[Tensor, Tensor, tuple[Tensor, Tensor] | None]:
    """One LSTM layer over T steps.

    ``gi`` ``[K, T, B, 4H]`` (input projection incl. both biases), ``h``, ``c`` ``[K, B, H]``, ``w_hh``
    ``[K, H, 4H]``, ``keep`` ``[K, T, B, 1]``. Returns all ``h_t`` and all ``c_t`` ``[K, T, B, H]`` and, if
    ``keep_gates``, what the backward needs per step: the gate activations ``i|f|g|o`` ``[K, T, B, 4H]`` and
    ``tanh(c_t)``.
    """
    hid = h.shape[-1]
    hs, cs, sifs, gs, os_, tcs = [], [], [], [], [], []
    for t, g_in in enumerate(gi.unbind(1)):
        if resets[t]:
            h = h * keep[:, t]
            c = c * keep[:, t]
        a = torch.baddbmm(g_in, h, w_hh)  # [K, B, 4H]
        sif = torch.sigmoid(a[..., : 2 * hid])
        i, f = sif[..., :hid], sif[..., hid:]
        g = torch.tanh(a[..., 2 * hid : 3 * hid])
        o = torch.sigmoid(a[..., 3 * hid :])
        c = torch.addcmul(f * c, i, g)
        tc = torch.tanh(c)
        h = o * tc
        hs.append(h)
        cs.append(c)
        if keep_gates:
            sifs.append(sif)
            gs.append(g)
            os_.append(o)
            tcs.append(tc)
    saved = None
    if keep_gates:
        act = torch.cat([torch.stack(sifs, dim=1), torch.stack(gs, dim=1), torch.stack(os_, dim=1)], dim=-1)
        saved = (act, torch.stack(tcs, dim=1))
    return torch.stack(hs, dim=1), torch.stack(cs, dim=1), saved


class LSTMScan(torch.autograd.Function):
    """:func:`lstm_scan_forward` with a backward that forms the weight gradient in one matmul.

    The forward keeps the gate activations and ``tanh(c)``, so the backward recomputes none of them, and
    the per-step gradients go straight into a preallocated ``[K, T, B, 4H]`` buffer.
    """

    @staticmethod
    def forward(ctx, gi, h0, c0, w_hh, keep, resets):  # noqa: D102
        hs, cs, (act, tc) = lstm_scan_forward(gi, h0, c0, w_hh, keep, resets, keep_gates=True)
        ctx.resets = resets
        ctx.save_for_backward(h0, c0, w_hh, keep, hs, cs, act, tc)
        return hs, cs

    @staticmethod
    @once_differentiable
    def backward(ctx, d_hs, d_cs):  # noqa: D102
        h0, c0, w_hh, keep, hs, cs, act, tc = ctx.saved_tensors
        resets = ctx.resets
        k, t_len, b, hid = hs.shape
        h_prev = previous_states(h0, hs, keep, resets)
        c_prev = previous_states(c0, cs, keep, resets)
        i, f, g, o = act.split(hid, dim=-1)
        # Local derivatives for all steps at once.
        dc_dh = torch.addcmul(o, o * tc, tc, value=-1.0)  # o (1 - tanh(c)^2): dc_t += dh_t * dc_dh
        m_c = torch.empty(k, t_len, b, 3, hid, dtype=hs.dtype, device=hs.device)  # d a_{i,f,g} = dc_t * m_c
        torch.mul(g, torch.addcmul(i, i, i, value=-1.0), out=m_c[..., 0, :])
        torch.mul(c_prev, torch.addcmul(f, f, f, value=-1.0), out=m_c[..., 1, :])
        torch.addcmul(i, i * g, g, value=-1.0, out=m_c[..., 2, :])
        m_o = tc * torch.addcmul(o, o, o, value=-1.0)  # d a_o = dh_t * m_o
        w_t = w_hh.transpose(1, 2).contiguous()
        d_pre = torch.empty(k, t_len, b, 4 * hid, dtype=hs.dtype, device=hs.device)
        carry_h = carry_c = None
        for t in range(t_len - 1, -1, -1):
            dh = d_hs[:, t] if carry_h is None else d_hs[:, t] + carry_h
            dc = d_cs[:, t] if carry_c is None else d_cs[:, t] + carry_c
            dc = torch.addcmul(dc, dh, dc_dh[:, t])
            da = d_pre[:, t]
            torch.mul(dc.unsqueeze(-2), m_c[:, t], out=da[..., : 3 * hid].view(k, b, 3, hid))
            torch.mul(dh, m_o[:, t], out=da[..., 3 * hid :])
            carry_h = torch.bmm(da, w_t)
            carry_c = dc * f[:, t]
            if resets[t]:
                carry_h = carry_h * keep[:, t]
                carry_c = carry_c * keep[:, t]
        d_w = torch.bmm(h_prev.reshape(k, t_len * b, hid).transpose(1, 2), d_pre.view(k, t_len * b, -1))
        return d_pre, carry_h, carry_c, d_w, None, None


@dataclass(frozen=True)
class LSTMConfig(CommonConfig):
    """The LSTM encoder's knobs."""

    lstm_forget_bias: float = FORGET_BIAS
    """Initial LSTM forget-gate bias (b_if + b_hf), 1.0 as in Jozefowicz et al. 2015."""


class LSTMEncoder(StackedCellEncoder):
    """``num_layers`` (default 4) LSTM layers of width ``hidden_size``; features = top layer's ``h_t``.

    State: ``{"h": [K, B, layers, H], "c": [K, B, layers, H]}``.
    """

    name = "lstm"
    gates = 4
    state_keys = ("h", "c")

    def _bias_ih_init(self, cfg: CommonConfig) -> InitFn:
        assert isinstance(cfg, LSTMConfig)
        return _forget_bias_init(float(cfg.lstm_forget_bias))

    def _input_bias(self, cell: GateWeights) -> Tensor:
        # Every LSTM gate is a plain sum, so both biases fold into the batched input projection.
        return cell.bias_ih + cell.bias_hh

    def _scan(
        self, cell: GateWeights, gi: Tensor, keep: Tensor, resets: list[bool], carried: tuple[Tensor, ...]
    ) -> tuple[Tensor, tuple[Tensor, ...]]:
        h0, c0 = carried
        # As the GRU: the recurrence (and its hand-written backward) is fp32 in rollout and update alike;
        # under bf16 autocast only the input projections run in bf16.
        with autocast_off(gi.device.type):
            gi, h0, c0 = gi.float(), h0.float(), c0.float()
            if needs_grad(gi, h0, c0, cell.weight_hh):
                hs, cs = LSTMScan.apply(gi, h0, c0, cell.weight_hh, keep, resets)
            else:
                hs, cs, _ = lstm_scan_forward(gi, h0, c0, cell.weight_hh, keep, resets)
        return hs, (hs[:, -1], cs[:, -1])


register_encoder("lstm", config=LSTMConfig)(LSTMEncoder)
