"""Fit the two-layer failure process to sensor logs: maximum likelihood by EM, bootstrap intervals over
episodes, and the one-layer (independent sensors) fit it is compared with.

The model: sensor ``i`` has its chain ``z_i`` (p_fail, p_recover), group ``g`` its chain ``y_g``
(p_group_fail, p_group_recover), a logged mask is ``x_i = z_i * y_g``; sensors in no group have no group
layer (``x_i = z_i``). Rates are shared by all sensors and by all groups (4 parameters) or, with
``per_sensor``, one pair per sensor and one per group. Each episode starts in the stationary law.

The E-step is exact for any group size (:mod:`sensorppo.failure.fit.em`: a forward-backward over the
blackout steps at which the group is up); EM then climbs the exact likelihood. Intervals: the fit
repeated on episodes drawn with replacement (percentile bootstrap; the episodes are the independent
units). Pure functions of numpy arrays; reading, plotting and the command are elsewhere.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from sensorppo.failure.fit.data import GroupStats, SensorLog, blackout_starts, chain_stats, group_stats, outage_starts
from sensorppo.failure.fit.em import Chains, group_estep, m_step

PARAMS = ("p_fail", "p_recover", "p_group_fail", "p_group_recover")
MIN_OUTAGES = 10
"""Fewer sensor outages in a whole log than this is too few events to fit anything."""
MIN_BLACKOUTS = 3
"""Fewer group blackouts (every sensor of a group down) than this is too few to fit a group layer."""
MIN_PER_SENSOR = 3
"""With per-sensor rates: fewest outages of one sensor (or blackouts of one group), unless none at all."""
MAX_BLACKOUT = 10_000
"""Longest blackout (every sensor of a group down) fitted: memory is O(length x sensors), but each E-step
takes O(length x mixing horizon) time in a loop over the steps (about 1.5 s at this length)."""


@dataclass(frozen=True)
class Problem:
    """A log prepared for fitting: its groups, the statistics of each, the sensors without a group."""

    log: SensorLog
    groups: tuple[tuple[int, ...], ...]
    group_names: tuple[str, ...]
    stats: tuple
    ungrouped: tuple[int, ...]
    free: np.ndarray  # [E, m, 6] counts of the ungrouped sensors' chains (fully observed)
    chains: np.ndarray  # [E, d, 6] every sensor's mask as a chain: the one-layer model's data

    @property
    def n_episodes(self) -> int:
        return len(self.log.starts) - 1

    @property
    def n_steps(self) -> int:
        return int(self.log.masks.shape[0])


def check_information(log: SensorLog) -> None:
    """Refuse at once a log in which no sensor ever changes state within an episode: it holds no transition,
    so no rate can be estimated (and an all-down log would be one blackout as long as the log)."""
    changes = sum(int((x[1:] != x[:-1]).sum()) for x in log.episodes)
    if changes:
        return
    what = ("every sensor is down on every row" if not log.masks.any() else
            "every sensor is up on every row" if log.masks.all() else "no sensor changes state within an episode")
    raise ValueError(f"{log.source}: nothing to fit: {what} ({log.masks.shape[0]} rows, {len(log.names)} sensors); "
                     "the rates need sensors that fail and recover inside the log")


def check_blackouts(log: SensorLog, groups: tuple[tuple[int, ...], ...], group_names: tuple[str, ...],
                    stats: tuple[GroupStats, ...]) -> None:
    """Refuse a blackout longer than :data:`MAX_BLACKOUT`, naming the group, its length and its first line."""
    for name, st in zip(group_names, stats, strict=True):
        if len(st.runs.length) and (longest := int(st.runs.length.max())) > MAX_BLACKOUT:
            r = int(np.argmax(st.runs.length))
            first = int(log.starts[st.runs.episode[r]]) + int(st.runs.offset[r])
            raise ValueError(f"{log.source}: group {name!r} is down as a whole for {longest} steps from line "
                             f"{first + 2}; the fitter takes blackouts of at most {MAX_BLACKOUT} steps (leave the "
                             "group out of --groups, or cut the blackout out of the log)")


def prepare(log: SensorLog, groups: tuple[tuple[int, ...], ...] = (), group_names: tuple[str, ...] = ()) -> Problem:
    """Compute the statistics once; a bootstrap then only reweights episodes. No groups: the one-layer
    model (every sensor its own chain). A log without information or with a blackout past the bound is
    refused here, before any E-step."""
    check_information(log)
    owned = {i for g in groups for i in g}
    ungrouped = tuple(i for i in range(len(log.names)) if i not in owned)
    everyone = tuple(range(len(log.names)))
    stats = tuple(group_stats(log, g) for g in groups)
    check_blackouts(log, groups, group_names, stats)
    return Problem(log, groups, group_names, stats, ungrouped, chain_stats(log, ungrouped), chain_stats(log, everyone))


@dataclass
class Estimate:
    """Fitted rates per sensor [d] and per group [G] (equal entries when shared) and the log-likelihood."""

    p_fail: np.ndarray
    p_recover: np.ndarray
    p_group_fail: np.ndarray
    p_group_recover: np.ndarray
    loglik: float = float("nan")
    iterations: int = 0

    def copy(self) -> Estimate:
        return Estimate(self.p_fail.copy(), self.p_recover.copy(), self.p_group_fail.copy(),
                        self.p_group_recover.copy(), self.loglik, self.iterations)


def _expected(problem: Problem, est: Estimate, w: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Exact log-likelihood and the expected counts of every sensor chain [d, 6] and group chain [G, 6]."""
    d, n_groups = len(problem.log.names), len(problem.groups)
    zc, yc, ll = np.zeros((d, 6)), np.zeros((n_groups, 6)), 0.0
    for g, (idx, st) in enumerate(zip(problem.groups, problem.stats, strict=True)):
        sel = list(idx)
        es = group_estep(st, w, Chains(est.p_fail[sel], est.p_recover[sel]),
                         Chains(est.p_group_fail[g:g + 1], est.p_group_recover[g:g + 1]))
        ll += es.loglik
        zc[sel] += es.z
        yc[g] += es.y
    if problem.ungrouped:
        sel = list(problem.ungrouped)
        counts = np.einsum("e,eic->ic", w, problem.free)
        zc[sel] += counts
        ll += float((counts * Chains(est.p_fail[sel], est.p_recover[sel]).log_terms()).sum())
    return ll, zc, yc


