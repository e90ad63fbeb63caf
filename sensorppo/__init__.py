"""sensorppo: PPO with sequence-model encoders, robust to sensor failures.

The standalone failure wrapper is importable from the package root::

    from sensorppo import SensorFailure
"""

from sensorppo.failure import FailureParams, SensorFailure, get_preset, resolve_failure

__all__ = ["FailureParams", "SensorFailure", "get_preset", "resolve_failure"]
__version__ = "0.1.0"
