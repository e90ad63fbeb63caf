"""The two-layer Markov sensor-failure model: parameters, closed forms and the exact mixing time.

Sensor ``i`` has a status ``z_i`` (two-state chain: up -> down w.p. ``p_fail``, down -> up w.p.
``p_recover``); group ``j`` has a status ``y_j`` with ``p_group_fail`` / ``p_group_recover``. Feature ``i``
in group ``g(i)`` is observed iff ``x_i = z_i * y_{g(i)} = 1``. All ``d + G`` chains are independent.

The mask ``x`` is a function of the chain ``(z_1..z_d, y_1..y_G)``, so the total-variation distance of the
mask's law from its stationary law is at most the chain's (TV cannot grow under a measurable map). The
mixing times here are those of the chain, hence upper bounds for the mask.

Conventions for degenerate layers:

- a layer with ``p_fail = 0`` is always up once up, so its stationary up-probability is 1 (also when
  ``p_recover = 0``, where any law is stationary: sensors that cannot fail count as up);
- mixing is measured from the worst start inside the states the stationary law charges plus, for a
  layer that moves both ways, both states. A layer with ``p_fail = 0 < p_recover`` only ever sits up (the
  down state is transient and no start mode puts it there), so it contributes nothing;
- a layer with gap 0 (frozen) or gap 2 (period-2 flip-flop) never mixes: the mixing time is ``inf``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import binom

from sensorppo.failure.faults import FaultSpec

GroupsSpec = int | tuple[tuple[int, ...], ...]

_PROB_FIELDS = ("p_fail", "p_recover", "p_group_fail", "p_group_recover")


def _two_state_pi(p_fail: float, p_recover: float) -> float:
    """Stationary up-probability of a two-state chain (1 when it cannot fail)."""
    if p_fail == 0.0:
        return 1.0
    return p_recover / (p_fail + p_recover)


@dataclass(frozen=True)
class _Layer:
    """One block of identical two-state chains: its stationary law and its decay factor."""

    pi: float
    lam: float  # 1 - gap: P(up at t | start) - pi decays as lam**t
    starts: str  # "both" | "up" | "down": start states inside the chain's recurrent part

    @classmethod
    def of(cls, p_fail: float, p_recover: float) -> _Layer:
        gap = p_fail + p_recover
        if gap == 0.0 or (p_fail > 0.0 and p_recover > 0.0):
            starts = "both"
        elif p_fail == 0.0:
            starts = "up"  # down is transient and never used as a start
        else:
            starts = "down"  # p_recover == 0: down is absorbing
        return cls(pi=_two_state_pi(p_fail, p_recover), lam=1.0 - gap, starts=starts)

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
        decay = self.lam**t
        p_up = min(max(self.pi + (1.0 - self.pi) * decay, 0.0), 1.0)
        p_down = min(max(self.pi - self.pi * decay, 0.0), 1.0)
        up_idx, down_idx = np.arange(k + 1), np.arange(n - k + 1)
        law = np.outer(binom.pmf(up_idx, k, p_up), binom.pmf(down_idx, n - k, p_down))
        stat = np.outer(binom.pmf(up_idx, k, self.pi), binom.pmf(down_idx, n - k, self.pi))
        return law, stat


@dataclass(frozen=True)
class FailureParams:
    """Parameters of the two-layer failure model.

    ``groups`` is either a number of groups (features split into that many contiguous blocks, as
    ``np.array_split`` does) or explicit, disjoint feature-index lists that must partition
    ``0..obs_dim-1`` (checked in :meth:`group_index`, where ``obs_dim`` is known).

    ``hidden`` lists features that are never observed (a static mask: each behaves as a sensor that is
    down from the start and never recovers, p_fail = 1, p_recover = 0); their chains still run, so the
    random numbers drawn are the same with or without it. ``fault`` is what a faulty sensor reports
    (:mod:`sensorppo.failure.faults`); it changes no closed form. The scalar closed forms (``pi_x``, the
    effective rates, the outage means) are those of a feature that is not hidden; :meth:`availability`
    gives the per-feature ``pi_x`` (0 for hidden features).
    """

    p_fail: float
    p_recover: float
    p_group_fail: float
    p_group_recover: float
    groups: GroupsSpec = 3
    hidden: tuple[int, ...] = ()
    fault: FaultSpec = FaultSpec()

    def __post_init__(self) -> None:
        self._check_hidden_and_fault()
        for name in _PROB_FIELDS:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
                raise TypeError(f"{name} must be a number, got {value!r}")
            if not 0.0 <= float(value) <= 1.0:  # also rejects NaN
                raise ValueError(f"{name} must be in [0, 1], got {value}")
            object.__setattr__(self, name, float(value))
        groups = self.groups
        if isinstance(groups, bool):
            raise TypeError(f"groups must be an int or a sequence of index lists, got {groups!r}")
        if isinstance(groups, int | np.integer):
            if groups < 1:
                raise ValueError(f"groups must be >= 1, got {groups}")
            object.__setattr__(self, "groups", int(groups))
            return
        # Explicit lists: normalise to nested tuples so the dataclass stays hashable.
        try:
            lists = tuple(tuple(int(i) for i in g) for g in groups)
        except TypeError as err:
            raise TypeError(f"groups must be an int or a sequence of index lists, got {groups!r}") from err
        if not lists:
            raise ValueError("groups must hold at least one index list")
        seen: set[int] = set()
        for j, g in enumerate(lists):
            if not g:
                raise ValueError(f"group {j} is empty; every group needs at least one feature")
            for i in g:
                if i < 0:
                    raise ValueError(f"group {j} holds a negative feature index {i}")
                if i in seen:
                    raise ValueError(f"feature {i} appears in more than one group; groups must be disjoint")
                seen.add(i)
        object.__setattr__(self, "groups", lists)

    def _check_hidden_and_fault(self) -> None:
        try:
            hidden = tuple(sorted({int(i) for i in self.hidden}))
        except TypeError as err:
            raise TypeError(f"hidden must be a sequence of feature indices, got {self.hidden!r}") from err
        if hidden and hidden[0] < 0:
            raise ValueError(f"hidden holds a negative feature index {hidden[0]}")
        object.__setattr__(self, "hidden", hidden)
        if not isinstance(self.fault, FaultSpec):
            raise TypeError(f"fault must be a FaultSpec, got {self.fault!r}")

    # ----- structure -------------------------------------------------------------------------------------

    @property
    def n_groups(self) -> int:
        """Number of groups G."""
        return self.groups if isinstance(self.groups, int) else len(self.groups)

    def group_index(self, obs_dim: int) -> np.ndarray:
        """Group of each feature: an int array of length ``obs_dim`` with values in ``0..G-1``.

        Also checks the hidden features against ``obs_dim``."""
        if obs_dim < 1:
            raise ValueError(f"obs_dim must be >= 1, got {obs_dim}")
        if self.hidden and self.hidden[-1] >= obs_dim:
            raise ValueError(f"hidden feature {self.hidden[-1]} is out of range for an observation of "
                             f"{obs_dim} features (indices 0..{obs_dim - 1})")
        out = np.empty(obs_dim, dtype=np.int64)
        if isinstance(self.groups, int):
            if self.groups > obs_dim:
                raise ValueError(
                    f"{self.groups} groups but the observation has {obs_dim} features; "
                    "groups must be <= the number of features"
                )
            for j, block in enumerate(np.array_split(np.arange(obs_dim), self.groups)):
                out[block] = j
            return out
        covered = sorted(i for g in self.groups for i in g)
        if covered != list(range(obs_dim)):
            missing = sorted(set(range(obs_dim)) - set(covered))
            extra = sorted(i for i in covered if i >= obs_dim)
            raise ValueError(
                f"explicit groups must partition the {obs_dim} feature indices 0..{obs_dim - 1}; "
                f"missing {missing}, out of range {extra}"
            )
        for j, g in enumerate(self.groups):
            out[list(g)] = j
        return out

    def observed(self, obs_dim: int) -> np.ndarray:
        """Bool array of length ``obs_dim``: False for the hidden features."""
        self.group_index(obs_dim)
        keep = np.ones(obs_dim, dtype=bool)
        keep[list(self.hidden)] = False
        return keep

    # ----- closed forms ----------------------------------------------------------------------------------

    def availability(self, obs_dim: int) -> np.ndarray:
        """Per-feature stationary availability: ``pi_x`` for observed features, 0 for hidden ones."""
        return np.where(self.observed(obs_dim), self.pi_x, 0.0)

    @property
    def pi_z(self) -> float:
        """Stationary up-probability of one sensor, p_recover / (p_fail + p_recover)."""
        return _two_state_pi(self.p_fail, self.p_recover)

    @property
    def pi_y(self) -> float:
        """Stationary up-probability of one group."""
        return _two_state_pi(self.p_group_fail, self.p_group_recover)

    @property
    def pi_x(self) -> float:
        """Stationary availability of a feature, pi_z * pi_y (the layers are independent)."""
        return self.pi_z * self.pi_y

    @property
    def p_fail_eff(self) -> float:
        """Paper eq. (1): 1 - (1 - p_fail)(1 - p_group_fail); exact P(x_{t+1}=0 | x_t=1)."""
        return 1.0 - (1.0 - self.p_fail) * (1.0 - self.p_group_fail)

    @property
    def p_recover_eff(self) -> float:
        """Paper eq. (2): p_recover * p_group_recover (an approximation; see ``p_recover_stationary``)."""
        return self.p_recover * self.p_group_recover

    @property
    def p_recover_stationary(self) -> float:
        """Exact stationary P(x_{t+1}=1 | x_t=0) = pi_x p_fail_eff / (1 - pi_x).

        The feature's down-runs are not geometric (x is not Markov), but by renewal-reward their mean
        length is exactly ``1 / p_recover_stationary``. Undefined (NaN) when features never fail.
        """
        if self.pi_x >= 1.0:
            return math.nan
        return self.pi_x * self.p_fail_eff / (1.0 - self.pi_x)

    @property
    def mean_outage(self) -> float:
        """Mean length in steps of a feature's outage under the stationary law (NaN if none occur)."""
        rate = self.p_recover_stationary
        return math.nan if math.isnan(rate) else (math.inf if rate == 0.0 else 1.0 / rate)

    @property
    def gap_sensor(self) -> float:
        """Spectral gap of the sensor chain, p_fail + p_recover (1 minus its second eigenvalue 1 - gap); the
        chain's distance from stationarity contracts by |1 - gap| per step."""
        return self.p_fail + self.p_recover

    @property
    def gap_group(self) -> float:
        """Spectral gap of the group chain, p_group_fail + p_group_recover (1 minus its second eigenvalue
        1 - gap); the chain's distance from stationarity contracts by |1 - gap| per step."""
        return self.p_group_fail + self.p_group_recover

    @property
    def tau_bound(self) -> float:
        """The paper's mixing-time shortcut ln 4 / min(gap_sensor, gap_group) (inf for gap 0).

        Not an upper bound on the mixing time: a two-state chain contracts by |1 - gap| per step, which
        exceeds e^-gap when gap > 1 (the paper's groups: gap 1.45, |1 - gap| = 0.45 > e^-1.45 = 0.235), and
        the product of the d + G chains mixes more slowly than any one of them. ``exact_mixing_time`` is exact.
        """
        gap = min(self.gap_sensor, self.gap_group)
        return math.inf if gap == 0.0 else math.log(4.0) / gap

    # ----- exact mixing ----------------------------------------------------------------------------------

    def _layers(self, obs_dim: int) -> tuple[int, int, _Layer, _Layer]:
        self.group_index(obs_dim)  # validates obs_dim against the groups
        return (obs_dim, self.n_groups, _Layer.of(self.p_fail, self.p_recover),
                _Layer.of(self.p_group_fail, self.p_group_recover))

    def mask_chain_tv(self, obs_dim: int, t: int) -> float:
        """Worst-start total-variation distance of the chain (z, y) from its stationary law after t steps.

        A start is summarised by (k sensors up, m groups up); the law at time t is then a product of four
        i.i.d. Bernoulli blocks, and the likelihood ratio against the stationary product depends only on
        the up-count in each block, so the TV equals that of the count vectors (sums over count tuples).
        """
        if t < 0:
            raise ValueError(f"t must be >= 0, got {t}")
        d, n_groups, sensors, groups = self._layers(obs_dim)
        sensor_blocks = [sensors.block_pmfs(k, d, t) for k in sensors.up_counts(d)]
        worst = 0.0
        for m in groups.up_counts(n_groups):
            g_law, g_stat = groups.block_pmfs(m, n_groups, t)
            for s_law, s_stat in sensor_blocks:
                diff = np.multiply.outer(s_law, g_law) - np.multiply.outer(s_stat, g_stat)
                worst = max(worst, 0.5 * float(np.abs(diff).sum()))
        return min(worst, 1.0)

    def exact_mixing_time(self, obs_dim: int, eps: float = 1 / 8) -> int | float:
        """Exact t_mix(eps) = min t with worst-start TV <= eps of the chain generating the mask.

        Returns ``math.inf`` when a layer never mixes (gap 0 or gap 2) and 0 when no feature can ever
        fail. The mask is a function of the chain, so this also bounds the mask's mixing time.
        """
        if not 0.0 < eps < 1.0:
            raise ValueError(f"eps must be in (0, 1), got {eps}")
        d, n_groups, sensors, groups = self._layers(obs_dim)
        if sensors.never_mixes() or groups.never_mixes():
            return math.inf
        # Union bound: TV(t) <= (d + G) * max|lam|**t, which brackets the answer for a bisection
        # (the worst-start TV of any chain is non-increasing in t).
        # Layers restricted to one state are already stationary and do not slow mixing.
        lam = max((abs(layer.lam) for layer in (sensors, groups) if layer.starts == "both"), default=0.0)
        if lam == 0.0:
            hi = 1
        else:
            hi = max(1, math.ceil(math.log((d + n_groups) / eps) / -math.log(lam)))
        if self.mask_chain_tv(obs_dim, 0) <= eps:
            return 0
        lo = 0  # invariant: tv(lo) > eps >= tv(hi)
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if self.mask_chain_tv(obs_dim, mid) <= eps:
                hi = mid
            else:
                lo = mid
        return hi

    # ----- summary ---------------------------------------------------------------------------------------

    def describe(self, obs_dim: int | None = None) -> dict[str, Any]:
        """Closed-form summary; with ``obs_dim`` also the exact mixing times (eps = 1/4 and 1/8).

        Two different numbers are called a "recovery rate" for the paper setting: eq. (2) gives
        ``p_recover_eff`` = 0.9 * 0.9 = 0.81, while the paper text's "60%" matches the availability
        ``pi_x`` ~= 0.614 (the fraction of time a feature is observed).
        """
        out: dict[str, Any] = {
            "p_fail": self.p_fail,
            "p_recover": self.p_recover,
            "p_group_fail": self.p_group_fail,
            "p_group_recover": self.p_group_recover,
            "groups": self.groups,
            "pi_z": self.pi_z,
            "pi_y": self.pi_y,
            "pi_x": self.pi_x,
            "p_fail_eff": self.p_fail_eff,
            "p_recover_eff": self.p_recover_eff,
            "p_recover_stationary": self.p_recover_stationary,
            "mean_outage_sensor": math.inf if self.p_recover == 0 else 1.0 / self.p_recover,
            "mean_outage_group": math.inf if self.p_group_recover == 0 else 1.0 / self.p_group_recover,
            "mean_outage_feature": self.mean_outage,
            "gap_sensor": self.gap_sensor,
            "gap_group": self.gap_group,
            "tau_bound": self.tau_bound,
            "note": (
                f"p_recover_eff (eq. 2) = {self.p_recover_eff:.3f} is a per-step recovery probability; "
                f"pi_x = {self.pi_x:.3f} is the availability. The paper's 'effective recovery rate of 60%' "
                "for its setting matches pi_x (~0.614), not eq. 2 (0.81)."
            ),
        }
        if self.hidden:
            out["hidden"] = list(self.hidden)
            out["hidden_note"] = ("pi_x and the outage numbers are those of an observed feature; hidden features "
                                  "have pi_x = 0")
        if not self.fault.is_zero:
            out.update(self.fault.describe())
        if obs_dim is not None:
            out["obs_dim"] = obs_dim
            if self.hidden:
                out["availability_mean"] = float(self.availability(obs_dim).mean())
            out["t_mix_1/4"] = self.exact_mixing_time(obs_dim, 0.25)
            out["t_mix_1/8"] = self.exact_mixing_time(obs_dim, 0.125)
        return out
