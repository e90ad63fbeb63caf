"""Export-friendly single steps of the encoders that the TorchScript-based ONNX exporter cannot take as they are.

An exported policy runs one step at a time (T = 1) with its memory already reset where an episode starts
(:class:`sensorppo.deploy.export.PolicyStep` multiplies the state by ``1 - episode_start``; every
encoder's initial state is zeros), so these steps see no episode start. Each wraps the encoder module and
uses its parameters and sub-layers; only the parts ONNX cannot express are written out:

- GTrXL: the episode ids of its attention masks come from a ``cumsum`` over bool flags, which the exporter
  emits as an ONNX ``CumSum`` on bool (an invalid model). With no start inside the step the masks are
  direct functions of the memory's validity.
- LRU: the recurrence runs in complex64 (``view_as_complex``, ``polar``), which ONNX has no type for;
  here the complex product is written on (re, im) pairs.
- Mamba: the selective scan is an autograd Function filling preallocated buffers in place (``out=``),
  which the exporter does not trace through faithfully (the carried SSM state drops out of the graph);
  here one step of the recurrence is written with plain ops.

Every other encoder traces as it is, with one proviso: a hand-written ``torch.autograd.Function`` (a
recurrence or a feed-forward with its own backward) is recorded by a trace as an opaque Python call, which
TorchScript cannot save. An exported step never runs backward, so :func:`forward_only_autograd_functions`
runs each Function's ``forward`` in place of ``apply`` while the step is traced (with gradients off), and
the trace records the plain ops inside it. ``tests/test_export.py`` checks each step against its encoder.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sensorppo.encoders.base import Encoder, State
from sensorppo.encoders.gtrxl import GTrXLEncoder
from sensorppo.encoders.lru import EnsembleLRU, LRUEncoder
from sensorppo.encoders.mamba import MambaEncoder, MambaMixer
from sensorppo.nn.ensemble import seed_view


class _ForwardOnlyContext:
    """What an autograd Function's ``forward`` may call on its ``ctx`` when no backward will run."""

    needs_input_grad: tuple[bool, ...] = ()

    def save_for_backward(self, *tensors: Tensor) -> None:
        pass

    def mark_dirty(self, *tensors: Tensor) -> None:
        pass

    def mark_non_differentiable(self, *tensors: Tensor) -> None:
        pass

    def set_materialize_grads(self, value: bool) -> None:
        pass


@contextlib.contextmanager
def forward_only_autograd_functions() -> Iterator[None]:
    """Within the block, ``Function.apply`` with gradients off calls the Function's ``forward`` directly.

    The same numbers (``apply`` without gradients runs that ``forward``), but as ordinary ops that a trace
    records; with gradients on, ``apply`` is left as it is.
    """
    original = torch.autograd.Function.__dict__["apply"]

    def apply(cls, *args, **kwargs):
        if torch.is_grad_enabled():
            return original.__func__(cls, *args, **kwargs)
        if torch.autograd.function._is_setup_context_defined(cls.setup_context):
            return cls.forward(*args, **kwargs)  # forward without ctx (setup_context style)
        return cls.forward(_ForwardOnlyContext(), *args, **kwargs)

    torch.autograd.Function.apply = classmethod(apply)
    try:
        yield
    finally:
        torch.autograd.Function.apply = original


def _check_step(name: str, x: Tensor) -> None:
    if x.dim() != 4 or x.shape[0] != 1:
        raise ValueError(f"{name} export step takes one step, x [1, K, B, D], got {list(x.shape)}")


class GTrXLStep(nn.Module):
    """One GTrXL step (T = 1, no episode start) with masks built from the memory's validity."""

    def __init__(self, encoder: GTrXLEncoder):
        super().__init__()
        self.encoder = encoder
        self.out_dim = encoder.out_dim
        m = encoder.memory_len
        # Query at key position M; key j (memory slots 0..M-1, then the step itself) lies M - j steps back.
        self.register_buffer("dist", torch.arange(m, -1, -1).view(1, m + 1), persistent=False)

    def forward(self, x: Tensor, state: State, episode_start: Tensor) -> tuple[Tensor, State]:
        _check_step("gtrxl", x)
        enc = self.encoder
        k, b = x.shape[1], x.shape[2]
        m, h, layers = enc.memory_len, enc.hidden, enc.num_layers
        mem = state["mem"].view(k, b, layers, m, h)
        # Keys allowed: the valid memory slots (all of the current episode) and the step itself.
        allowed = torch.cat([state["valid"] > 0.5, torch.ones_like(state["valid"][..., :1], dtype=torch.bool)], -1)
        mask = torch.where(allowed, 0.0, float("-inf")).view(k, b, 1, 1, m + 1)
        new_valid = allowed[..., 1:]
        keep = new_valid.unsqueeze(-1).to(x.dtype)
        e = F.relu(enc.embed(x.permute(1, 2, 0, 3)))  # [K, B, 1, H]
        new_mem = []
        for i, layer in enumerate(enc.layers):
            full = torch.cat([mem[:, :, i], e], dim=2)
            new_mem.append(full[:, :, -m:] * keep)
            e = layer(full, 1, enc.table, self.dist, mask)
        return e.permute(2, 0, 1, 3), {"mem": torch.stack(new_mem, dim=2).reshape(k, b, -1),
                                       "valid": new_valid.to(torch.float32)}


