"""Shared pieces of the stacked recurrent encoders (GRU, LSTM, LRU).

- argument checks that name what was wrong and what is allowed;
- :class:`GateWeights`: one layer's per-seed input/recurrent weights with the gates side by side;
- :class:`StackedCellEncoder`: the layer-by-layer driver of GRU and LSTM. Each layer computes its
  input-to-hidden projection for all T steps in one batched matmul, then loops over T for the
  hidden-to-hidden part only.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from sensorppo.encoders.base import CommonConfig, Encoder, State, default, zeros_state
from sensorppo.nn.dropout import Dropout
from sensorppo.nn.ensemble import InitFn, SeedInit, constant, orthogonal

# ---- argument checks ----


def check_sizes(name: str, in_dim: int, hidden: int, layers: int, dropout: float) -> None:
    """Reject sizes an encoder cannot be built with."""
    if in_dim < 1:
        raise ValueError(f"{name}: in_dim must be >= 1, got {in_dim}")
    if hidden < 1:
        raise ValueError(f"{name}: hidden_size must be >= 1, got {hidden}")
    if layers < 1:
        raise ValueError(f"{name}: num_layers must be >= 1, got {layers}")
    if not 0.0 <= dropout < 1.0:
        raise ValueError(f"{name}: dropout must be in [0, 1), got {dropout}")


def check_inputs(name: str, x: Tensor, episode_start: Tensor, k: int, in_dim: int) -> None:
    """``x`` must be ``[T, K, B, in_dim]`` and ``episode_start`` a bool ``[T, K, B]``."""
    if x.dim() != 4 or x.shape[0] < 1 or x.shape[1] != k or x.shape[3] != in_dim:
        raise ValueError(f"{name}: x must be [T >= 1, K={k}, B, D={in_dim}], got {list(x.shape)}")
    if episode_start.shape != x.shape[:3] or episode_start.dtype != torch.bool:
        raise ValueError(
            f"{name}: episode_start must be a bool tensor shaped {list(x.shape[:3])}, "
            f"got {episode_start.dtype} {list(episode_start.shape)}"
        )


def check_state(name: str, state: State, k: int, batch: int, shapes: dict[str, tuple[int, ...]]) -> None:
    """``state`` must hold exactly the keys of ``shapes``, each ``[K, batch, *shape]``."""
    if set(state) != set(shapes):
        raise ValueError(f"{name}: state keys must be {sorted(shapes)}, got {sorted(state)}")
    for key, shape in shapes.items():
        want = (k, batch, *shape)
        if tuple(state[key].shape) != want:
            raise ValueError(f"{name}: state[{key!r}] must be {list(want)}, got {list(state[key].shape)}")


def reset_plan(episode_start: Tensor) -> tuple[Tensor, list[bool]]:
    """``keep = 1 - d`` as float ``[K, T, B, 1]`` and, per step, whether any stream resets there.

    The per-step flags let the time loops skip the multiply on steps without any reset (most of them).
    """
    keep = (~episode_start).transpose(0, 1).unsqueeze(-1).float()
    return keep, reset_flags(episode_start.flatten(1).any(dim=1))


def reset_flags(any_start: Tensor) -> list[bool]:
    """Per-step "some stream resets here" flags ``[T]`` as Python bools, read on the CPU only.

    Reading them from a GPU would wait for the device on every forward; there every step is flagged, and
    the multiply by ``keep`` (exactly 1.0 where nothing resets) runs on each step instead: the same numbers.
    """
    if any_start.device.type == "cpu":
        return any_start.tolist()
    return [True] * any_start.shape[0]


def needs_grad(*tensors: Tensor) -> bool:
    """Whether autograd will record an op on ``tensors`` (else the plain forward loop is used)."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def previous_states(h0: Tensor, hs: Tensor, keep: Tensor, resets: list[bool]) -> Tensor:
    """The state each step consumed, after its reset: ``(1 - d_t) h_{t-1}`` as ``[K, T, B, ...]``."""
    prev = torch.cat([h0.unsqueeze(1), hs[:, :-1]], dim=1)
    return prev * keep if any(resets) else prev


# ---- weights ----


def gate_blocks(gates: int, block: InitFn) -> InitFn:
    """Init a ``[in, gates*H]`` slice block by block, so each gate's ``[in, H]`` matrix gets ``block``."""

    def fn(t: Tensor, g: torch.Generator) -> None:
        for part in t.chunk(gates, dim=-1):
            block(part, g)

    return fn


