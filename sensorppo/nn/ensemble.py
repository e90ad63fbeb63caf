"""Ensemble building blocks: every parameter carries a leading seed axis K.

One process trains K independent seeds. Rather than vmapping K copies of a module (slow or unsupported
for GRU cells and attention on CPU), every layer stores its K weight sets stacked, and one batched
matmul (``torch.baddbmm``) serves all seeds. Seed ``k`` only ever touches slice ``k`` of each parameter,
so its gradients, Adam moments and clipping stay independent of the other seeds.

Initialization is per seed: :class:`SeedInit` holds one ``torch.Generator`` per seed, and each layer
fills slice ``k`` from generator ``k``. Module construction order is the same whatever K is, so seed
``s`` receives exactly the same initial weights alone or inside an ensemble.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn

InitFn = Callable[[Tensor, torch.Generator], None]


class SeedInit:
    """Per-seed random generators used to initialize ensemble parameters."""

    def __init__(self, seeds: Sequence[int], salt: int = 0):
        self.seeds = [int(s) for s in seeds]
        self.generators = [torch.Generator().manual_seed(_mix(s, salt)) for s in self.seeds]

    @property
    def k(self) -> int:
        return len(self.seeds)

    def param(self, shape: Sequence[int], init: InitFn) -> nn.Parameter:
        """A parameter of shape ``[K, *shape]`` whose slice k is filled by ``init(slice, generator_k)``."""
        data = torch.empty(self.k, *shape)
        for k, gen in enumerate(self.generators):
            init(data[k], gen)
        return nn.Parameter(data)


def _mix(seed: int, salt: int) -> int:
    # A fixed, documented mapping so that parameter init does not share a stream with env seeding.
    return (int(seed) * 1_000_003 + 7919 * int(salt) + 12345) % (2**63 - 1)


# ---- init functions (all take the slice and the seed's generator) ----


def orthogonal(gain: float = math.sqrt(2)) -> InitFn:
    """Orthogonal init of a ``[in, out]`` slice, matching ``nn.init.orthogonal_`` on the ``[out, in]`` weight."""

    def fn(t: Tensor, g: torch.Generator) -> None:
        w = torch.empty(t.shape[-1], t.shape[-2])
        nn.init.orthogonal_(w, gain=gain, generator=g)
        t.copy_(w.transpose(-1, -2))

    return fn


def constant(value: float = 0.0) -> InitFn:
    def fn(t: Tensor, g: torch.Generator) -> None:
        t.fill_(value)

    return fn


def uniform(low: float, high: float) -> InitFn:
    def fn(t: Tensor, g: torch.Generator) -> None:
        t.uniform_(low, high, generator=g)

    return fn


def normal(mean: float = 0.0, std: float = 1.0) -> InitFn:
    def fn(t: Tensor, g: torch.Generator) -> None:
        t.normal_(mean, std, generator=g)

    return fn


def torch_default_linear(fan_in: int) -> InitFn:
    """PyTorch's default ``nn.Linear`` init, U(±1/sqrt(fan_in)) (kaiming_uniform with a=sqrt(5))."""
    bound = 1.0 / math.sqrt(fan_in) if fan_in > 0 else 0.0
    return uniform(-bound, bound)


def xavier_uniform(gain: float = 1.0) -> InitFn:
    def fn(t: Tensor, g: torch.Generator) -> None:
        fan_in, fan_out = t.shape[-2], t.shape[-1]
        bound = gain * math.sqrt(6.0 / (fan_in + fan_out))
        t.uniform_(-bound, bound, generator=g)

    return fn


# ---- layers ----


