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
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sensorppo.failure import features, mixing
from sensorppo.failure.faults import FaultSpec
from sensorppo.failure.mixing import two_state_pi as _two_state_pi
from sensorppo.failure.timing import SensorTiming

GroupsSpec = int | tuple[tuple[int, ...], ...]

_PROB_FIELDS = ("p_fail", "p_recover", "p_group_fail", "p_group_recover")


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

    Sensors and groups that fail at their own rates (:mod:`sensorppo.failure.features`): ``sensor_rates``
    lists ``(feature, p_fail, p_recover)`` exceptions to the shared sensor pair, ``group_rates`` lists
    ``(group, p_group_fail, p_group_recover)``, ``group_faults`` lists ``(group, FaultSpec)``. Such a model
    needs its number of features (explicit groups or ``names``); its scalar closed forms are the means of
    the per-feature ones over the observed features (:meth:`per_feature` lists them). ``timing`` lists
    ``(feature, SensorTiming)`` for delayed or slow sensors (:mod:`sensorppo.failure.timing`); it changes
    what a sensor reports, not when it fails, so no closed form of the chains. ``names`` and
    ``group_names`` label features and groups; ``label`` says where the model came from (a file), for
    messages.
    """

    p_fail: float
    p_recover: float
    p_group_fail: float
    p_group_recover: float
    groups: GroupsSpec = 3
    hidden: tuple[int, ...] = ()
    fault: FaultSpec = FaultSpec()
    sensor_rates: tuple[tuple[int, float, float], ...] = ()
    group_rates: tuple[tuple[int, float, float], ...] = ()
    group_faults: tuple[tuple[int, FaultSpec], ...] = ()
    timing: tuple[tuple[int, SensorTiming], ...] = ()
    names: tuple[str, ...] = ()
    group_names: tuple[str, ...] = ()
    label: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        self._check_hidden_and_fault()
        self._check_groups_and_probs()
        self._check_features()

    def _check_groups_and_probs(self) -> None:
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

    def _check_features(self) -> None:
        """Names, per-feature and per-group exceptions: shapes, ranges and the known number of features."""
        names, group_names = tuple(str(n) for n in self.names), tuple(str(n) for n in self.group_names)
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "group_names", group_names)
        dim = self.dim
        if names and not isinstance(self.groups, int) and len(names) != sum(len(g) for g in self.groups):
            raise ValueError(f"{len(names)} names for {sum(len(g) for g in self.groups)} grouped features")
        if len(set(names)) != len(names):
            raise ValueError(f"feature names must be distinct, got {list(names)}")
        if group_names and len(group_names) != self.n_groups:
            raise ValueError(f"{len(group_names)} group names for {self.n_groups} groups")
        if (self.sensor_rates or self.group_rates) and dim is None:
            raise ValueError("per-sensor or per-group rates need the number of features: give explicit groups "
                             "or names")
        object.__setattr__(self, "sensor_rates", features.normalise_rates(self.sensor_rates, dim, "sensor_rates"))
        object.__setattr__(self, "group_rates",
                           features.normalise_rates(self.group_rates, self.n_groups, "group_rates"))
        object.__setattr__(self, "group_faults", features.normalise_faults(self.group_faults, self.n_groups))
        object.__setattr__(self, "timing", features.normalise_timing(self.timing, dim))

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

    @property
    def dim(self) -> int | None:
        """The number of features when the model fixes it (names or explicit groups), else None."""
        if self.names:
            return len(self.names)
        return None if isinstance(self.groups, int) else sum(len(g) for g in self.groups)

    @property
    def heterogeneous(self) -> bool:
        """Whether some sensor or group has rates of its own."""
        return bool(self.sensor_rates or self.group_rates)

    @property
    def zeroes_faults(self) -> bool:
        """Whether every failed feature reads 0 (the paper's model): the fault of every group is zero."""
        return self.fault.is_zero and all(spec.is_zero for _, spec in self.group_faults)

    def sensor_arrays(self, obs_dim: int) -> tuple[np.ndarray, np.ndarray]:
        """Each feature's sensor-chain (p_fail, p_recover), arrays of length ``obs_dim``."""
        return features.sensor_arrays(self, obs_dim)

    def sensor_timings(self, obs_dim: int) -> list[SensorTiming]:
        """Each feature's timing (instant unless ``timing`` names it), a list of length ``obs_dim``."""
        return features.sensor_timings(self, obs_dim)

    def group_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """Each group's (p_group_fail, p_group_recover), arrays of length G."""
        return features.group_arrays(self)

    def per_feature(self, obs_dim: int) -> list[dict[str, Any]]:
        """Each feature's name, group, fault and closed forms (the paper's model with its own rates)."""
        return features.per_feature(self, obs_dim)

    def group_index(self, obs_dim: int) -> np.ndarray:
        """Group of each feature: an int array of length ``obs_dim`` with values in ``0..G-1``.

        Also checks the hidden features against ``obs_dim``."""
        if obs_dim < 1:
            raise ValueError(f"obs_dim must be >= 1, got {obs_dim}")
        if (self.names or self.label) and self.dim is not None and obs_dim != self.dim:
            where = f"the failure condition {self.label}" if self.label else "this failure model"
            listed = f" ({', '.join(self.names)})" if self.names else ""
            raise ValueError(f"{where} describes {self.dim} sensors{listed}, but the observation has {obs_dim} "
                             "features")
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
        if not self.heterogeneous:
            return np.where(self.observed(obs_dim), self.pi_x, 0.0)
        pi_z = features.stationary_up(*self.sensor_arrays(obs_dim))
        pi_y = features.stationary_up(*self.group_arrays())[self.group_index(obs_dim)]
        return np.where(self.observed(obs_dim), pi_z * pi_y, 0.0)

    @property
    def pi_z(self) -> float:
        """Stationary up-probability of one sensor, p_recover / (p_fail + p_recover)."""
        if self.heterogeneous:
            return features.feature_mean(self, "pi_z")
        return _two_state_pi(self.p_fail, self.p_recover)

    @property
    def pi_y(self) -> float:
        """Stationary up-probability of one group."""
        if self.heterogeneous:
            return features.feature_mean(self, "pi_y")
        return _two_state_pi(self.p_group_fail, self.p_group_recover)

    @property
    def pi_x(self) -> float:
        """Stationary availability of a feature, pi_z * pi_y (the layers are independent)."""
        if self.heterogeneous:
            return features.feature_mean(self, "pi_x")
        return self.pi_z * self.pi_y

    @property
    def p_fail_eff(self) -> float:
        """Paper eq. (1): 1 - (1 - p_fail)(1 - p_group_fail); exact P(x_{t+1}=0 | x_t=1)."""
        if self.heterogeneous:
            return features.feature_mean(self, "p_fail_eff")
        return 1.0 - (1.0 - self.p_fail) * (1.0 - self.p_group_fail)

    @property
    def p_recover_eff(self) -> float:
        """Paper eq. (2): p_recover * p_group_recover (an approximation; see ``p_recover_stationary``)."""
        if self.heterogeneous:
            return features.feature_mean(self, "p_recover_eff")
        return self.p_recover * self.p_group_recover

    @property
    def p_recover_stationary(self) -> float:
        """Exact stationary P(x_{t+1}=1 | x_t=0) = pi_x p_fail_eff / (1 - pi_x).

        The feature's down-runs are not geometric (x is not Markov), but by renewal-reward their mean
        length is exactly ``1 / p_recover_stationary``. Undefined (NaN) when features never fail.
        """
        if self.heterogeneous:
            return features.feature_mean(self, "p_recover_stationary")
        if self.pi_x >= 1.0:
            return math.nan
        return self.pi_x * self.p_fail_eff / (1.0 - self.pi_x)

    @property
    def mean_outage(self) -> float:
        """Mean length in steps of a feature's outage under the stationary law (NaN if none occur)."""
        if self.heterogeneous:
            return features.feature_mean(self, "mean_outage")
        rate = self.p_recover_stationary
        return math.nan if math.isnan(rate) else (math.inf if rate == 0.0 else 1.0 / rate)

    @property
    def gap_sensor(self) -> float:
        """Spectral gap of the sensor chain, p_fail + p_recover (1 minus its second eigenvalue 1 - gap); the
        chain's distance from stationarity contracts by |1 - gap| per step. With per-sensor rates, the
        smallest over the sensors."""
        if self.sensor_rates:
            return float(np.min(np.add(*self.sensor_arrays(self.dim))))
        return self.p_fail + self.p_recover

    @property
    def gap_group(self) -> float:
        """Spectral gap of the group chain, p_group_fail + p_group_recover (1 minus its second eigenvalue
        1 - gap); the chain's distance from stationarity contracts by |1 - gap| per step. With per-group
        rates, the smallest over the groups."""
        if self.group_rates:
            return float(np.min(np.add(*self.group_arrays())))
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

    def _classes(self, obs_dim: int) -> mixing.Classes:
        self.group_index(obs_dim)  # validates obs_dim against the groups
        return mixing.classes_of(np.stack(self.sensor_arrays(obs_dim), axis=1),
                                 np.stack(self.group_arrays(), axis=1))

    def mixing_is_exact(self, obs_dim: int) -> bool:
        """Whether the mixing numbers are exact (always with shared rates) rather than the union bound
        (:mod:`sensorppo.failure.mixing`, many distinct per-sensor rates)."""
        return mixing.is_exact(self._classes(obs_dim))

    def mask_chain_tv(self, obs_dim: int, t: int) -> float:
        """Worst-start total-variation distance of the chain (z, y) from its stationary law after t steps.

        A start is summarised by (k sensors up, m groups up) per class of identical chains; the law at time
        t is then a product of i.i.d. Bernoulli blocks, and the likelihood ratio against the stationary
        product depends only on the up-count in each block, so the TV equals that of the count vectors
        (sums over count tuples; :mod:`sensorppo.failure.mixing`).
        """
        return mixing.chain_tv(self._classes(obs_dim), t)

    def exact_mixing_time(self, obs_dim: int, eps: float = 1 / 8) -> int | float:
        """Exact t_mix(eps) = min t with worst-start TV <= eps of the chain generating the mask.

        Returns ``math.inf`` when a layer never mixes (gap 0 or gap 2) and 0 when no feature can ever
        fail. The mask is a function of the chain, so this also bounds the mask's mixing time. With many
        distinct per-sensor rates it is the union bound's (an upper bound; :meth:`mixing_is_exact`).
        """
        return mixing.mixing_time(self._classes(obs_dim), eps)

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
        return {**out, **features.describe_features(self, obs_dim)}