def _maximise(zc: np.ndarray, yc: np.ndarray, est: Estimate, per_sensor: bool) -> Estimate:
    d, n_groups = len(est.p_fail), len(est.p_group_fail)
    if per_sensor:
        z = m_step(zc, Chains(est.p_fail, est.p_recover))
        y = m_step(yc, Chains(est.p_group_fail, est.p_group_recover))
        return Estimate(z.fail, z.recover, y.fail, y.recover)
    z = m_step(zc.sum(0, keepdims=True), Chains(est.p_fail[:1], est.p_recover[:1]))
    if not n_groups:  # the one-layer model: no group chain
        return Estimate(np.full(d, z.fail[0]), np.full(d, z.recover[0]), np.zeros(0), np.zeros(0))
    y = m_step(yc.sum(0, keepdims=True), Chains(est.p_group_fail[:1], est.p_group_recover[:1]))
    return Estimate(np.full(d, z.fail[0]), np.full(d, z.recover[0]), np.full(n_groups, y.fail[0]),
                    np.full(n_groups, y.recover[0]))


def initial(problem: Problem) -> Estimate:
    """A start for EM: sensor rates from the known transitions, group rates from the blackouts."""
    zc = problem.free.sum((0, 1))
    for st in problem.stats:
        zc = zc + st.z_known.sum((0, 1))
    f = np.clip(zc[1] / max(zc[0] + zc[1], 1.0), 0.01, 0.9)
    r = np.clip(zc[2] / max(zc[2] + zc[3], 1.0), 0.05, 0.95)
    lengths = np.concatenate([st.runs.length for st in problem.stats]) if problem.stats else np.ones(1)
    steps = sum(float(st.y_known[:, 0].sum()) for st in problem.stats) + 1.0
    gf = np.clip(len(lengths) / steps, 0.01, 0.9)
    gr = np.clip(1.0 / max(float(np.mean(lengths)) if len(lengths) else 2.0, 1.0), 0.05, 0.95)
    d, n_groups = len(problem.log.names), len(problem.groups)
    return Estimate(np.full(d, f), np.full(d, r), np.full(n_groups, gf), np.full(n_groups, gr))


