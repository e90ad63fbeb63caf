"""Linear Recurrent Unit encoder (Orvieto et al. 2023; ENCODERS.md section 1).

Dense(in -> H), then ``num_layers`` (default 4) blocks

    x -> LayerNorm -> LRU -> GELU -> dropout -> GLU -> dropout -> + x

with the LRU, per state channel n (complex, diagonal):

    lambda = exp(-exp(nu_log) + i exp(theta_log)),   B~ = diag(exp(gamma_log)) (B_re + i B_im)
    h_t = (1 - d_t) lambda * h_{t-1} + B~ u_t,         y_t = Re(C h_t) + D * u_t

Parameters are real; the recurrence runs in complex64. See docs/encoders/lru.md for the init, the
carried state layout and every choice made.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from sensorppo.devices import autocast_off
from sensorppo.encoders._recurrent import (
    check_inputs,
    check_sizes,
    check_state,
    reset_plan,
)
from sensorppo.encoders.base import Encoder, State, StateSpaceConfig, default, register_encoder, zeros_state
from sensorppo.nn.dropout import Dropout
from sensorppo.nn.ensemble import EnsembleLayerNorm, EnsembleLinear, InitFn, SeedInit, normal, seed_view

# flax's lecun_normal: truncated normal on [-2, 2] std, rescaled so the variance is 1 / fan_in.
_TRUNC_STD = 0.87962566103423978


def lecun_normal() -> InitFn:
    """flax ``nn.Dense`` default kernel init for an ``[in, out]`` slice (variance 1/fan_in, truncated)."""

    def fn(t: Tensor, g: torch.Generator) -> None:
        std = math.sqrt(1.0 / t.shape[-2]) / _TRUNC_STD
        nn.init.trunc_normal_(t, 0.0, std, -2.0 * std, 2.0 * std, generator=g)

    return fn


def _open_uniform(t: Tensor, g: torch.Generator) -> None:
    # U(0, 1]: the same law as U[0, 1) up to a null set, but never log(0) in the inits below.
    t.uniform_(0.0, 1.0, generator=g).neg_().add_(1.0)


def nu_log_init(r_min: float, r_max: float) -> InitFn:
    """``nu_log`` so that ``|lambda|^2 ~ U[r_min^2, r_max^2]`` (ring init)."""

    def fn(t: Tensor, g: torch.Generator) -> None:
        _open_uniform(t, g)
        t.copy_(torch.log(-0.5 * torch.log(t * (r_max**2 - r_min**2) + r_min**2)))

    return fn


def theta_log_init(max_phase: float) -> InitFn:
    """``theta_log`` so that ``arg lambda ~ U[0, max_phase]``."""

    def fn(t: Tensor, g: torch.Generator) -> None:
        _open_uniform(t, g)
        t.copy_(torch.log(max_phase * t))

    return fn


def linear_scan_forward(bu: Tensor, h: Tensor, lam: Tensor, keep: Tensor, resets: list[bool]) -> Tensor:
    """``h_t = (1 - d_t) lam * h_{t-1} + bu_t``; returns all ``h_t`` ``[K, T, B, N]``.

    ``bu`` ``[K, T, B, N]``, ``h`` ``[K, B, N]``, ``lam`` ``[K, N]``, ``keep = 1 - d`` ``[K, T, B, 1]``.
    """
    lam = lam.unsqueeze(1)
    states = []
    for t, b_t in enumerate(bu.unbind(1)):
        a = lam * keep[:, t] if resets[t] else lam
        h = torch.addcmul(b_t, a, h)
        states.append(h)
    return torch.stack(states, dim=1)


def check_lru_config(r_min: float, r_max: float, max_phase: float, state_size: int) -> None:
    """Reject ring settings that break the init (``|lambda| < 1`` keeps ``gamma`` away from 0)."""
    if not 0.0 <= r_min < r_max < 1.0:
        raise ValueError(f"lru: need 0 <= lru_r_min < lru_r_max < 1, got r_min={r_min}, r_max={r_max}")
    if not max_phase > 0.0:
        raise ValueError(f"lru: lru_max_phase must be > 0, got {max_phase}")
    if state_size < 1:
        raise ValueError(f"lru: state_size must be >= 1, got {state_size}")


class EnsembleLRU(nn.Module):
    """K independent LRUs of width ``H`` and complex state size ``N``.

    Parameters (leading seed axis K): ``nu_log``, ``theta_log``, ``gamma_log`` ``[K, N]``; ``D``
    ``[K, H]``; ``B`` ``[K, H, N, 2]`` and ``C`` ``[K, N, 2, H]``, which hold the reference's real and
    imaginary parts side by side (``B[k, :, :, 0] = B_re[k].T``, ``C[k, :, 1, :] = C_im[k].T``; see the
    ``B_re``/``B_im``/``C_re``/``C_im`` views). This layout makes ``B u`` and ``Re(C h)`` one real matmul
    each on ``torch.view_as_real`` data.
    """

    def __init__(self, seed_init: SeedInit, width: int, state_size: int, r_min: float, r_max: float,
                 max_phase: float):
        super().__init__()
        self.width = width
        self.state_size = state_size
        self.nu_log = seed_init.param((state_size,), nu_log_init(r_min, r_max))
        self.theta_log = seed_init.param((state_size,), theta_log_init(max_phase))
        # gamma = sqrt(1 - |lambda|^2) at init only; afterwards a free parameter (as in the reference).
        self.gamma_log = nn.Parameter(0.5 * torch.log1p(-torch.exp(-2.0 * torch.exp(self.nu_log.detach()))))
        self.B = seed_init.param((width, state_size, 2), normal(0.0, 1.0 / math.sqrt(2 * width)))
        self.C = seed_init.param((state_size, 2, width), normal(0.0, 1.0 / math.sqrt(state_size)))
        self.D = seed_init.param((width,), normal(0.0, 1.0))
        # Re(C h) = C_re Re(h) - C_im Im(h): the sign applied to the (re, im) pairs of h.
        self.register_buffer("_re_minus_im", torch.tensor([1.0, -1.0]), persistent=False)

    @property
    def B_re(self) -> Tensor:
        """``[K, N, H]`` view, the reference's ``B_re``."""
        return self.B[..., 0].transpose(1, 2)

    @property
    def B_im(self) -> Tensor:
        """``[K, N, H]`` view, the reference's ``B_im``."""
        return self.B[..., 1].transpose(1, 2)

    @property
    def C_re(self) -> Tensor:
        """``[K, H, N]`` view, the reference's ``C_re``."""
        return self.C[:, :, 0].transpose(1, 2)

    @property
    def C_im(self) -> Tensor:
        """``[K, H, N]`` view, the reference's ``C_im``."""
        return self.C[:, :, 1].transpose(1, 2)

    def diag_lambda(self) -> Tensor:
        """``lambda`` ``[K, N]`` complex64."""
        return torch.polar(torch.exp(-torch.exp(self.nu_log)), torch.exp(self.theta_log))

    def forward(self, u: Tensor, h: Tensor, keep: Tensor, resets: list[bool]) -> tuple[Tensor, Tensor]:
        """``u`` ``[K, T, B, H]`` real, ``h`` ``[K, B, N]`` complex -> (``y`` like ``u``, last ``h``)."""
        k, t_len, b, _ = u.shape
        n = self.state_size
        flat = u.reshape(k, t_len * b, self.width)
        proj = torch.bmm(flat, self.B.view(k, self.width, 2 * n))  # bf16 under autocast: the matmul pays
        # The complex recurrence and its output projection run in fp32 whatever the autocast: complex views
        # take no bf16 (CUDA's view_as_complex rejects it), and the eigenvalues sit within 1e-3 of the unit
        # circle, where bf16's 8-bit mantissa would round the decay away.
        with autocast_off(u.device.type):
            flat, h = flat.float(), h if h.dtype == torch.complex64 else h.to(torch.complex64)
            bu = torch.view_as_complex(proj.float().view(k, t_len, b, n, 2))
            # diag(gamma) B u == gamma * (B u): scale the products, not the matrices.
            bu = bu * torch.exp(self.gamma_log).view(k, 1, 1, n)
            # Autograd through this short loop is as fast as a hand-written reverse scan (measured).
            hs = linear_scan_forward(bu, h, self.diag_lambda(), keep, resets)
            pairs = (torch.view_as_real(hs) * self._re_minus_im).view(k, t_len * b, 2 * n)
            y = torch.baddbmm(flat * seed_view(self.D, flat), pairs, self.C.view(k, 2 * n, self.width))
        return y.view(k, t_len, b, self.width), hs[:, -1]


