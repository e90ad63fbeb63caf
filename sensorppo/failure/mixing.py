"""Exact worst-start mixing of the chain ``(z_1..z_d, y_1..y_G)`` that generates the mask.

The chains are independent two-state chains. Chains with the same rates form a *class*; within a class a
start is summarised by how many of its chains start up. The law at time ``t`` is then a product, over the
classes, of two blocks of i.i.d. Bernoulli coordinates (the chains that started up, those that started
down), and its likelihood ratio against the stationary product depends only on the up-count in each
block. So the total variation equals that of the count vectors: a sum over count tuples of
binomial-pmf products, maximised over the start counts. With one sensor class and one group class (the
model with shared rates) this is the computation documented in docs/failure-model.md.

With many distinct rates (a model fitted per sensor) the count tuples multiply; past a budget the
union bound ``TV <= sum over chains of max(pi, 1 - pi) |1 - gap|^t`` (coupling each chain separately) is
used instead. It is an upper bound on the TV, so the mixing time it gives is an upper bound too; the
result says which was used.
"""

from __future__ import annotations

import itertools
import math
from collections import Counter
from dataclasses import dataclass
from functools import reduce

import numpy as np

EXACT_BUDGET = 2_000_000
"""Most (start tuples x count-tuple cells) the exact sum may visit before the union bound is used."""


def two_state_pi(p_fail: float, p_recover: float) -> float:
    """Stationary up-probability of a two-state chain (1 when it cannot fail)."""
    if p_fail == 0.0:
        return 1.0
    return p_recover / (p_fail + p_recover)


@dataclass(frozen=True)
class Layer:
    """One block of identical two-state chains: its stationary law and its decay factor."""

    pi: float
    lam: float  # 1 - gap: P(up at t | start) - pi decays as lam**t
    starts: str  # "both" | "up" | "down": start states inside the chain's recurrent part

    @classmethod
    def of(cls, p_fail: float, p_recover: float) -> Layer:
        gap = p_fail + p_recover
        if gap == 0.0 or (p_fail > 0.0 and p_recover > 0.0):
            starts = "both"
        elif p_fail == 0.0:
            starts = "up"  # down is transient and never used as a start
        else:
            starts = "down"  # p_recover == 0: down is absorbing
        return cls(pi=two_state_pi(p_fail, p_recover), lam=1.0 - gap, starts=starts)

    def never_mixes(self) -> bool:
        """True for a frozen (gap 0) or periodic (gap 2) layer that has both states as starts."""
        return self.starts == "both" and abs(self.lam) >= 1.0

    def up_counts(self, n: int) -> range:
        """Numbers of chains that may start up, out of ``n``."""
        if self.starts == "up":
            return range(n, n + 1)
        if self.starts == "down":
            return range(0, 1)
        return range(0, n + 1)

    def block_pmfs(self, k: int, n: int, t: int) -> tuple[np.ndarray, np.ndarray]:
        """Joint pmf of (up-count among the k started up, up-count among the n-k started down) at time t,
        and the same under the stationary law; both shaped ``[k+1, n-k+1]``."""
        from scipy.stats import binom  # here, not at import: scipy.stats takes a second to load

        decay = self.lam**t
        p_up = min(max(self.pi + (1.0 - self.pi) * decay, 0.0), 1.0)
        p_down = min(max(self.pi - self.pi * decay, 0.0), 1.0)
        up_idx, down_idx = np.arange(k + 1), np.arange(n - k + 1)
        law = np.outer(binom.pmf(up_idx, k, p_up), binom.pmf(down_idx, n - k, p_down))
        stat = np.outer(binom.pmf(up_idx, k, self.pi), binom.pmf(down_idx, n - k, self.pi))
        return law, stat

    def worst_tv(self, t: int) -> float:
        """Worst-start TV of one chain of this layer after ``t`` steps (0 for a one-state layer)."""
        if self.starts != "both":
            return 0.0
        return max(self.pi, 1.0 - self.pi) * abs(self.lam) ** t


Classes = list[tuple[Layer, int]]
"""(layer, number of chains) per class of identical chains, sensors first."""


def classes_of(sensor_rates: np.ndarray, group_rates: np.ndarray) -> Classes:
    """The classes of identical chains among the sensors ``[d, 2]`` and the groups ``[G, 2]`` (rows:
    fail, recover), in order of first appearance, sensors before groups."""
    out: Classes = []
    for rates in (sensor_rates, group_rates):
        counts = Counter(tuple(float(v) for v in row) for row in np.asarray(rates).reshape(-1, 2))
        out += [(Layer.of(pf, pr), n) for (pf, pr), n in counts.items()]
    return out


def _cost(classes: Classes) -> int:
    starts = math.prod(len(layer.up_counts(n)) for layer, n in classes)
    cells = math.prod((n // 2 + 1) * (n - n // 2 + 1) for _, n in classes)
    return starts * cells


def is_exact(classes: Classes) -> bool:
    """Whether :func:`chain_tv` sums exactly (within :data:`EXACT_BUDGET`) rather than bounding."""
    return _cost(classes) <= EXACT_BUDGET


def chain_tv(classes: Classes, t: int) -> float:
    """Worst-start TV of the product chain after ``t`` steps: exact within the budget, else the union
    bound (see the module docstring)."""
    if t < 0:
        raise ValueError(f"t must be >= 0, got {t}")
    if not is_exact(classes):
        return min(1.0, sum(n * layer.worst_tv(t) for layer, n in classes))
    options = [[layer.block_pmfs(k, n, t) for k in layer.up_counts(n)] for layer, n in classes]
    worst = 0.0
    for combo in itertools.product(*options):
        law = reduce(np.multiply.outer, [c[0] for c in combo])
        stat = reduce(np.multiply.outer, [c[1] for c in combo])
        worst = max(worst, 0.5 * float(np.abs(law - stat).sum()))
    return min(worst, 1.0)


def mixing_time(classes: Classes, eps: float) -> int | float:
    """min t with :func:`chain_tv` <= eps; ``inf`` when a layer never mixes, 0 when nothing can fail."""
    if not 0.0 < eps < 1.0:
        raise ValueError(f"eps must be in (0, 1), got {eps}")
    if any(layer.never_mixes() for layer, _ in classes):
        return math.inf
    # Union bound: TV(t) <= (d + G) * max|lam|**t, which brackets the answer for a bisection (the
    # worst-start TV of any chain is non-increasing in t). One-state layers are already stationary.
    lam = max((abs(layer.lam) for layer, _ in classes if layer.starts == "both"), default=0.0)
    total = sum(n for _, n in classes)
    hi = 1 if lam == 0.0 else max(1, math.ceil(math.log(total / eps) / -math.log(lam)))
    if chain_tv(classes, 0) <= eps:
        return 0
    lo = 0  # invariant: tv(lo) > eps >= tv(hi)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if chain_tv(classes, mid) <= eps:
            hi = mid
        else:
            lo = mid
    return hi


__all__ = ["EXACT_BUDGET", "Layer", "chain_tv", "classes_of", "is_exact", "mixing_time", "two_state_pi"]
