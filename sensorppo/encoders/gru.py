"""Stacked GRU encoder (paper appendix "GRU and LRU Specifics"; PyTorch's ``nn.GRU`` equations).

Per layer, with ``h <- (1 - d_t) h`` applied first:

    r = sigma(W_ir x + b_ir + W_hr h + b_hr)
    z = sigma(W_iz x + b_iz + W_hz h + b_hz)
    n = tanh(W_in x + b_in + r * (W_hn h + b_hn))
    h' = (1 - z) * n + z * h

The hidden-to-hidden loop has a hand-written backward (:class:`GRUScan`): autograd through the
Python loop would form one weight gradient per step and sum them, which costs more than the rest of
the update; here the weight gradient is one batched matmul over all steps.
See docs/encoders/gru.md for the init and the choices made.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from sensorppo.devices import autocast_off
from sensorppo.encoders._recurrent import GateWeights, StackedCellEncoder, needs_grad, previous_states
from sensorppo.encoders.base import register_encoder


def gru_scan_forward(
    gi: Tensor, h: Tensor, w_hh: Tensor, b_hh: Tensor, keep: Tensor, resets: list[bool], keep_gh: bool = False
) -> tuple[Tensor, tuple[Tensor, Tensor, Tensor] | None]:
    """One GRU layer over T steps.

    ``gi`` ``[K, T, B, 3H]`` (input projection incl. ``b_ih``), ``h`` ``[K, B, H]``, ``w_hh``
    ``[K, H, 3H]``, ``b_hh`` ``[K, 3H]``, ``keep`` ``[K, T, B, 1]``. Returns all ``h_t``
    ``[K, T, B, H]`` and, if ``keep_gh``, what the backward needs per step: the gates ``r|z``
    ``[K, T, B, 2H]``, the candidate ``n`` and the recurrent candidate term ``W_hn h + b_hn`` (``[K, T, B, H]``).
    """
    hid = h.shape[-1]
    bias = b_hh.unsqueeze(1)
    outs, gates, cands, ghns = [], [], [], []
    for t, g in enumerate(gi.unbind(1)):
        if resets[t]:
            h = h * keep[:, t]
        gh = torch.baddbmm(bias, h, w_hh)  # [K, B, 3H]
        rz = torch.add(g[..., : 2 * hid], gh[..., : 2 * hid]).sigmoid_()
        r, z = rz[..., :hid], rz[..., hid:]
        gh_n = gh[..., 2 * hid :]
        n = torch.addcmul(g[..., 2 * hid :], r, gh_n).tanh_()
        h = torch.lerp(n, h, z)  # (1 - z) n + z h
        outs.append(h)
        if keep_gh:
            gates.append(rz)
            cands.append(n)
            ghns.append(gh_n)
    hs = torch.stack(outs, dim=1)
    if not keep_gh:
        return hs, None
    return hs, (torch.stack(gates, dim=1), torch.stack(cands, dim=1), torch.stack(ghns, dim=1))


class GRUScan(torch.autograd.Function):
    """:func:`gru_scan_forward` with a backward that forms the weight gradient in one matmul.

    The forward keeps the gate activations, so the backward recomputes none of them, and the per-step
    gradients go straight into preallocated ``[K, T, ...]`` buffers (no stacking or concatenation).
    """

    @staticmethod
    def forward(ctx, gi, h0, w_hh, b_hh, keep, resets):  # noqa: D102
        hs, (rz, n, gh_n) = gru_scan_forward(gi, h0, w_hh, b_hh, keep, resets, keep_gh=True)
        ctx.resets = resets
        ctx.save_for_backward(h0, w_hh, keep, hs, rz, n, gh_n)
        return hs

    @staticmethod
    @once_differentiable
    def backward(ctx, d_hs):  # noqa: D102
        h0, w_hh, keep, hs, rz, n, gh_n = ctx.saved_tensors
        resets = ctx.resets
        k, t_len, b, hid = hs.shape
        h_prev = previous_states(h0, hs, keep, resets)  # the h each step consumed (after its reset)
        r, z = rz[..., :hid], rz[..., hid:]
        # Local derivatives for all steps at once, written into m = [d r-pre, d z-pre, d n-pre * r] per dh.
        one_minus_z = 1.0 - z
        d_an = torch.addcmul(one_minus_z, one_minus_z * n, n, value=-1.0)  # (1 - z)(1 - n^2)
        m = torch.empty(k, t_len, b, 3, hid, dtype=hs.dtype, device=hs.device)
        torch.mul(d_an * gh_n, torch.addcmul(r, r, r, value=-1.0), out=m[..., 0, :])  # * r (1 - r)
        torch.mul(h_prev - n, z * one_minus_z, out=m[..., 1, :])
        torch.mul(d_an, r, out=m[..., 2, :])
        w_t = w_hh.transpose(1, 2).contiguous()
        d_gh = torch.empty(k, t_len, b, 3 * hid, dtype=hs.dtype, device=hs.device)
        d_h = torch.empty_like(hs)
        carry = None
        for t in range(t_len - 1, -1, -1):
            dh = d_hs[:, t] if carry is None else torch.add(d_hs[:, t], carry, out=d_h[:, t])
            if carry is None:
                d_h[:, t] = dh
            dgh = torch.mul(dh.unsqueeze(-2), m[:, t], out=d_gh[:, t].view(k, b, 3, hid)).view(k, b, 3 * hid)
            carry = torch.baddbmm(dh * z[:, t], dgh, w_t)
            if resets[t]:
                carry = carry * keep[:, t]
        d_w = torch.bmm(h_prev.reshape(k, t_len * b, hid).transpose(1, 2), d_gh.view(k, t_len * b, -1))
        d_b = d_gh.sum(dim=(1, 2))
        # d gi equals d gh on the r, z gates; on the candidate it lacks the factor r: overwrite in place.
        torch.mul(d_h, d_an, out=d_gh[..., 2 * hid :])
        return d_gh, carry, d_w, d_b, None, None


class GRUEncoder(StackedCellEncoder):
    """``num_layers`` (default 4) GRU layers of width ``hidden_size``; features = top layer's ``h_t``.

    State: ``{"h": [K, B, layers, H]}``.
    """

    name = "gru"
    gates = 3
    state_keys = ("h",)

    def _scan(
        self, cell: GateWeights, gi: Tensor, keep: Tensor, resets: list[bool], carried: tuple[Tensor, ...]
    ) -> tuple[Tensor, tuple[Tensor, ...]]:
        (h0,) = carried
        # The recurrence (and its hand-written backward) is fp32 in rollout and update alike: under bf16
        # autocast only the input projections run in bf16, so both paths stay the same function.
        with autocast_off(gi.device.type):
            gi, h0 = gi.float(), h0.float()
            if needs_grad(gi, h0, cell.weight_hh, cell.bias_hh):
                hs = GRUScan.apply(gi, h0, cell.weight_hh, cell.bias_hh, keep, resets)
            else:
                hs, _ = gru_scan_forward(gi, h0, cell.weight_hh, cell.bias_hh, keep, resets)
        return hs, (hs[:, -1],)


register_encoder("gru")(GRUEncoder)
