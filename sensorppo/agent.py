"""The PPO agent: encoder(s) feeding a Gaussian actor head and a critic head, K seeds at once.

Two architecture presets:

- ``paper``: one shared encoder (any registered name) -> actor head (linear, orthogonal 0.01) and critic
  head (linear, orthogonal 1.0); the policy's log std is a state-independent parameter.
- ``cleanrl``: separate actor and critic encoders (CleanRL's 64-64 tanh MLPs when the encoder is ``mlp``),
  same heads; used to check the PPO core against CleanRL's published returns.

All tensors are ``[T, K, B, ...]`` (see :mod:`sensorppo.encoders.base`).
"""

from __future__ import annotations

import dataclasses
import math

import torch
from torch import Tensor, nn

from sensorppo.devices import encoder_autocast, to_device
from sensorppo.encoders import EncoderConfig, State, build_encoder
from sensorppo.nn.ensemble import EnsembleLinear, SeedInit, constant, orthogonal

LOG_2PI = math.log(2 * math.pi)


class Agent(nn.Module):
    """Encoder(s) + actor mean head + critic head + state-independent log std, for K seeds."""

    def __init__(
        self,
        seeds: list[int],
        in_dim: int,
        act_dim: int,
        encoder: str = "mlp",
        arch: EncoderConfig | None = None,
        preset: str = "paper",
        init_log_std: float = 0.0,
        precision: str = "fp32",
    ):
        super().__init__()
        arch = arch or EncoderConfig()
        if preset not in ("paper", "cleanrl"):
            raise ValueError(f"unknown preset {preset!r}; known: cleanrl, paper")
        self.seeds = [int(s) for s in seeds]
        self.k = len(seeds)
        self.act_dim = act_dim
        self.shared = preset == "paper"
        si = SeedInit(seeds)
        if preset == "cleanrl":
            arch = dataclasses.replace(arch, hidden_size=64, num_layers=2, activation="tanh")
        # Construction order is fixed (it decides which random draws each seed's weights get).
        self.actor_encoder = build_encoder(encoder, si, in_dim, arch)
        self.critic_encoder = None if self.shared else build_encoder(encoder, si, in_dim, arch)
        self.actor_head = EnsembleLinear(si, self.actor_encoder.out_dim, act_dim, weight_init=orthogonal(0.01))
        critic_width = self.actor_encoder.out_dim if self.shared else self.critic_encoder.out_dim
        self.critic_head = EnsembleLinear(si, critic_width, 1, weight_init=orthogonal(1.0))
        self.log_std = si.param((act_dim,), constant(init_log_std))
        self.precision = precision  # fp32, or bf16 autocast around the encoders only

    @property
    def device(self) -> torch.device:
        return self.log_std.device

    # ---- state ----
    @property
    def stateless(self) -> bool:
        return self.actor_encoder.stateless

    @property
    def needs_burn_in(self) -> bool:
        return self.actor_encoder.needs_burn_in

    def initial_state(self, batch: int) -> State:
        """Zero encoder state on the agent's device (made there: encoders create it with the default device)."""
        with torch.device(self.device):
            state = {f"a/{k}": v for k, v in self.actor_encoder.initial_state(batch).items()}
            if self.critic_encoder is not None:
                state.update({f"c/{k}": v for k, v in self.critic_encoder.initial_state(batch).items()})
        return to_device(state, self.device)

    def _encode(self, encoder: nn.Module, x: Tensor, state: State, episode_start: Tensor) -> tuple[Tensor, State]:
        """One encoder under the agent's precision; features and state come back in fp32."""
        if self.precision == "fp32":
            return encoder(x, state, episode_start)
        with encoder_autocast(self.precision, x.device):
            feat, new_state = encoder(x, state, episode_start)
        return feat.float(), {k: v.float() if v.is_floating_point() else v for k, v in new_state.items()}

    @staticmethod
    def _split(state: State, prefix: str) -> State:
        n = len(prefix)
        return {k[n:]: v for k, v in state.items() if k.startswith(prefix)}

    # ---- forward ----
    def forward(self, x: Tensor, state: State, episode_start: Tensor) -> tuple[Tensor, Tensor, State]:
        """Returns ``(action mean [T,K,B,A], value [T,K,B], new state)``."""
        feat_a, st_a = self._encode(self.actor_encoder, x, self._split(state, "a/"), episode_start)
        new_state = {f"a/{k}": v for k, v in st_a.items()}
        if self.critic_encoder is None:
            feat_c = feat_a
        else:
            feat_c, st_c = self._encode(self.critic_encoder, x, self._split(state, "c/"), episode_start)
            new_state.update({f"c/{k}": v for k, v in st_c.items()})
        mean = self._heads(self.actor_head, feat_a)
        value = self._heads(self.critic_head, feat_c).squeeze(-1)
        return mean, value, new_state

    @staticmethod
    def _heads(head: EnsembleLinear, feat: Tensor) -> Tensor:
        return head(feat.transpose(0, 1)).transpose(0, 1)

    def policy_mean(self, x: Tensor, state: State, episode_start: Tensor) -> tuple[Tensor, State]:
        """Deterministic action (the policy mean), used for evaluation."""
        feat, st = self._encode(self.actor_encoder, x, self._split(state, "a/"), episode_start)
        new_state = dict(state)
        new_state.update({f"a/{k}": v for k, v in st.items()})
        return self._heads(self.actor_head, feat), new_state

    def value(self, x: Tensor, state: State, episode_start: Tensor) -> tuple[Tensor, State]:
        """Critic value ``[T, K, B]``."""
        _, value, new_state = self.forward(x, state, episode_start)
        return value, new_state

    # ---- Gaussian policy, without torch.distributions objects on the hot path ----
    def std_view(self, mean: Tensor) -> Tensor:
        """log std ``[K, A]`` shaped to broadcast against ``mean [T, K, B, A]``."""
        return self.log_std.view(1, self.k, *([1] * (mean.dim() - 3)), self.act_dim)

    def log_prob(self, mean: Tensor, action: Tensor) -> Tensor:
        log_std = self.std_view(mean)
        z = (action - mean) * torch.exp(-log_std)
        return (-0.5 * z.pow(2) - log_std - 0.5 * LOG_2PI).sum(-1)

    def entropy(self, mean: Tensor) -> Tensor:
        log_std = self.std_view(mean)
        return (0.5 + 0.5 * LOG_2PI + log_std).sum(-1).expand(mean.shape[:-1])