def fit_two_layer(problem: Problem, per_sensor: bool = False, weights: np.ndarray | None = None,
                  start: Estimate | None = None, tol: float = 1e-9, max_iter: int = 2000) -> Estimate:
    """Maximum likelihood by EM (each iteration raises the exact likelihood); stops when an iteration
    gains less than ``tol`` relative."""
    w = np.ones(problem.n_episodes) if weights is None else np.asarray(weights, dtype=np.float64)
    est = (start or initial(problem)).copy()
    prev = -np.inf
    for it in range(1, max_iter + 1):
        ll, zc, yc = _expected(problem, est, w)
        if ll - prev < tol * abs(ll):
            est.loglik, est.iterations = ll, it
            return est
        prev = ll
        est = _maximise(zc, yc, est, per_sensor)
    est.loglik, est.iterations = _expected(problem, est, w)[0], max_iter
    return est


def fit_one_layer(problem: Problem, per_sensor: bool = False,
                  weights: np.ndarray | None = None) -> tuple[Chains, float]:
    """Every sensor's mask as its own two-state chain (no groups): rates and log-likelihood."""
    w = np.ones(problem.n_episodes) if weights is None else np.asarray(weights, dtype=np.float64)
    counts = np.einsum("e,eic->ic", w, problem.chains)
    d = counts.shape[0]
    ch = m_step(counts) if per_sensor else m_step(counts.sum(0, keepdims=True))
    if not per_sensor:
        ch = Chains(np.full(d, ch.fail[0]), np.full(d, ch.recover[0]))
    return ch, float((counts * ch.log_terms()).sum())


# --------------------------------------------------------------------------- checks and the whole fit


def model_name(two_layer: bool, per_sensor: bool) -> str:
    return f"{'two' if two_layer else 'one'}-layer, {'per-sensor' if per_sensor else 'shared'} rates"


@dataclass
class Fit:
    """The estimate, its bootstrap intervals, the one-layer comparison and notes for the reader."""

    problem: Problem
    per_sensor: bool
    estimate: Estimate
    low: Estimate
    high: Estimate
    one_layer: Chains
    one_layer_loglik: float
    n_boot: int
    level: float
    fixed: dict[str, list[int]] = field(default_factory=dict)  # "sensors"/"groups" never down: not fitted
    notes: list[str] = field(default_factory=list)
    models: list = field(default_factory=list)  # the candidates compared by BIC (sensorppo.failure.fit.select)
    recommended: str = ""
    recommendation: str = ""

    @property
    def name(self) -> str:
        """Which model this is, as the comparison names it."""
        return model_name(bool(self.problem.groups), self.per_sensor)

    @property
    def n_params(self) -> tuple[int, int]:
        """Free parameters of the two-layer and the one-layer model."""
        d, n_groups = len(self.problem.log.names), len(self.problem.groups)
        if not self.per_sensor:
            return (4 if n_groups else 2), 2
        pinned = 2 * len(self.fixed.get("sensors", [])) + 2 * len(self.fixed.get("groups", []))
        return 2 * d + 2 * n_groups - pinned, 2 * d - 2 * len(self.fixed.get("sensors", []))

    def comparison(self) -> dict[str, float]:
        """Log-likelihoods and information criteria of both models (lower AIC/BIC: preferred)."""
        k2, k1 = self.n_params
        n = self.problem.n_steps
        ll2, ll1 = self.estimate.loglik, self.one_layer_loglik
        return {"loglik_two_layer": ll2, "loglik_one_layer": ll1, "loglik_gain": ll2 - ll1,
                "params_two_layer": k2, "params_one_layer": k1,
                "aic_two_layer": 2 * k2 - 2 * ll2, "aic_one_layer": 2 * k1 - 2 * ll1,
                "bic_two_layer": k2 * np.log(n) - 2 * ll2, "bic_one_layer": k1 * np.log(n) - 2 * ll1}


