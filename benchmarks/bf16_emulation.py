"""bf16 autocast emulated with fp32 kernels, for checking bf16 *learning* on CPUs without bf16 hardware.

On a CPU without AMX or AVX512-BF16, torch's bf16 matmuls fall back to slow kernels (5-7x slower than fp32 on
an AMD EPYC here), which makes a bf16 learning run impractical. bf16 autocast on CPU changes *values* in one
way: a lower-precision op (linear, bmm, baddbmm, matmul, einsum, scaled_dot_product_attention, ...) rounds its
floating inputs to bf16, accumulates in fp32 and rounds its output to bf16; every later op then sees bf16
tensors. :class:`EmulatedBf16` reproduces exactly that while autocast is enabled: it intercepts those ops,
runs them in fp32 on bf16-rounded inputs and returns a bf16 result, so every downstream op (layer norm,
softmax, adds, type promotion against fp32 parameters) behaves as under real autocast, and gradients are
rounded where the forward was (the backward of each ``.to(bf16)``). Regions that switch autocast off (the
fp32 recurrences, fp32 stages) are left alone. What differs from real autocast: fp32 accumulation order
inside a matmul, and sdpa's internal softmax, which runs in fp32 here.

Usage: ``with EmulatedBf16(): train(cfg)`` with ``cfg.precision == "bf16"``; the mode must stay active over
the backward passes too (custom autograd functions re-enter autocast there).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch.overrides import TorchFunctionMode
from torch.utils._pytree import tree_map

_LOWER_PRECISION = {
    F.linear, torch.bmm, torch.baddbmm, torch.addbmm, torch.matmul, torch.mm, torch.addmm, torch.einsum,
    F.scaled_dot_product_attention, torch.Tensor.matmul, torch.Tensor.__matmul__, torch.Tensor.bmm,
    torch.Tensor.mm, torch.Tensor.baddbmm, torch.Tensor.addmm,
}


def _rounded(x: object) -> object:
    """A floating tensor rounded to bf16 and computed on in fp32 (the autograd graph rounds its gradient too)."""
    if isinstance(x, torch.Tensor) and x.is_floating_point():
        return x.to(torch.bfloat16).float()
    return x


def _to_bf16(x: object) -> object:
    return x.to(torch.bfloat16) if isinstance(x, torch.Tensor) and x.is_floating_point() else x


class EmulatedBf16(TorchFunctionMode):
    """While CPU autocast (bf16) is enabled, lower-precision ops run as fp32 kernels on bf16-rounded inputs."""

    def __init__(self, real: frozenset = frozenset()) -> None:
        """``real``: ops left to real autocast (e.g. ``{F.scaled_dot_product_attention}``, whose bf16 kernel's
        forward and backward round differently from an fp32 kernel on rounded inputs)."""
        super().__init__()
        self.calls = 0
        self.real = real

    def __torch_function__(self, func, types, args=(), kwargs=None):  # noqa: ANN001, D105
        kwargs = kwargs or {}
        if func in _LOWER_PRECISION and func not in self.real and torch.is_autocast_enabled("cpu"):
            self.calls += 1
            with torch.autocast("cpu", enabled=False):
                out = func(*tree_map(_rounded, args), **tree_map(_rounded, kwargs))
            return tree_map(_to_bf16, out)
        return func(*args, **kwargs)