class GateWeights(nn.Module):
    """One recurrent layer's per-seed weights, gates concatenated along the output axis.

    ``weight_ih`` ``[K, in, G*H]``, ``weight_hh`` ``[K, H, G*H]``, ``bias_ih``/``bias_hh`` ``[K, G*H]``:
    the transposes of PyTorch's ``weight_ih_l*`` / ``weight_hh_l*`` with the same gate order, so the
    two biases play the same roles as in ``nn.GRU`` / ``nn.LSTM``.
    """

    def __init__(
        self,
        seed_init: SeedInit,
        in_dim: int,
        hidden: int,
        gates: int,
        bias_ih_init: InitFn,
        bias_hh_init: InitFn,
    ):
        super().__init__()
        self.in_dim = in_dim
        block = orthogonal(1.0)
        self.weight_ih = seed_init.param((in_dim, gates * hidden), gate_blocks(gates, block))
        self.weight_hh = seed_init.param((hidden, gates * hidden), gate_blocks(gates, block))
        self.bias_ih = seed_init.param((gates * hidden,), bias_ih_init)
        self.bias_hh = seed_init.param((gates * hidden,), bias_hh_init)

    def project_inputs(self, inp: Tensor, bias: Tensor) -> Tensor:
        """``inp @ weight_ih + bias`` for ``inp`` ``[K, T, B, in]`` in one batched matmul."""
        k, t, b, _ = inp.shape
        out = torch.baddbmm(bias.unsqueeze(1), inp.reshape(k, t * b, self.in_dim), self.weight_ih)
        return out.view(k, t, b, -1)


class StackedCellEncoder(Encoder):
    """Stacked recurrent cells; subclasses set ``name``/``gates``/``state_keys`` and implement ``_scan``.

    Layer ``l`` consumes the output sequence of layer ``l-1`` (dropout in between in train mode only);
    the reset ``h <- (1 - d_t) h`` is applied in every layer before consuming step t. The output is the
    top layer's ``h_t``.
    """

    name = "stacked"
    gates = 1
    state_keys: tuple[str, ...] = ("h",)
    needs_burn_in = True

    def __init__(self, seed_init: SeedInit, in_dim: int, cfg: CommonConfig):
        super().__init__()
        self.k = seed_init.k
        self.in_dim = in_dim
        self.hidden_size = cfg.hidden_size
        self.num_layers = default(cfg.num_layers, 4)
        self.dropout = float(default(cfg.dropout, 0.0))
        check_sizes(self.name, in_dim, self.hidden_size, self.num_layers, self.dropout)
        self.drop = Dropout(self.dropout)  # between layers, from the per-seed dropout streams
        self.cells = nn.ModuleList(
            GateWeights(
                seed_init,
                in_dim if layer == 0 else self.hidden_size,
                self.hidden_size,
                self.gates,
                self._bias_ih_init(cfg),
                constant(0.0),
            )
            for layer in range(self.num_layers)
        )
        self.out_dim = self.hidden_size

    def _bias_ih_init(self, cfg: CommonConfig) -> InitFn:
        """Init of ``bias_ih`` (``bias_hh`` always starts at zero)."""
        return constant(0.0)

    def initial_state(self, batch: int) -> State:
        shape = (self.num_layers, self.hidden_size)
        return zeros_state(self.k, batch, **{key: shape for key in self.state_keys})

    def _input_bias(self, cell: GateWeights) -> Tensor:
        """The bias added to the batched input projection."""
        return cell.bias_ih

    def _scan(
        self, cell: GateWeights, gi: Tensor, keep: Tensor, resets: list[bool], carried: tuple[Tensor, ...]
    ) -> tuple[Tensor, tuple[Tensor, ...]]:
        """Run one layer over T steps: ``gi`` ``[K, T, B, G*H]`` -> outputs ``[K, T, B, H]``, last state."""
        raise NotImplementedError

    def forward(self, x: Tensor, state: State, episode_start: Tensor) -> tuple[Tensor, State]:
        check_inputs(self.name, x, episode_start, self.k, self.in_dim)
        shape = (self.num_layers, self.hidden_size)
        check_state(self.name, state, self.k, x.shape[2], {key: shape for key in self.state_keys})
        keep, resets = reset_plan(episode_start)
        inp = x.transpose(0, 1)  # [K, T, B, D]: the seed axis leads for the batched matmuls
        finals: list[tuple[Tensor, ...]] = []
        for layer, cell in enumerate(self.cells):
            if layer > 0:
                inp = self.drop(inp)
            gi = cell.project_inputs(inp, self._input_bias(cell))
            carried = tuple(state[key][:, :, layer] for key in self.state_keys)
            inp, last = self._scan(cell, gi, keep, resets, carried)
            finals.append(last)
        new_state = {
            key: torch.stack([last[i] for last in finals], dim=2) for i, key in enumerate(self.state_keys)
        }
        return inp.transpose(0, 1), new_state
