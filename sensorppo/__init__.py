"""sensorppo: PPO with sequence-model encoders, robust to sensor failures.

The standalone failure wrapper and the trained-policy loader are importable from the package root::

    from sensorppo import SensorFailure
    policy = sensorppo.load("runs/hopper-gru")   # one seed of a run, acting on raw observations
"""

from sensorppo.failure import FailureParams, SensorFailure, get_preset, resolve_failure

__all__ = ["FailureParams", "SensorFailure", "get_preset", "load", "resolve_failure"]
__version__ = "0.1.0"


def __getattr__(name: str):
    # ``load`` pulls in torch and the agent: imported on first use, so ``import sensorppo`` stays light.
    if name == "load":
        from sensorppo.policy import load

        return load
    raise AttributeError(f"module 'sensorppo' has no attribute {name!r}")