class LRUBlock(nn.Module):
    """``x + drop(GLU(drop(GELU(LRU(LayerNorm(x))))))``; the GLU is ``W1 v * sigmoid(W2 v)``."""

    def __init__(self, seed_init: SeedInit, width: int, state_size: int, dropout: float, r_min: float,
                 r_max: float, max_phase: float):
        super().__init__()
        self.width = width
        self.drop = Dropout(dropout)
        self.norm = EnsembleLayerNorm(seed_init, width)
        self.lru = EnsembleLRU(seed_init, width, state_size, r_min, r_max, max_phase)
        # W1 and W2 side by side as one H x 2H layer: columns [:H] are W1, [H:] are W2.
        self.glu = EnsembleLinear(seed_init, width, 2 * width, weight_init=lecun_normal())

    def forward(self, x: Tensor, h: Tensor, keep: Tensor, resets: list[bool]) -> tuple[Tensor, Tensor]:
        v, h = self.lru(self.norm(x), h, keep, resets)
        v = self.drop(F.gelu(v))
        w = self.glu(v)
        v = w[..., : self.width] * torch.sigmoid(w[..., self.width :])
        return x + self.drop(v), h


def _as_complex(pairs: Tensor) -> Tensor:
    """``[..., 2]`` (re, im) pairs -> complex, as a view when the memory layout allows one."""
    if pairs.storage_offset() % 2 or pairs.stride(-1) != 1:
        pairs = pairs.clone(memory_format=torch.contiguous_format)
    return torch.view_as_complex(pairs)


