"""Two-layer Markov sensor-failure model, its simulation, fault modes, sensor timing and a gymnasium wrapper."""

from sensorppo.failure.condition_file import ConditionFile, read_condition_file
from sensorppo.failure.faults import FaultModel, FaultSpec
from sensorppo.failure.model import FailureParams
from sensorppo.failure.presets import BASELINES, PRESETS, get_preset, preset_names
from sensorppo.failure.process import MaskProcess, failure_rng
from sensorppo.failure.settings import OVERRIDE_NAMES, FailureSettings, apply_mask, parse_condition, resolve_failure
from sensorppo.failure.timing import SensorTiming
from sensorppo.failure.wrapper import SensorFailure

__all__ = [
    "BASELINES",
    "ConditionFile",
    "OVERRIDE_NAMES",
    "PRESETS",
    "FailureSettings",
    "apply_mask",
    "FailureParams",
    "FaultModel",
    "FaultSpec",
    "MaskProcess",
    "SensorFailure",
    "SensorTiming",
    "failure_rng",
    "get_preset",
    "parse_condition",
    "preset_names",
    "read_condition_file",
    "resolve_failure",
]
