"""Former home of :mod:`sensorppo.failure.fit.report`: its public names, re-exported for code that
imports them from here."""

from sensorppo.failure.fit.report import (
    co_failure,
    co_failure_model,
    condition_text,
    estimates,
    fitted_params,
    goodness,
    log_outages,
    model_lines,
    simulate_like,
    summary_json,
    summary_text,
)

__all__ = ["co_failure", "co_failure_model", "condition_text", "estimates", "fitted_params", "goodness",
           "log_outages", "model_lines", "simulate_like", "summary_json", "summary_text"]