def lru_step(lru: EnsembleLRU, u: Tensor, pairs: Tensor) -> tuple[Tensor, Tensor]:
    """One LRU step on real (re, im) pairs: ``u`` [K, B, H], ``pairs`` [K, B, N, 2] -> (y [K, B, H], pairs)."""
    k, b, width = u.shape
    n = lru.state_size
    bu = torch.bmm(u, lru.B.view(k, width, 2 * n)).view(k, b, n, 2) * torch.exp(lru.gamma_log).view(k, 1, n, 1)
    radius = torch.exp(-torch.exp(lru.nu_log))
    angle = torch.exp(lru.theta_log)
    lam_re, lam_im = (radius * torch.cos(angle)).view(k, 1, n), (radius * torch.sin(angle)).view(k, 1, n)
    h_re, h_im = pairs[..., 0], pairs[..., 1]
    new = torch.stack([lam_re * h_re - lam_im * h_im + bu[..., 0], lam_re * h_im + lam_im * h_re + bu[..., 1]], -1)
    signed = (new * lru._re_minus_im).view(k, b, 2 * n)  # Re(C h) = C_re Re(h) - C_im Im(h)
    y = torch.baddbmm(u * seed_view(lru.D, u), signed, lru.C.view(k, 2 * n, width))
    return y, new


class LRUStep(nn.Module):
    """One LRU-encoder step (T = 1, no episode start) in real arithmetic; eval mode (no dropout)."""

    def __init__(self, encoder: LRUEncoder):
        super().__init__()
        self.encoder = encoder
        self.out_dim = encoder.out_dim

    def forward(self, x: Tensor, state: State, episode_start: Tensor) -> tuple[Tensor, State]:
        _check_step("lru", x)
        enc = self.encoder
        k, b = x.shape[1], x.shape[2]
        n, width = enc.state_size, enc.hidden_size
        z = enc.encoder(x[0])  # [K, B, H]
        finals = []
        for layer, block in enumerate(enc.blocks):
            v, h = lru_step(block.lru, block.norm(z), state["h"][:, :, layer].reshape(k, b, n, 2))
            w = block.glu(F.gelu(v))
            z = z + w[..., :width] * torch.sigmoid(w[..., width:])
            finals.append(h.reshape(k, b, 2 * n))
        return z.unsqueeze(0), {"h": torch.stack(finals, dim=2)}


def mamba_mixer_step(mixer: MambaMixer, u: Tensor, conv_state: Tensor, h: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """One selective-SSM step: ``u`` [K, 1, B, H], ``conv_state`` [K, d_conv-1, B, E], ``h`` [K, B, E, N]."""
    k, _, b, _ = u.shape
    e, n = mixer.d_inner, mixer.d_state
    x, z = mixer.in_proj(u).split(e, dim=-1)
    xp = torch.cat([conv_state, x], 1) if mixer.d_conv > 1 else x
    # No episode start inside the step: every conv tap is valid (weight 1).
    xc = F.silu(mixer._conv(xp, [torch.ones((), dtype=xp.dtype, device=xp.device)] * (mixer.d_conv - 1)))
    dt_in, b_sel, c_sel = mixer.x_proj(xc).split([mixer.dt_rank, n, n], dim=-1)
    delta = F.softplus(mixer.dt_proj(dt_in).float())[:, 0]  # [K, B, E]
    a = -torch.exp(mixer.A_log.float()).unsqueeze(1)  # [K, 1, E, N]
    h = torch.exp(delta.unsqueeze(-1) * a) * h + (delta * xc[:, 0]).unsqueeze(-1) * b_sel[:, 0].unsqueeze(-2)
    y = torch.bmm(c_sel[:, 0].reshape(k * b, 1, n), h.reshape(k * b, e, n).transpose(1, 2)).view(k, 1, b, e)
    y = torch.addcmul(y, xc, mixer.D.view(k, 1, 1, e))
    return mixer.out_proj(y * F.silu(z)), xp[:, 1:], h


class MambaStep(nn.Module):
    """One Mamba-encoder step (T = 1, no episode start) without the in-place selective scan; eval mode."""

    def __init__(self, encoder: MambaEncoder):
        super().__init__()
        self.encoder = encoder
        self.out_dim = encoder.out_dim

    def forward(self, x: Tensor, state: State, episode_start: Tensor) -> tuple[Tensor, State]:
        _check_step("mamba", x)
        enc = self.encoder
        k, b = x.shape[1], x.shape[2]
        e, n, kc, layers = enc.d_inner, enc.d_state, enc.d_conv, enc.num_layers
        conv_all = state["conv"].reshape(k, b, layers, kc - 1, e)
        ssm_all = state["ssm"].reshape(k, b, layers, e, n)
        hid = enc.embed(x.transpose(0, 1))
        convs, ssms = [], []
        for i, (norm, mixer) in enumerate(zip(enc.norms, enc.mixers, strict=True)):
            out, conv_i, h_i = mamba_mixer_step(mixer, norm(hid), conv_all[:, :, i].transpose(1, 2), ssm_all[:, :, i])
            hid = hid + out
            convs.append(conv_i.transpose(1, 2).reshape(k, b, (kc - 1) * e))
            ssms.append(h_i.reshape(k, b, e * n))
        return enc.norm_f(hid).transpose(0, 1), {"conv": torch.stack(convs, 2), "ssm": torch.stack(ssms, 2)}


STEP_WRAPPERS: dict[type, type[nn.Module]] = {GTrXLEncoder: GTrXLStep, LRUEncoder: LRUStep, MambaEncoder: MambaStep}
"""Encoder class -> its export step; encoders not listed export as they are."""


def export_step(encoder: Encoder) -> nn.Module:
    """The module an exported policy runs for ``encoder``: its export step, or the encoder itself."""
    wrapper = STEP_WRAPPERS.get(type(encoder))
    return encoder if wrapper is None else wrapper(encoder)
