"""Stacked GRU encoder (paper appendix "GRU and LRU Specifics"; PyTorch's ``nn.GRU`` equations).

Per layer, with ``h <- (1 - d_t) h`` applied first:

    r = sigma(W_ir x + b_ir + W_hr h + b_hr)
    z = sigma(W_iz x + b_iz + W_hz h + b_hz)
    n = tanh(W_in x + b_in + r * (W_hn h + b_hn))
    h' = (1 - z) * n + z * h

See docs/encoders/gru.md for the init and the choices made.
"""

from __future__ import annotations

import torch
from torch import Tensor

from sensorppo.encoders._recurrent import GateWeights, StackedCellEncoder
from sensorppo.encoders.base import register_encoder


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
        (h,) = carried
        hid = self.hidden_size
        w_hh = cell.weight_hh
        b_hh = cell.bias_hh.unsqueeze(1)
        outs = []
        # unbind/split (not indexing) so that autograd gathers the step gradients in one node each
        gi_rz, gi_n = gi.split([2 * hid, hid], dim=-1)
        for t, (g_rz, g_n) in enumerate(zip(gi_rz.unbind(1), gi_n.unbind(1), strict=True)):
            if resets[t]:
                h = h * keep[:, t]
            gh_rz, gh_n = torch.baddbmm(b_hh, h, w_hh).split([2 * hid, hid], dim=-1)
            r, z = torch.sigmoid(g_rz + gh_rz).chunk(2, dim=-1)
            n = torch.tanh(torch.addcmul(g_n, r, gh_n))
            h = torch.lerp(n, h, z)  # (1 - z) n + z h
            outs.append(h)
        return torch.stack(outs, dim=1), (h,)


register_encoder("gru")(GRUEncoder)
