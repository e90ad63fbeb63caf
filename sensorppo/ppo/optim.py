"""Adam with one step counter per seed, so seeds can pause without touching each other.

Every parameter carries a leading seed axis K (:mod:`sensorppo.nn.ensemble`). ``torch.optim.Adam`` keeps a
single step count per tensor, so a seed that skips steps (CleanRL's ``target_kl`` early stop, or a seed
frozen after a non-finite loss) would get the other seeds' bias correction and stop matching the same seed
trained alone. :class:`SeedAdam` keeps ``step`` as a ``[K]`` tensor and takes an ``active`` mask:

- every step runs Adam's arithmetic over whole tensors, once per distinct step count among the active
  seeds (once, unless an early stop made the counts differ), with that count's bias correction: either
  torch's fused Adam kernel (``kernel="fused"``, what ``torch.optim.Adam(fused=True)`` runs: one pass over
  memory, ~5x faster on CPU) or the multi-tensor arithmetic of ``torch.optim.Adam(foreach=True)``, op for
  op (``kernel="foreach"``); the two agree up to float rounding (~1e-7 per step);
- seeds outside the group being updated (inactive seeds, or seeds with another count) are left exactly as
  they were: the fused kernel is given only the group's per-seed slices; the foreach path updates whole
  tensors and restores the other seeds' slices afterwards.

Only what PPO uses is supported: no weight decay, no amsgrad, no maximize.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable

import torch
from torch import Tensor

from sensorppo.ppo.config import ADAM_KERNELS as KERNELS
from sensorppo.torch_support import fused_adam_available


class SeedAdam(torch.optim.Optimizer):
    """Adam over ensemble parameters ``[K, ...]`` with per-seed step counts and an ``active`` mask."""

    def __init__(self, params: Iterable[Tensor], num_seeds: int, lr: float = 1e-3,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8, kernel: str = "fused"):
        if kernel not in KERNELS:
            raise ValueError(f"kernel must be one of {KERNELS}, got {kernel!r}")
        if lr <= 0 or eps < 0 or not (0.0 <= betas[0] < 1.0 and 0.0 <= betas[1] < 1.0):
            raise ValueError(f"invalid Adam settings lr={lr}, betas={betas}, eps={eps}")
        super().__init__(params, {"lr": lr, "betas": betas, "eps": eps})
        self.num_seeds = int(num_seeds)
        for group in self.param_groups:
            for p in group["params"]:
                if p.dim() == 0 or p.shape[0] != self.num_seeds:
                    raise ValueError(f"every parameter needs a leading seed axis of {self.num_seeds}, "
                                     f"got shape {tuple(p.shape)}")
        self.seed_steps = torch.zeros(self.num_seeds, dtype=torch.int64, device="cpu")
        if kernel == "fused" and not fused_adam_available():
            warnings.warn(f"torch {torch.__version__} has no torch._fused_adam_; Adam runs the foreach "
                          f"arithmetic instead (equal up to float rounding)", RuntimeWarning, stacklevel=2)
            kernel = "foreach"
        self.kernel = kernel
        self._views: dict[tuple[int, ...], tuple[list[list[Tensor]], ...]] = {}

    def _init_state(self, p: Tensor) -> dict:
        state = self.state[p]
        if not state:
            state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
        return state

    @torch.no_grad()
    def step(self, closure=None, active: Tensor | None = None):  # noqa: D417 - torch's signature
        """One Adam step for the seeds where ``active [K]`` is True (all when None)."""
        if closure is not None:
            raise ValueError("SeedAdam does not take a closure")
        act = torch.ones(self.num_seeds, dtype=torch.bool) if active is None else active.to(torch.bool).cpu()
        if not act.any():
            return None
        steps = self.seed_steps + act.long()
        # Active seeds grouped by step count: one group in every iteration without an early stop.
        groups = {int(c): torch.nonzero(act & (steps == c)).flatten() for c in steps[act].unique().tolist()}
        for group in self.param_groups:
            params = [p for p in group["params"] if p.grad is not None]
            if not params:
                continue
            grads = [p.grad for p in params]
            states = [self._init_state(p) for p in params]
            m = [s["exp_avg"] for s in states]
            v = [s["exp_avg_sq"] for s in states]
            # Fused: one seed's slice at a time, so the kernel sees exactly the tensors a solo run of that
            # seed would (its vectorized body and scalar tail split each tensor by its length), and the other
            # seeds' slices are simply not passed.
            views = self._seed_views(params, m, v) if self.kernel == "fused" else None
            for count, seeds in groups.items():
                if views is not None:
                    ks = seeds.tolist()
                    p_k, m_k, v_k = views
                    _adam_fused([x for k in ks for x in p_k[k]], [g[k] for k in ks for g in grads],
                                [x for k in ks for x in m_k[k]], [x for k in ks for x in v_k[k]], count, group)
                    continue
                keep = torch.nonzero(~torch.isin(torch.arange(self.num_seeds), seeds)).flatten()
                # Whole-tensor arithmetic is elementwise, so each updated slice is exactly what it would be
                # alone; the slices of the other seeds are put back afterwards.
                saved = [(x, x[keep].clone()) for x in (*params, *m, *v)] if keep.numel() else []
                _adam_foreach(params, grads, m, v, count, group)
                for x, old in saved:
                    x[keep] = old
        self.seed_steps = steps
        return None

    def _seed_views(self, params: list[Tensor], m: list[Tensor], v: list[Tensor]
                    ) -> tuple[list[list[Tensor]], ...]:
        """Per-seed views ``[k][i]`` of the parameters and moments, kept while those tensors stay the same
        (building them every step costs more than the fused update itself for small models)."""
        key = tuple(map(id, (*params, *m, *v)))
        cached = self._views.get(key)
        if cached is None:
            cached = tuple([[x[k] for x in xs] for k in range(self.num_seeds)] for xs in (params, m, v))
            self._views = {key: cached}  # only the current tensors: a loaded state replaces the moments
        return cached

    def state_dict(self) -> dict:
        out = super().state_dict()
        out["seed_steps"] = self.seed_steps.clone()
        return out

    def load_state_dict(self, state_dict: dict) -> None:
        state_dict = dict(state_dict)
        seed_steps = state_dict.pop("seed_steps", None)
        if seed_steps is None:  # a torch.optim.Adam state: one shared step count per tensor
            counts = [float(s["step"]) for s in state_dict["state"].values() if "step" in s]
            seed_steps = torch.full((self.num_seeds,), int(counts[0]) if counts else 0)
            state_dict["state"] = {i: {k: v for k, v in s.items() if k != "step"}
                                   for i, s in state_dict["state"].items()}
            for g in state_dict["param_groups"]:  # keep only the keys this optimizer knows
                for key in [k for k in g if k not in ("lr", "betas", "eps", "params")]:
                    g.pop(key)
        super().load_state_dict(state_dict)
        self.seed_steps = torch.as_tensor(seed_steps, dtype=torch.int64).clone()


def _adam_foreach(params: list[Tensor], grads: list[Tensor], m: list[Tensor], v: list[Tensor], step: int,
                  group: dict) -> None:
    """``torch.optim.Adam``'s multi-tensor update (non-capturable, no weight decay), in place."""
    beta1, beta2 = group["betas"]
    lr, eps = group["lr"], group["eps"]
    torch._foreach_lerp_(m, grads, 1 - beta1)
    torch._foreach_mul_(v, beta2)
    torch._foreach_addcmul_(v, grads, grads, 1 - beta2)
    bias_correction1 = 1 - beta1**step
    bias_correction2 = 1 - beta2**step
    step_size = lr / bias_correction1
    denom = torch._foreach_sqrt(v)
    torch._foreach_div_(denom, bias_correction2**0.5)
    torch._foreach_add_(denom, eps)
    torch._foreach_addcdiv_(params, m, denom, -step_size)


def _adam_fused(params: list[Tensor], grads: list[Tensor], m: list[Tensor], v: list[Tensor], step: int,
                group: dict) -> None:
    """``torch.optim.Adam(fused=True)``'s update (no weight decay, no amsgrad), in place, at step ``step``."""
    beta1, beta2 = group["betas"]
    # The kernel reads each tensor's step count from a tensor; every tensor here is at the same count.
    count = torch.tensor(float(step), device=params[0].device)
    steps = [count] * len(params)  # read, never written, by the kernel
    torch._fused_adam_(params, grads, m, v, [], steps, lr=group["lr"], beta1=beta1, beta2=beta2,
                       weight_decay=0.0, eps=group["eps"], amsgrad=False, maximize=False)
