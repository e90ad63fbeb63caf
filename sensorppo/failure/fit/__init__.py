"""Fitting the two-layer failure process to sensor logs (``sensorppo failure --fit``).

The subpackage's rooms, bottom to top: :mod:`.data` (reading LOG.csv, the statistics the likelihood
needs), :mod:`.em` (exact E-step of one group, M-step), :mod:`.driver` (the problem, EM, bootstrap,
checks), :mod:`.select` (the candidate models compared by BIC), :mod:`.report` (condition file, estimates,
goodness of fit), :mod:`.plot` (the figure) and :mod:`.cli` (the command). The driver's names are
importable from here, as they were from the single module this package replaced.
"""

from sensorppo.failure.fit.driver import (
    MIN_BLACKOUTS,
    MIN_OUTAGES,
    MIN_PER_SENSOR,
    PARAMS,
    Estimate,
    Fit,
    Problem,
    check_events,
    fit_log,
    fit_one_layer,
    fit_two_layer,
    initial,
    prepare,
)

__all__ = ["MIN_BLACKOUTS", "MIN_OUTAGES", "MIN_PER_SENSOR", "PARAMS", "Estimate", "Fit", "Problem",
           "check_events", "fit_log", "fit_one_layer", "fit_two_layer", "initial", "prepare"]
