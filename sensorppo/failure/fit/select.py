"""Which model a log supports: shared or per-sensor rates, with or without the group layer, by BIC.

Every candidate is fitted by maximum likelihood (no bootstrap: that is done once, for the model that is
written) and compared by ``BIC = k ln n - 2 ln L`` with ``n`` the log's rows (time steps) and ``k`` the
free parameters (a sensor or group pinned as never failing has none). BIC rather than AIC because the
question is which model is true, not which predicts best, and BIC's penalty grows with the log, so extra
per-sensor rates must earn their place. The recommendation's strength follows Kass and Raftery's scale for
BIC differences (2, 6, 10).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from sensorppo.failure.fit.data import SensorLog
from sensorppo.failure.fit.driver import Estimate, Problem, check_events, fit_one_layer, fit_two_layer, model_name

STRENGTH = ((10.0, "very strong"), (6.0, "strong"), (2.0, "positive"), (0.0, "weak"))
"""Evidence for the lower-BIC model by the BIC difference (Kass and Raftery, 1995)."""


@dataclass(frozen=True)
class Candidate:
    """One model fitted to the log: its likelihood and parameters, or why it could not be fitted."""

    name: str
    two_layer: bool
    per_sensor: bool
    loglik: float = float("nan")
    n_params: int = 0
    n_steps: int = 1
    refused: str | None = None
    estimate: Estimate | None = None

    @property
    def bic(self) -> float:
        return float(self.n_params * np.log(self.n_steps) - 2 * self.loglik) if self.refused is None else np.inf

    def row(self) -> dict[str, object]:
        """The candidate as the JSON output lists it."""
        out: dict[str, object] = {"model": self.name, "two_layer": self.two_layer, "per_sensor": self.per_sensor}
        if self.refused is not None:
            return {**out, "refused": self.refused}
        return {**out, "loglik": self.loglik, "params": self.n_params, "bic": self.bic}


def _fit(problem: Problem, per_sensor: bool) -> Candidate:
    two = bool(problem.groups)
    name = model_name(two, per_sensor)
    try:
        fixed, _ = check_events(problem, per_sensor)
    except ValueError as e:
        return Candidate(name, two, per_sensor, n_steps=problem.n_steps, refused=str(e).split(": ", 1)[-1])
    d, n_groups = len(problem.log.names), len(problem.groups)
    pinned = 2 * len(fixed.get("sensors", [])) + 2 * len(fixed.get("groups", []))
    k = (2 * d + 2 * n_groups - pinned) if per_sensor else (4 if two else 2)
    if two:
        est = fit_two_layer(problem, per_sensor)
        return Candidate(name, two, per_sensor, est.loglik, k, problem.n_steps, estimate=est)
    _, ll = fit_one_layer(problem, per_sensor)
    return Candidate(name, two, per_sensor, ll, k, problem.n_steps)


def candidates(log: SensorLog, grouped: Problem | None, one_layer: Problem,
               progress: Callable[[str], None] | None = None) -> list[Candidate]:
    """Fit every candidate: two-layer (when groups are given) and one-layer, shared and per-sensor rates."""
    problems = ([grouped] if grouped is not None and grouped.groups else []) + [one_layer]
    out = []
    for problem in problems:
        for per_sensor in (False, True):
            if progress is not None:
                progress(model_name(bool(problem.groups), per_sensor))
            out.append(_fit(problem, per_sensor))
    return out


def recommend(models: list[Candidate]) -> tuple[Candidate, str]:
    """The lowest-BIC candidate and a sentence saying why (its margin over the next and how strong it is)."""
    fitted = sorted((m for m in models if m.refused is None), key=lambda m: m.bic)
    if not fitted:
        raise ValueError("no model could be fitted to the log: " + "; ".join(f"{m.name}: {m.refused}" for m in models))
    best = fitted[0]
    if len(fitted) == 1:
        return best, f"{best.name}: the only model the log supports (the others: too few events)"
    gap = fitted[1].bic - best.bic
    strength = next(word for bound, word in STRENGTH if gap >= bound)
    why = (f"{best.name}: BIC {gap:.1f} below the next ({fitted[1].name}), {strength} evidence "
           "(BIC differences: 2 positive, 6 strong, 10 very strong)")
    simpler = [m for m in fitted[1:] if m.n_params < best.n_params and m.bic - best.bic < 2.0]
    if simpler:
        why += f"; {simpler[0].name} has fewer parameters and is within 2 of it"
    return best, why


__all__ = ["STRENGTH", "Candidate", "candidates", "recommend"]
