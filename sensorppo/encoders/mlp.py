"""MLP encoder: the Markov baseline (no memory). Paper size: hidden 128; CleanRL's: 64-64 tanh."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor, nn

from sensorppo.encoders.base import CommonConfig, Encoder, State, default, register_encoder
from sensorppo.nn.ensemble import EnsembleLinear, SeedInit, activation


@dataclass(frozen=True)
class MLPConfig(CommonConfig):
    """The MLP encoder's knobs."""

    activation: str = "tanh"
    """Activation of the MLP encoder."""


class MLPEncoder(Encoder):
    """``num_layers`` x (EnsembleLinear -> activation), orthogonal(sqrt 2) init as in CleanRL."""

    stateless = True
    needs_burn_in = False

    def __init__(self, seed_init: SeedInit, in_dim: int, cfg: MLPConfig):
        super().__init__()
        self.k = seed_init.k
        layers: list[nn.Module] = []
        width = in_dim
        for _ in range(default(cfg.num_layers, 2)):
            layers += [EnsembleLinear(seed_init, width, cfg.hidden_size), activation(cfg.activation)]
            width = cfg.hidden_size
        self.net = nn.Sequential(*layers)
        self.out_dim = width

    def initial_state(self, batch: int) -> State:
        return {}

    def forward(self, x: Tensor, state: State, episode_start: Tensor) -> tuple[Tensor, State]:
        # [T, K, B, D] -> [K, T, B, D] so the seed axis leads for the ensemble matmuls.
        y = self.net(x.transpose(0, 1)).transpose(0, 1)
        return y, state


register_encoder("mlp", config=MLPConfig)(MLPEncoder)
