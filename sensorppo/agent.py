"""The PPO agent: encoder(s) feeding an actor head and a critic head, K seeds at once.

The actor head is chosen by the env's action space (``action_space``):

- ``box`` (continuous): a Gaussian whose mean is the head's output and whose log std is a
  state-independent parameter (CleanRL's ``ppo_continuous_action``);
- ``discrete`` (``gymnasium.spaces.Discrete(n)``): a categorical over the n actions whose logits are the
  head's output (CleanRL's ``ppo.py``: ``Categorical(logits=...)``, no log std parameter); the
  deterministic action is the argmax of the logits.

The head sits after the encoder, so every encoder gets either head unchanged. Two architecture presets:

- ``paper``: one shared encoder (any registered name) -> actor head (linear, orthogonal 0.01) and critic
  head (linear, orthogonal 1.0).
- ``cleanrl``: separate actor and critic encoders (CleanRL's 64-64 tanh MLPs when the encoder is ``mlp``),
  same heads; used to check the PPO core against CleanRL's published returns.

All tensors are ``[T, K, B, ...]`` (see :mod:`sensorppo.encoders.base`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from sensorppo.devices import encoder_autocast, to_device
from sensorppo.encoders import EncoderConfig, State, build_encoder
from sensorppo.nn.ensemble import EnsembleLinear, SeedInit, constant, orthogonal

if TYPE_CHECKING:  # the config names an agent; the agent only reads the config it is given
    from sensorppo.config import TrainConfig

LOG_2PI = math.log(2 * math.pi)
ACTION_SPACES = ("box", "discrete")
"""Action-space kinds: ``box`` (flat continuous Box, Gaussian head), ``discrete`` (Discrete(n), categorical head)."""


class Agent(nn.Module):
    """Encoder(s) + actor head (Gaussian mean, or categorical logits) + critic head, for K seeds.

    ``act_dim`` is the action size for ``box`` and the number of actions n (the logits' width) for
    ``discrete``."""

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
        action_space: str = "box",
    ):
        super().__init__()
        arch = arch or EncoderConfig()
        if preset not in ("paper", "cleanrl"):
            raise ValueError(f"unknown preset {preset!r}; known: cleanrl, paper")
        if action_space not in ACTION_SPACES:
            raise ValueError(f"unknown action_space {action_space!r}; known: {', '.join(ACTION_SPACES)}")
        self.action_space = action_space
        self.discrete = action_space == "discrete"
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
        # Gaussian only; the categorical head has no parameter besides its logits layer (made last, so the
        # weights drawn before it are the same for both heads).
        self.log_std = None if self.discrete else si.param((act_dim,), constant(init_log_std))
        self.precision = precision  # fp32, or bf16 autocast around the encoders only

    @property
    def device(self) -> torch.device:
        return self.actor_head.weight.device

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
        """Returns ``(actor output [T,K,B,A], value [T,K,B], new state)``: the actor output is the Gaussian
        mean (box) or the logits (discrete)."""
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
        """The actor output alone (Gaussian mean, or logits for discrete; :meth:`deterministic` turns it
        into the evaluation action)."""
        feat, st = self._encode(self.actor_encoder, x, self._split(state, "a/"), episode_start)
        new_state = dict(state)
        new_state.update({f"a/{k}": v for k, v in st.items()})
        return self._heads(self.actor_head, feat), new_state

    def value(self, x: Tensor, state: State, episode_start: Tensor) -> tuple[Tensor, State]:
        """Critic value ``[T, K, B]``."""
        _, value, new_state = self.forward(x, state, episode_start)
        return value, new_state

    # ---- action distributions, without torch.distributions objects on the hot path ----
    def std_view(self, mean: Tensor) -> Tensor:
        """log std ``[K, A]`` shaped to broadcast against ``mean [T, K, B, A]``."""
        return self.log_std.view(1, self.k, *([1] * (mean.dim() - 3)), self.act_dim)

    def log_prob(self, out: Tensor, action: Tensor) -> Tensor:
        """Log-probability of ``action`` under the actor output ``out [..., A]``: Gaussian for box
        (``action [..., A]``), ``Categorical(logits=out)`` for discrete (``action [...]`` integers):
        ``log_softmax(logits)[action]``."""
        if self.discrete:
            return torch.log_softmax(out, -1).gather(-1, action.long().unsqueeze(-1)).squeeze(-1)
        log_std = self.std_view(out)
        z = (action - out) * torch.exp(-log_std)
        return (-0.5 * z.pow(2) - log_std - 0.5 * LOG_2PI).sum(-1)

    def entropy(self, out: Tensor) -> Tensor:
        """Entropy of the policy at actor output ``out [..., A]`` -> ``[...]``."""
        if self.discrete:  # Categorical(logits).entropy(): -sum p log p, with p log p = 0 where p = 0
            logp = torch.log_softmax(out, -1)
            return -(logp.exp() * logp.clamp(min=torch.finfo(logp.dtype).min)).sum(-1)
        log_std = self.std_view(out)
        return (0.5 + 0.5 * LOG_2PI + log_std).sum(-1).expand(out.shape[:-1])

    def deterministic(self, out: Tensor) -> Tensor:
        """The evaluation action: the mean (box) or the argmax of the logits (discrete, ``[...]`` int64)."""
        return out.argmax(-1) if self.discrete else out

    def rollout_noise(self, num_steps: int, generator: torch.Generator) -> Tensor:
        """One seed's sampling noise for a rollout, drawn on the CPU from its generator: standard normal
        ``[T, A]`` (box) or uniform ``[T, n]`` (discrete, turned into Gumbel noise by :meth:`sample`)."""
        if self.discrete:
            return torch.rand(num_steps, self.act_dim, generator=generator, device="cpu")
        return torch.randn(num_steps, self.act_dim, generator=generator, device="cpu")

    def sample(self, out: Tensor, noise: Tensor, std: Tensor | None = None) -> Tensor:
        """An action from actor output ``out [K, A]`` and noise of :meth:`rollout_noise`'s kind ``[K, A]``.

        Box: ``mean + std * noise`` (``std [K, A]``). Discrete: the Gumbel-max draw
        ``argmax(logits - log(-log u))``, an exact sample of ``Categorical(logits)`` from per-seed uniforms,
        so seed k's actions depend only on its own generator (``[K]`` int64)."""
        if self.discrete:
            u = noise.clamp(min=torch.finfo(noise.dtype).tiny, max=1.0 - torch.finfo(noise.dtype).eps)
            return (out - torch.log(-torch.log(u))).argmax(-1)
        return out + std * noise


def build_agent(cfg: TrainConfig, in_dim: int, act_dim: int) -> Agent:
    """The agent a config describes (weights initialized from the config's seeds)."""
    # UniTS splits its input into features and mask bits only when the mask is appended.
    arch = dataclasses.replace(cfg.arch, units_has_mask=cfg.mask_appended)
    return Agent(cfg.seeds, in_dim, act_dim, encoder=cfg.encoder, arch=arch, preset=cfg.preset,
                 init_log_std=cfg.init_log_std, precision=cfg.precision, action_space=cfg.action_space)
