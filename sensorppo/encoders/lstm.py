"""Stacked LSTM encoder (PyTorch's ``nn.LSTM`` equations, gate order i, f, g, o).

Per layer, with ``h <- (1 - d_t) h`` and ``c <- (1 - d_t) c`` applied first:

    [i, f, g, o] = W_i x + b_i + W_h h + b_h
    c' = sigma(f) * c + sigma(i) * tanh(g)
    h' = sigma(o) * tanh(c')

See docs/encoders/lstm.md for the init (forget-gate bias 1.0) and the choices made.
"""

from __future__ import annotations

import torch
from torch import Tensor

from sensorppo.encoders._recurrent import GateWeights, StackedCellEncoder
from sensorppo.encoders.base import register_encoder
from sensorppo.nn.ensemble import InitFn

FORGET_BIAS = 1.0
"""Initial forget-gate bias (put in ``bias_ih``; ``bias_hh`` starts at zero, so the sum is 1.0)."""


def _forget_bias_init(value: float) -> InitFn:
    def fn(t: Tensor, g: torch.Generator) -> None:
        t.zero_()
        t.chunk(4)[1].fill_(value)

    return fn


class LSTMEncoder(StackedCellEncoder):
    """``num_layers`` (default 4) LSTM layers of width ``hidden_size``; features = top layer's ``h_t``.

    State: ``{"h": [K, B, layers, H], "c": [K, B, layers, H]}``.
    """

    name = "lstm"
    gates = 4
    state_keys = ("h", "c")

    def _bias_ih_init(self) -> InitFn:
        return _forget_bias_init(FORGET_BIAS)

    def _input_bias(self, cell: GateWeights) -> Tensor:
        # Every LSTM gate is a plain sum, so both biases fold into the batched input projection.
        return cell.bias_ih + cell.bias_hh

    def _scan(
        self, cell: GateWeights, gi: Tensor, keep: Tensor, resets: list[bool], carried: tuple[Tensor, ...]
    ) -> tuple[Tensor, tuple[Tensor, ...]]:
        h, c = carried
        hid = self.hidden_size
        w_hh = cell.weight_hh
        outs = []
        for t, reset in enumerate(resets):
            if reset:
                h = h * keep[:, t]
                c = c * keep[:, t]
            gates = torch.baddbmm(gi[:, t], h, w_hh)  # [K, B, 4H]
            i_f = torch.sigmoid(gates[..., : 2 * hid])
            g = torch.tanh(gates[..., 2 * hid : 3 * hid])
            o = torch.sigmoid(gates[..., 3 * hid :])
            c = torch.addcmul(i_f[..., hid:] * c, i_f[..., :hid], g)
            h = o * torch.tanh(c)
            outs.append(h)
        return torch.stack(outs, dim=1), (h, c)


register_encoder("lstm")(LSTMEncoder)
