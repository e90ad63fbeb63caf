"""Two-layer Markov sensor-failure model, its simulation and a gymnasium wrapper."""

from sensorppo.failure.model import FailureParams
from sensorppo.failure.presets import PRESETS, get_preset, resolve_failure
from sensorppo.failure.process import MaskProcess, failure_rng
from sensorppo.failure.wrapper import SensorFailure

__all__ = [
    "PRESETS",
    "FailureParams",
    "MaskProcess",
    "SensorFailure",
    "failure_rng",
    "get_preset",
    "resolve_failure",
]
