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

import dataclasses
import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from sensorppo.nn.ensemble import SeedInit

State = dict[str, Tensor]


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


@dataclass(frozen=True)
class CommonConfig:
    """Settings every encoder reads; ``None`` means the encoder's paper default.

    Each encoder registers its own config class (this one or a subclass with its knobs); the flat
    :data:`sensorppo.encoders.EncoderConfig` that ``TrainConfig.arch``, the flags and ``config.json`` use is
    composed from all of them, and each encoder receives only its own fields (:func:`encoder_config`).
    """

    hidden_size: int = 128
    """Width of the encoder (d_model for attention models)."""
    num_layers: int | None = None
    """Layers / blocks; default per encoder (MLP 2, GRU/LSTM/LRU 4, attention models 2, Mamba/LinOSS 2)."""
    dropout: float | None = None
    """Encoder dropout in PPO updates; default per encoder (Transformer/UniTS 0.1, others 0). Rollouts never use it."""

    def check(self) -> None:
        """Raise ValueError naming a setting out of range (subclasses extend it for their knobs)."""
        _require(self.hidden_size >= 1, f"hidden_size must be >= 1, got {self.hidden_size}")
        _require(self.num_layers is None or self.num_layers >= 1, f"num_layers must be >= 1, got {self.num_layers}")
        _require(self.dropout is None or 0.0 <= self.dropout < 1.0, f"dropout must be in [0, 1), got {self.dropout}")


@dataclass(frozen=True)
class AttentionConfig(CommonConfig):
    """Knobs of the attention encoders (Transformer, GTrXL, UniTS)."""

    num_heads: int = 2
    """Attention heads (Transformer, GTrXL, UniTS)."""
    ff_size: int | None = None
    """Feed-forward width of attention blocks; default 4 x hidden_size (PyTorch's layer default is 2048;
    UniTS: 8 x hidden_size)."""

    def check(self) -> None:
        super().check()
        _require(self.num_heads >= 1 and self.hidden_size % self.num_heads == 0,
                 f"num_heads ({self.num_heads}) must be >= 1 and divide hidden_size ({self.hidden_size})")


@dataclass(frozen=True)
class WindowConfig(AttentionConfig):
    """Knobs of the windowed attention encoders (Transformer, UniTS)."""

    window: int = 16
    """History length L of the windowed encoders (Transformer, UniTS). The paper gives none: 16 (one training
    segment) is this project's choice."""

    def check(self) -> None:
        super().check()
        _require(self.window >= 1, f"window must be >= 1, got {self.window}")


@dataclass(frozen=True)
class StateSpaceConfig(CommonConfig):
    """Knobs of the state-space encoders (LRU, Mamba, LinOSS)."""

    state_size: int | None = None
    """State size of SSMs (LRU N defaults to hidden; Mamba d_state 16; LinOSS P defaults to hidden)."""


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


EncoderFactory = Callable[[SeedInit, int, Any], Encoder]


@dataclass(frozen=True)
class _Registered:
    factory: EncoderFactory
    config: type[CommonConfig]


_REGISTRY: dict[str, _Registered] = {}


def register_encoder(name: str, config: type[CommonConfig] = CommonConfig
                     ) -> Callable[[EncoderFactory], EncoderFactory]:
    """Class decorator: make an encoder constructible by ``--encoder NAME``, configured by ``config``.

    ``config`` is :class:`CommonConfig` or a frozen dataclass subclass holding the encoder's own knobs; the
    factory is called as ``factory(seed_init, in_dim, config_instance)``.
    """
    if not (isinstance(config, type) and issubclass(config, CommonConfig) and dataclasses.is_dataclass(config)):
        raise TypeError(f"encoder {name!r}: config must be a dataclass subclass of CommonConfig, got {config!r}")

    def deco(factory: EncoderFactory) -> EncoderFactory:
        if name in _REGISTRY:
            raise ValueError(f"encoder {name!r} registered twice")
        _REGISTRY[name] = _Registered(factory, config)
        return factory

    return deco


def known_encoders() -> list[str]:
    _import_all()
    return sorted(_REGISTRY)


def _registered(name: str) -> _Registered:
    _import_all()
    if name not in _REGISTRY:
        raise ValueError(f"unknown encoder {name!r}; known encoders: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name]


def encoder_config_class(name: str) -> type[CommonConfig]:
    """The config class encoder ``name`` registered."""
    return _registered(name).config


def encoder_config(name: str, cfg: CommonConfig) -> CommonConfig:
    """Encoder ``name``'s own config, taken from ``cfg`` (the composed config or one holding its fields)."""
    cls = encoder_config_class(name)
    if type(cfg) is cls:
        return cfg
    try:
        return cls(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(cls)})
    except AttributeError as err:
        raise TypeError(f"encoder {name!r} needs a {cls.__name__}; {type(cfg).__name__} lacks {err.name!r}") from None


def build_encoder(name: str, seed_init: SeedInit, in_dim: int, cfg: CommonConfig) -> Encoder:
    """Construct encoder ``name`` for ``in_dim`` input features; unknown names list the known ones."""
    return _registered(name).factory(seed_init, in_dim, encoder_config(name, cfg))


def compose_encoder_config() -> type[CommonConfig]:
    """One flat frozen dataclass holding every registered encoder's fields (the ``arch`` of a run).

    It subclasses every registered config class, so field docs (and flags) come from where each field is
    declared. A field name two unrelated configs declare with different types or defaults is an error.
    """
    classes = list(dict.fromkeys(r.config for _, r in sorted(_REGISTRY.items())))
    seen: dict[str, tuple[type, dataclasses.Field]] = {}
    for cls in classes:
        for f in dataclasses.fields(cls):
            if f.name in seen:
                other_cls, other = seen[f.name]
                if other is not f and (other.type, other.default, other.default_factory) != (
                        f.type, f.default, f.default_factory):
                    raise TypeError(f"encoder configs {other_cls.__name__} and {cls.__name__} both declare "
                                    f"{f.name!r} differently; give one of them another name")
            else:
                seen[f.name] = (cls, f)
    # Most specific first so the MRO is consistent (a subclass before its bases).
    bases = tuple(c for c in classes if not any(o is not c and issubclass(o, c) for o in classes)) or (CommonConfig,)
    composed = dataclasses.make_dataclass("EncoderConfig", [], bases=bases, frozen=True)
    composed.__module__ = "sensorppo.encoders"
    composed.__doc__ = ("Architecture settings of every encoder in one flat config; None means the encoder's paper "
                        "default. Composed from the encoders' registered configs.")
    return composed


def _import_all() -> None:
    # Encoders are plugins that register themselves on import; the package's __init__ discovers and imports
    # them. Named by string: this module is below the plugins (they import it), so it never imports them.
    importlib.import_module("sensorppo.encoders")


def default(value, fallback):
    """``value`` unless it is None."""
    return fallback if value is None else value


def zeros_state(k: int, batch: int, **shapes: tuple[int, ...]) -> State:
    """A state dict of zero tensors ``[k, batch, *shape]`` per name."""
    return {name: torch.zeros(k, batch, *shape) for name, shape in shapes.items()}
