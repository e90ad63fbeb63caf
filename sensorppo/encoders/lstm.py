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

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from sensorppo.encoders._recurrent import GateWeights, StackedCellEncoder, needs_grad, previous_states
from sensorppo.encoders.base import EncoderConfig, register_encoder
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
) -> tuple[Tensor, Tensor, Tensor | None]:
    """One LSTM layer over T steps.

    ``gi`` ``[K, T, B, 4H]`` (input projection incl. both biases), ``h``, ``c`` ``[K, B, H]``, ``w_hh``
    ``[K, H, 4H]``, ``keep`` ``[K, T, B, 1]``. Returns all ``h_t`` and all ``c_t`` ``[K, T, B, H]``
    and, if ``keep_gates``, the gate pre-activations per step.
    """
    hid = h.shape[-1]
    hs, cs, pre = [], [], []
    for t, g_in in enumerate(gi.unbind(1)):
        if resets[t]:
            h = h * keep[:, t]
            c = c * keep[:, t]
        a = torch.baddbmm(g_in, h, w_hh)  # [K, B, 4H]
        i, f = torch.sigmoid(a[..., : 2 * hid]).chunk(2, dim=-1)
        g = torch.tanh(a[..., 2 * hid : 3 * hid])
        o = torch.sigmoid(a[..., 3 * hid :])
        c = torch.addcmul(f * c, i, g)
        h = o * torch.tanh(c)
        hs.append(h)
        cs.append(c)
        if keep_gates:
            pre.append(a)
    gates = torch.stack(pre, dim=1) if keep_gates else None
    return torch.stack(hs, dim=1), torch.stack(cs, dim=1), gates


class LSTMScan(torch.autograd.Function):
    """:func:`lstm_scan_forward` with a backward that forms the weight gradient in one matmul."""

    @staticmethod
    def forward(ctx, gi, h0, c0, w_hh, keep, resets):  # noqa: D102
        hs, cs, pre = lstm_scan_forward(gi, h0, c0, w_hh, keep, resets, keep_gates=True)
        ctx.resets = resets
        ctx.save_for_backward(h0, c0, w_hh, keep, hs, cs, pre)
        return hs, cs

    @staticmethod
    @once_differentiable
    def backward(ctx, d_hs, d_cs):  # noqa: D102
        h0, c0, w_hh, keep, hs, cs, pre = ctx.saved_tensors
        resets = ctx.resets
        k, t_len, b, hid = hs.shape
        h_prev = previous_states(h0, hs, keep, resets)
        c_prev = previous_states(c0, cs, keep, resets)
        i, f = torch.sigmoid(pre[..., : 2 * hid]).chunk(2, dim=-1)
        g = torch.tanh(pre[..., 2 * hid : 3 * hid])
        o = torch.sigmoid(pre[..., 3 * hid :])
        tc = torch.tanh(cs)
        # Local derivatives for all steps at once.
        dc_dh = o * (1.0 - tc * tc)  # dc_t += dh_t * dc_dh
        m_c = torch.cat([g * i * (1.0 - i), c_prev * f * (1.0 - f), i * (1.0 - g * g)], dim=-1)
        m_c = m_c.view(k, t_len, b, 3, hid)  # d a_{i,f,g} = dc_t * m_c
        m_o = tc * o * (1.0 - o)  # d a_o = dh_t * m_o
        w_t = w_hh.transpose(1, 2).contiguous()
        d_pre = [None] * t_len
        carry_h = carry_c = None
        for t in range(t_len - 1, -1, -1):
            dh = d_hs[:, t] if carry_h is None else d_hs[:, t] + carry_h
            dc = d_cs[:, t] if carry_c is None else d_cs[:, t] + carry_c
            dc = torch.addcmul(dc, dh, dc_dh[:, t])
            da = torch.cat([(dc.unsqueeze(-2) * m_c[:, t]).view(k, b, 3 * hid), dh * m_o[:, t]], dim=-1)
            d_pre[t] = da
            carry_h = torch.bmm(da, w_t)
            carry_c = dc * f[:, t]
            if resets[t]:
                carry_h = carry_h * keep[:, t]
                carry_c = carry_c * keep[:, t]
        d_gi = torch.stack(d_pre, dim=1)
        d_w = torch.bmm(h_prev.reshape(k, t_len * b, hid).transpose(1, 2), d_gi.view(k, t_len * b, -1))
        return d_gi, carry_h, carry_c, d_w, None, None


class LSTMEncoder(StackedCellEncoder):
    """``num_layers`` (default 4) LSTM layers of width ``hidden_size``; features = top layer's ``h_t``.

    State: ``{"h": [K, B, layers, H], "c": [K, B, layers, H]}``.
    """

    name = "lstm"
    gates = 4
    state_keys = ("h", "c")

    def _bias_ih_init(self, cfg: EncoderConfig) -> InitFn:
        return _forget_bias_init(float(getattr(cfg, "lstm_forget_bias", FORGET_BIAS)))

    def _input_bias(self, cell: GateWeights) -> Tensor:
        # Every LSTM gate is a plain sum, so both biases fold into the batched input projection.
        return cell.bias_ih + cell.bias_hh

    def _scan(
        self, cell: GateWeights, gi: Tensor, keep: Tensor, resets: list[bool], carried: tuple[Tensor, ...]
    ) -> tuple[Tensor, tuple[Tensor, ...]]:
        h0, c0 = carried
        if needs_grad(gi, h0, c0, cell.weight_hh):
            hs, cs = LSTMScan.apply(gi, h0, c0, cell.weight_hh, keep, resets)
        else:
            hs, cs, _ = lstm_scan_forward(gi, h0, c0, cell.weight_hh, keep, resets)
        return hs, (hs[:, -1], cs[:, -1])


register_encoder("lstm")(LSTMEncoder)