class EnsembleLinear(nn.Module):
    """K independent linear layers: ``[K, ..., in] -> [K, ..., out]`` in one batched matmul.

    Weights are stored as ``[K, in, out]`` so the forward is ``baddbmm(bias, x, W)``.
    Default init is orthogonal(gain) with zero bias, as in CleanRL's ``layer_init``.
    """

    def __init__(
        self,
        seed_init: SeedInit,
        in_features: int,
        out_features: int,
        *,
        bias: bool = True,
        weight_init: InitFn | None = None,
        bias_init: InitFn | None = None,
        gain: float = math.sqrt(2),
    ):
        super().__init__()
        self.in_features = in_features
        self.out_features = out_features
        self.weight = seed_init.param((in_features, out_features), weight_init or orthogonal(gain))
        self.bias = seed_init.param((out_features,), bias_init or constant(0.0)) if bias else None

    def forward(self, x: Tensor) -> Tensor:
        k = x.shape[0]
        lead = x.shape[1:-1]
        flat = x.reshape(k, -1, self.in_features)
        if self.bias is not None:
            out = torch.baddbmm(self.bias.unsqueeze(1), flat, self.weight)
        else:
            out = torch.bmm(flat, self.weight)
        return out.reshape(k, *lead, self.out_features)

    def extra_repr(self) -> str:
        k = self.weight.shape[0]
        return f"K={k}, in={self.in_features}, out={self.out_features}, bias={self.bias is not None}"


class EnsembleLayerNorm(nn.Module):
    """LayerNorm over the last dim with per-seed affine parameters ``[K, D]``."""

    def __init__(self, seed_init: SeedInit, dim: int, eps: float = 1e-5, affine: bool = True):
        super().__init__()
        self.dim = dim
        self.eps = eps
        self.weight = seed_init.param((dim,), constant(1.0)) if affine else None
        self.bias = seed_init.param((dim,), constant(0.0)) if affine else None

    def forward(self, x: Tensor) -> Tensor:
        y = torch.nn.functional.layer_norm(x, (self.dim,), eps=self.eps)
        if self.weight is None:
            return y
        shape = (x.shape[0],) + (1,) * (x.dim() - 2) + (self.dim,)
        # One pass (b + y * w) instead of a product and a sum.
        return torch.addcmul(self.bias.view(shape), y, self.weight.view(shape))


def seed_view(p: Tensor, x: Tensor) -> Tensor:
    """Reshape a per-seed parameter ``[K, *s]`` to broadcast against ``x`` of shape ``[K, ..., *s]``."""
    extra = x.dim() - p.dim()
    return p.view(p.shape[0], *([1] * extra), *p.shape[1:])


def activation(name: str) -> nn.Module:
    """Activation module by name; rejects unknown names with the list of known ones."""
    table: dict[str, Callable[[], nn.Module]] = {
        "tanh": nn.Tanh,
        "relu": nn.ReLU,
        "gelu": nn.GELU,
        "silu": nn.SiLU,
        "elu": nn.ELU,
    }
    if name not in table:
        raise ValueError(f"unknown activation {name!r}; known: {sorted(table)}")
    return table[name]()


def per_seed_grad_clip_(params: Sequence[Tensor], max_norm: float, num_seeds: int) -> Tensor:
    """Clip gradients to ``max_norm`` separately for each seed; returns the K pre-clip norms.

    ``torch.nn.utils.clip_grad_norm_`` applied to each seed's slices of the parameters: the 2-norm of the
    per-parameter 2-norms, coef = max_norm / (norm + 1e-6) capped at 1, every gradient multiplied by its
    seed's coef. One norm per parameter over its seed axis and one ``torch._foreach_mul_`` for all of them.
    """
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros(num_seeds)
    norms = torch.stack([torch.linalg.vector_norm(g.detach().reshape(num_seeds, -1), dim=1) for g in grads])
    total = torch.linalg.vector_norm(norms, dim=0)  # [K]
    coef = (max_norm / (total + 1e-6)).clamp(max=1.0)
    torch._foreach_mul_(grads, [coef.view(num_seeds, *([1] * (g.dim() - 1))) for g in grads])
    return total