@dataclass(frozen=True)
class LRUConfig(StateSpaceConfig):
    """The LRU encoder's knobs (ring of eigenvalue radii and phases at init)."""

    lru_r_min: float = 0.9
    """Smallest initial eigenvalue radius."""
    lru_r_max: float = 0.999
    """Largest initial eigenvalue radius."""
    lru_max_phase: float = 6.28
    """Largest initial eigenvalue phase (radians)."""


class LRUEncoder(Encoder):
    """Dense(in -> H) then ``num_layers`` LRU blocks; features = the last block's output ``[.., H]``.

    State: ``{"h": [K, B, layers, 2N]}``: per layer the complex state as interleaved (re, im) pairs
    (``torch.view_as_real`` layout).
    """

    stateless = False
    needs_burn_in = True

    def __init__(self, seed_init: SeedInit, in_dim: int, cfg: LRUConfig):
        super().__init__()
        self.k = seed_init.k
        self.in_dim = in_dim
        self.hidden_size = cfg.hidden_size
        self.num_layers = default(cfg.num_layers, 4)
        self.state_size = default(cfg.state_size, cfg.hidden_size)
        dropout = float(default(cfg.dropout, 0.0))
        check_sizes("lru", in_dim, self.hidden_size, self.num_layers, dropout)
        check_lru_config(cfg.lru_r_min, cfg.lru_r_max, cfg.lru_max_phase, self.state_size)
        self.encoder = EnsembleLinear(seed_init, in_dim, self.hidden_size, weight_init=lecun_normal())
        self.blocks = nn.ModuleList(
            LRUBlock(seed_init, self.hidden_size, self.state_size, dropout, cfg.lru_r_min, cfg.lru_r_max,
                     cfg.lru_max_phase)
            for _ in range(self.num_layers)
        )
        self.out_dim = self.hidden_size

    def initial_state(self, batch: int) -> State:
        return zeros_state(self.k, batch, h=(self.num_layers, 2 * self.state_size))

    def forward(self, x: Tensor, state: State, episode_start: Tensor) -> tuple[Tensor, State]:
        check_inputs("lru", x, episode_start, self.k, self.in_dim)
        n = self.state_size
        check_state("lru", state, self.k, x.shape[2], {"h": (self.num_layers, 2 * n)})
        keep, resets = reset_plan(episode_start)
        z = self.encoder(x.transpose(0, 1))  # [K, T, B, H]
        k, b = self.k, x.shape[2]
        finals = []
        for layer, block in enumerate(self.blocks):
            h0 = _as_complex(state["h"][:, :, layer].reshape(k, b, n, 2))
            z, h = block(z, h0, keep, resets)
            finals.append(torch.view_as_real(h).reshape(k, b, 2 * n))
        return z.transpose(0, 1), {"h": torch.stack(finals, dim=2)}


register_encoder("lru", config=LRUConfig)(LRUEncoder)
