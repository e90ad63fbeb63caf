"""LinOSS encoder: stacked linear oscillatory state-space blocks (Rusch & Rus 2025) with per-seed weights.

Math, init, carried state and reset rules: ``docs/encoders/linoss.md`` (after the ``tk-rusch/linoss``
reference ``LinOSSLayer`` / ``LinOSSBlock``, with LayerNorm in place of BatchNorm).

The complex state evolves under a real transition, so its real and imaginary parts are two independent real
channels: every per-state quantity below is laid out as ``2P`` = [real part (P); imaginary part (P)].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sensorppo.encoders._recurrent import reset_flags
from sensorppo.encoders.base import Encoder, State, StateSpaceConfig, default, register_encoder
from sensorppo.encoders.mamba import check_inputs
from sensorppo.nn.dropout import Dropout
from sensorppo.nn.ensemble import (
    EnsembleLayerNorm,
    EnsembleLinear,
    SeedInit,
    normal,
    torch_default_linear,
    uniform,
)

DISCRETIZATIONS = ("im", "imex")
# IMEX has |lambda| = 1 iff dt^2 A <= 4; at exactly 4 the eigenvalue -1 is defective (the state grows
# linearly) and float32 rounding can land above 4, so the clamp keeps a small margin below it.
IMEX_MAX_DT2A = 4.0 * (1.0 - 1e-3)


class LinOSSLayer(nn.Module):
    """The oscillatory SSM ``y'' = -A y + B u``, output ``Re(C y) + D * u``, for K seeds at once.

    Parameters per seed: ``a`` [P] (A = ReLU(a)), ``step`` [P] (dt = sigmoid(step)), ``B`` [H, 2P] and ``C``
    [2P, H] stored as matmul weights: ``B_complex[p, h] = B[h, p] + i B[h, P + p]`` and
    ``C_complex[h, p] = C[p, h] - i C[P + p, h]`` (the sign makes ``Re(C y) = [y_re; y_im] @ C``), and
    ``D`` [H].
    """

    def __init__(self, seed_init: SeedInit, width: int, state: int, discretization: str):
        super().__init__()
        self.width, self.state, self.discretization = width, state, discretization
        self.a = seed_init.param((state,), uniform(0.0, 1.0))
        self.step = seed_init.param((state,), uniform(0.0, 1.0))
        b_std, c_std = 1.0 / math.sqrt(width), 1.0 / math.sqrt(state)
        self.B = seed_init.param((width, 2 * state), uniform(-b_std, b_std))
        self.C = seed_init.param((2 * state, width), uniform(-c_std, c_std))
        self.D = seed_init.param((width,), normal(0.0, 1.0))

    def transition(self) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
        """Per-state ``(m11, m12, m21, m22, f1, f2)``, each ``[K, P]``.

        One step is ``[z_t; y_t] = [[m11, m12], [m21, m22]] [z_{t-1}; y_{t-1}] + [f1; f2] * (B u_t)``.
        """
        dt = torch.sigmoid(self.step)
        a = F.relu(self.a)
        if self.discretization == "imex":
            a = torch.minimum(a, IMEX_MAX_DT2A / dt.square())  # keep dt^2 A < 4 (|lambda| = 1)
            one = torch.ones_like(a)
            return one, -dt * a, dt, 1.0 - dt.square() * a, dt, dt.square()
        s = 1.0 / (1.0 + dt.square() * a)  # Schur complement S = (1 + dt^2 A)^-1
        return s, -dt * a * s, dt * s, s, dt * s, dt.square() * s

    def complex_params(self) -> tuple[Tensor, Tensor]:
        """``(B [K, P, H], C [K, H, P])`` as complex tensors (for inspection and reference checks)."""
        p = self.state
        b = torch.complex(self.B[..., :p], self.B[..., p:]).transpose(1, 2)
        c = torch.complex(self.C[:, :p], -self.C[:, p:]).transpose(1, 2)
        return b, c

    def forward(self, u: Tensor, w: Tensor, keep: Tensor, resets: list[bool]) -> tuple[Tensor, Tensor]:
        """``u`` [K, T, B, H]; ``w`` [K, B, 4P] = [z (2P); y (2P)]; ``keep`` [K, T, B, 1], 0 at episode
        starts; ``resets[t]`` is True where step t has a start in any stream. Returns (out [K, T, B, H], w)."""
        k, t_len, b, _ = u.shape
        p2 = 2 * self.state
        m11, m12, m21, m22, f1, f2 = (torch.cat([v, v], -1).unsqueeze(1) for v in self.transition())
        # Both drives F_t = [f1; f2] * (B u_t) from one matmul: scale the columns of B, not the activations.
        w_in = torch.cat([self.B * f1, self.B * f2], -1)  # [K, H, 4P]
        drive = torch.bmm(u.reshape(k, t_len * b, self.width), w_in).view(k, t_len, b, 2 * p2)
        z, y = w.split(p2, dim=-1)
        ys = []
        # unbind, not indexing: the backward of t slices would fill a full-size zero gradient per step.
        drive_z, drive_y = drive.split(p2, -1)
        steps = zip(drive_z.unbind(1), drive_y.unbind(1), keep.unbind(1), strict=True)
        for t, (dz, dy, keep_t) in enumerate(steps):
            if resets[t]:  # M_t = 0 where s_t = 1, so w_t = F_t; the same as zeroing w_{t-1} there
                z, y = z * keep_t, y * keep_t
            z, y = (
                torch.addcmul(torch.addcmul(dz, m11, z), m12, y),
                torch.addcmul(torch.addcmul(dy, m21, z), m22, y),
            )
            ys.append(y)
        out = torch.bmm(torch.stack(ys, 1).view(k, t_len * b, p2), self.C).view(k, t_len, b, self.width)
        out = torch.addcmul(out, u, self.D.view(k, 1, 1, -1))
        return out, torch.cat([z, y], -1)


class LinOSSBlock(nn.Module):
    """``x + Dropout(GLU(Dropout(GELU(SSM(LayerNorm(x))))))``; GLU(v) = W1 v * sigmoid(W2 v)."""

    def __init__(self, seed_init: SeedInit, width: int, state: int, discretization: str, dropout: float):
        super().__init__()
        self.norm = EnsembleLayerNorm(seed_init, width, affine=False)
        self.ssm = LinOSSLayer(seed_init, width, state, discretization)
        lin = torch_default_linear(width)
        self.glu = EnsembleLinear(seed_init, width, 2 * width, weight_init=lin, bias_init=lin)
        self.drop = Dropout(dropout)

    def forward(self, x: Tensor, w: Tensor, keep: Tensor, resets: list[bool]) -> tuple[Tensor, Tensor]:
        v, w = self.ssm(self.norm(x), w, keep, resets)
        v = self.drop(F.gelu(v, approximate="tanh"))
        g1, g2 = self.glu(v).chunk(2, dim=-1)
        return x + self.drop(g1 * torch.sigmoid(g2)), w


@dataclass(frozen=True)
class LinOSSConfig(StateSpaceConfig):
    """The LinOSS encoder's knobs."""

    linoss_discretization: str = "im"
    """LinOSS discretization: im (implicit, default, dissipative) | imex (symplectic)."""


