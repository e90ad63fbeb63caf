"""Former home of :mod:`sensorppo.failure.fit.cli`: its public names, re-exported for code that
imports them from here."""

from sensorppo.failure.fit.cli import (
    MAX_BOOTSTRAP,
    MAX_SEED,
    FitArgs,
    Progress,
    check_args,
    main_fit,
    run_fit,
)

__all__ = ["MAX_BOOTSTRAP", "MAX_SEED", "FitArgs", "Progress", "check_args", "main_fit", "run_fit"]
