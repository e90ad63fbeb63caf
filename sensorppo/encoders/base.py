"""The one encoder interface every model sits behind, and the name registry.

Shapes (K = seeds in the process, B = batch per seed, T = time):

- ``x``: ``[T, K, B, D]`` float observations (masked features followed by the mask).
- ``episode_start``: ``[T, K, B]`` bool; True where ``x[t]`` is the first observation of an episode.
  The encoder resets its carried state *before* consuming that step.
- ``state``: ``dict[str, Tensor]``, every tensor shaped ``[K, B, ...]``; ``{}`` for stateless encoders.
- returns ``(features [T, K, B, out_dim], new_state)``.

The invariant every encoder is tested on: feeding a sequence one step at a time gives the same
features as feeding it whole (episode starts included), to ~1e-5.

Class attributes that the trainer reads:

- ``stateless``: True for encoders with no carried state (MLP); trained on shuffled single steps.
- ``needs_burn_in``: True when the carried state depends on the weights (hidden states, per-layer
  memories), so PPO re-runs the ``burn_in`` preceding steps before each segment (``burn_in="exact"``:
  ``state_horizon`` steps, which rebuilds a bounded-horizon state such as GTrXL's memories exactly).
  Windowed encoders carry raw observations only, which do not depend on the weights, so they need none.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from sensorppo.nn.ensemble import SeedInit

State = dict[str, Tensor]


@dataclass(frozen=True)
class EncoderConfig:
    """Architecture settings shared by all encoders; ``None`` means the encoder's paper default."""

    hidden_size: int = 128
    """Width of the encoder (d_model for attention models)."""
    num_layers: int | None = None
    """Layers / blocks; default per encoder (MLP 2, GRU/LSTM/LRU 4, attention models 2, Mamba/LinOSS 2)."""
    num_heads: int = 2
    """Attention heads (Transformer, GTrXL, UniTS)."""
    ff_size: int | None = None
    """Feed-forward width of attention blocks; default 4 x hidden_size (PyTorch's layer default is 2048;
    UniTS: 8 x hidden_size)."""
    dropout: float | None = None
    """Encoder dropout in PPO updates; default per encoder (Transformer/UniTS 0.1, others 0). Rollouts never use it."""
    activation: str = "tanh"
    """Activation of the MLP encoder."""
    window: int = 16
    """History length L of the windowed encoders (Transformer, UniTS). The paper gives none: 16 (one training
    segment) is this project's choice."""
    memory_len: int = 8
    """GTrXL memory length (detached per-layer hidden states)."""
    gate_bias: float = 2.0
    """GTrXL GRU-gate bias b_g (2.0 as in the GTrXL paper; 0 as in some PPO references)."""
    prompt_tokens: int = 6
    """UniTS learnable prompt tokens per variable."""
    units_instance_norm: str = "none"
    """UniTS per-window instance norm: none | masked | detached (see docs/encoders/units.md)."""
    units_has_mask: bool = True
    """UniTS: the input is [features; mask] (set from the run's append_mask); False: no mask half."""
    units_mask_as_channel: bool = True
    """UniTS: one variable per sensor with a (value, mask) 2-channel patch; False: every input column is a variable."""
    units_pool: str = "flatten"
    """UniTS output: flatten (learned projection of the V*D per-variable features) | mean."""
    units_checkpoint_windows: int = 0
    """UniTS: if > 0, training passes recompute activations in backward, this many windows per seed at a time
    (memory ~ K*c windows, about +30% time); 0 = keep them."""
    transformer_align: str = "right"
    """Transformer window slot alignment: right ("now" is slot L-1) | left (valid tokens first, the paper's
    rolled buffer)."""
    lru_r_min: float = 0.9
    lru_r_max: float = 0.999
    lru_max_phase: float = 6.28
    state_size: int | None = None
    """State size of SSMs (LRU N defaults to hidden; Mamba d_state 16; LinOSS P defaults to hidden)."""
    lstm_forget_bias: float = 1.0
    """Initial LSTM forget-gate bias (b_if + b_hf), 1.0 as in Jozefowicz et al. 2015."""
    mamba_expand: int = 2
    mamba_d_conv: int = 4
    linoss_discretization: str = "im"
    """LinOSS discretization: im (implicit, default, dissipative) | imex (symplectic)."""


class Encoder(nn.Module):
    """Base class: subclasses set ``out_dim`` and implement ``initial_state`` and ``forward``."""

    stateless: bool = False
    needs_burn_in: bool = True
    state_horizon: int | None = None
    """Past steps the carried state is a function of (GTrXL: layers x memory); None when it is the whole
    past. ``--burn-in exact`` re-runs this many steps."""
    out_dim: int

    def initial_state(self, batch: int) -> State:
        """Zero state for ``batch`` streams per seed (each tensor ``[K, batch, ...]``)."""
        raise NotImplementedError

    def forward(self, x: Tensor, state: State, episode_start: Tensor) -> tuple[Tensor, State]:
        raise NotImplementedError


EncoderFactory = Callable[[SeedInit, int, EncoderConfig], Encoder]
_REGISTRY: dict[str, EncoderFactory] = {}


def register_encoder(name: str) -> Callable[[EncoderFactory], EncoderFactory]:
    """Class decorator: make an encoder constructible by ``--encoder NAME``."""

    def deco(factory: EncoderFactory) -> EncoderFactory:
        if name in _REGISTRY:
            raise ValueError(f"encoder {name!r} registered twice")
        _REGISTRY[name] = factory
        return factory

    return deco


def known_encoders() -> list[str]:
    _import_all()
    return sorted(_REGISTRY)


def build_encoder(name: str, seed_init: SeedInit, in_dim: int, cfg: EncoderConfig) -> Encoder:
    """Construct encoder ``name`` for ``in_dim`` input features; unknown names list the known ones."""
    _import_all()
    if name not in _REGISTRY:
        raise ValueError(f"unknown encoder {name!r}; known encoders: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name](seed_init, in_dim, cfg)


def _import_all() -> None:
    # Encoders register themselves on import; importing the package pulls every module in.
    import sensorppo.encoders  # noqa: F401


def default(value, fallback):
    """``value`` unless it is None."""
    return fallback if value is None else value


def zeros_state(k: int, batch: int, **shapes: tuple[int, ...]) -> State:
    """A state dict of zero tensors ``[k, batch, *shape]`` per name."""
    return {name: torch.zeros(k, batch, *shape) for name, shape in shapes.items()}
