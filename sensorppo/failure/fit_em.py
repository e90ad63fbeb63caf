"""Former home of :mod:`sensorppo.failure.fit.em`: its public names, re-exported for code that
imports them from here."""

from sensorppo.failure.fit.em import (
    EPS,
    Chains,
    EStep,
    bridge_counts,
    free_counts,
    group_estep,
    horizon,
    m_step,
    power,
    start_counts,
    stationary_counts,
)

__all__ = ["EPS", "Chains", "EStep", "bridge_counts", "free_counts", "group_estep", "horizon", "m_step", "power",
           "start_counts", "stationary_counts"]
