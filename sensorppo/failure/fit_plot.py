"""Former home of :mod:`sensorppo.failure.fit.plot`: its public names, re-exported for code that
imports them from here."""

from sensorppo.failure.fit.plot import (
    plot_fit,
)

__all__ = ["plot_fit"]
