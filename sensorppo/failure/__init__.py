"""Two-layer Markov sensor-failure model, its simulation and a gymnasium wrapper."""

from sensorppo.failure.model import FailureParams
from sensorppo.failure.presets import PRESETS, get_preset, resolve_failure
from sensorppo.failure.process import MaskProcess, failure_rng
from sensorppo.failure.settings import OVERRIDE_NAMES, FailureSettings, apply_mask
from sensorppo.failure.wrapper import SensorFailure

__all__ = [
    "OVERRIDE_NAMES",
    "PRESETS",
    "FailureSettings",
    "apply_mask",
    "FailureParams",
    "MaskProcess",
    "SensorFailure",
    "failure_rng",
    "get_preset",
    "resolve_failure",
]