def check_events(problem: Problem, per_sensor: bool) -> tuple[dict[str, list[int]], list[str]]:
    """Refuse logs with too few events, naming what is missing; with per-sensor rates, the sensors that are
    never down and the groups never blacked out are returned (fitted as never failing), with notes."""
    log, src = problem.log, problem.log.source
    outages = outage_starts(log)
    if outages.sum() < MIN_OUTAGES:
        raise ValueError(f"{src}: too few events to fit: {int(outages.sum())} sensor outages in "
                         f"{problem.n_steps} steps (at least {MIN_OUTAGES} are needed); a longer log is needed")
    if problem.n_episodes < 2:
        raise ValueError(f"{src}: one episode; the intervals resample episodes, so at least 2 are needed (add an "
                         "'episode' column, or cut the log into pieces with --blocks N)")
    blackouts = [blackout_starts(st) for st in problem.stats]
    if not per_sensor:
        if problem.groups and sum(blackouts) < MIN_BLACKOUTS:
            raise ValueError(f"{src}: too few events to fit the group layer: {sum(blackouts)} steps on which every "
                             f"sensor of a group is down begin a blackout (at least {MIN_BLACKOUTS} are needed); "
                             "as far as this log shows, the sensors fail independently (the one-layer model)")
        return {}, []
    fixed: dict[str, list[int]] = {"sensors": [], "groups": []}
    notes = []
    for i, n in enumerate(outages):
        if n == 0:
            fixed["sensors"].append(i)
            notes.append(f"sensor {log.names[i]!r} is never down in the log: written as never failing (p_fail = 0, "
                         "p_recover = 1); its own rates cannot be fitted")
        elif n < MIN_PER_SENSOR:
            raise ValueError(f"{src}: too few events for sensor {log.names[i]!r}: {n} outage(s); rates per sensor "
                             f"need at least {MIN_PER_SENSOR} (fit shared rates, without --per-sensor)")
    for g, n in enumerate(blackouts):
        if n == 0:
            fixed["groups"].append(g)
            notes.append(f"group {problem.group_names[g]!r} is never down as a whole in the log: written as never "
                         "failing (p_group_fail = 0, p_group_recover = 1)")
        elif n < MIN_PER_SENSOR:
            raise ValueError(f"{src}: too few events for group {problem.group_names[g]!r}: {n} blackout(s); rates "
                             f"per group need at least {MIN_PER_SENSOR} (fit shared rates, without --per-sensor)")
    return fixed, notes


def _pin(est: Estimate, fixed: dict[str, list[int]]) -> Estimate:
    """Sensors and groups never down: exactly never failing (the fit pushes them to its bounds)."""
    out = est.copy()
    for i in fixed.get("sensors", []):
        out.p_fail[i], out.p_recover[i] = 0.0, 1.0
    for g in fixed.get("groups", []):
        out.p_group_fail[g], out.p_group_recover[g] = 0.0, 1.0
    return out


def fit_log(problem: Problem, per_sensor: bool = False, n_boot: int = 200, level: float = 0.95,
            seed: int = 0, estimate: Estimate | None = None,
            progress: Callable[[int, int], None] | None = None) -> Fit:
    """The whole fit: checks, the estimate (``estimate`` when already fitted), ``n_boot`` bootstrap refits
    over episodes, the one-layer fit. ``progress(done, n_boot)`` is called after each resample."""
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    if n_boot < 2:
        raise ValueError(f"n_boot must be >= 2 (bootstrap resamples), got {n_boot}")
    fixed, notes = check_events(problem, per_sensor)
    est = fit_two_layer(problem, per_sensor) if estimate is None else estimate
    rng = np.random.default_rng(seed)
    boots = []
    for b in range(n_boot):
        w = rng.multinomial(problem.n_episodes, np.full(problem.n_episodes, 1.0 / problem.n_episodes))
        boots.append(_pin(fit_two_layer(problem, per_sensor, w, start=est, tol=1e-8), fixed))
        if progress is not None:
            progress(b + 1, n_boot)
    est = _pin(est, fixed)
    q = (1 - level) / 2
    lows, highs = ({name: np.quantile(np.stack([getattr(b, name) for b in boots]), p, axis=0) for name in PARAMS}
                   for p in (q, 1 - q))
    one, ll1 = fit_one_layer(problem, per_sensor)
    if est.loglik < ll1 - 1e-6:
        notes.append("the two-layer likelihood is below the one-layer one: EM stopped early")
    return Fit(problem, per_sensor, est, Estimate(**lows), Estimate(**highs), one, ll1, n_boot, level, fixed, notes)


__all__ = ["MAX_BLACKOUT", "MIN_BLACKOUTS", "MIN_OUTAGES", "MIN_PER_SENSOR", "PARAMS", "Estimate", "Fit", "Problem",
           "check_blackouts", "check_events", "check_information", "fit_log", "fit_one_layer", "fit_two_layer",
           "initial", "model_name", "prepare"]
