"""sensorppo: PPO with sequence-model encoders, robust to sensor failures.

The standalone failure wrapper and the trained-policy loader are importable from the package root::

    from sensorppo import SensorFailure
    policy = sensorppo.load("runs/hopper-gru")   # one seed of a run, acting on raw observations

Every name here is imported on first use, so ``import sensorppo`` (and ``sensorppo --help``, which
imports the package) loads neither torch nor scipy.
"""

from __future__ import annotations

from typing import Any

from sensorppo import _moved

_moved.install()  # modules that moved stay importable under their former names (sensorppo/_moved.py)

__all__ = ["FailureParams", "SensorFailure", "get_preset", "load", "resolve_failure"]
__version__ = "0.1.0"

_FROM_FAILURE = ("FailureParams", "SensorFailure", "get_preset", "resolve_failure")


def __getattr__(name: str) -> Any:
    # ``load`` pulls in torch and the agent, the failure model numpy and scipy: each on first use.
    if name == "load":
        from sensorppo.policy import load

        return load
    if name in _FROM_FAILURE:
        from sensorppo import failure

        return getattr(failure, name)
    raise AttributeError(f"module 'sensorppo' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