class LinOSSEncoder(Encoder):
    """Linear(in -> H) then ``num_layers`` LinOSS blocks; ``out_dim = H``.

    State: ``w`` ``[K, B, layers, 4P]`` per layer ``[Re z; Im z; Re y; Im y]`` (z = y', y = position).
    """

    stateless = False
    needs_burn_in = True

    def __init__(self, seed_init: SeedInit, in_dim: int, cfg: LinOSSConfig):
        super().__init__()
        h = cfg.hidden_size
        layers = default(cfg.num_layers, 2)
        p_state = default(cfg.state_size, h)
        drop = default(cfg.dropout, 0.0)
        disc = cfg.linoss_discretization
        for field, value in (("hidden_size", h), ("num_layers", layers), ("state_size", p_state)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"linoss: {field} must be an integer >= 1, got {value!r}")
        if disc not in DISCRETIZATIONS:
            allowed = ", ".join(DISCRETIZATIONS)
            raise ValueError(f"linoss: unknown linoss_discretization {disc!r}; allowed: {allowed}")
        if not 0.0 <= drop < 1.0:
            raise ValueError(f"linoss: dropout must be in [0, 1), got {drop!r}")
        self.k, self.in_dim, self.num_layers, self.state_size = seed_init.k, in_dim, layers, p_state
        lin = torch_default_linear(in_dim)
        self.embed = EnsembleLinear(seed_init, in_dim, h, weight_init=lin, bias_init=lin)
        self.blocks = nn.ModuleList(LinOSSBlock(seed_init, h, p_state, disc, drop) for _ in range(layers))
        self.out_dim = h

    def initial_state(self, batch: int) -> State:
        return {"w": torch.zeros(self.k, batch, self.num_layers, 4 * self.state_size)}

    def forward(self, x: Tensor, state: State, episode_start: Tensor) -> tuple[Tensor, State]:
        check_inputs("linoss", x, state, episode_start, self.in_dim, self.initial_state(0))
        starts = episode_start.transpose(0, 1)  # [K, T, B]
        keep = (~starts).float().unsqueeze(-1)
        resets = reset_flags(starts.any(2).any(0))
        hid = self.embed(x.transpose(0, 1))
        ws = []
        for i, block in enumerate(self.blocks):
            hid, w_i = block(hid, state["w"][:, :, i], keep, resets)
            ws.append(w_i)
        return hid.transpose(0, 1), {"w": torch.stack(ws, 2)}


register_encoder("linoss", config=LinOSSConfig)(LinOSSEncoder)
