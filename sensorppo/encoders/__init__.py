"""Sequence-model encoders behind one interface (see :mod:`sensorppo.encoders.base`).

Each encoder lives in its own module and registers itself by name on import.
"""

import importlib

from sensorppo.encoders.base import (
    Encoder,
    EncoderConfig,
    State,
    build_encoder,
    known_encoders,
    register_encoder,
)

# Importing each module registers its encoder.
for _name in ("mlp", "gru", "lstm", "lru", "transformer", "gtrxl", "units", "mamba", "linoss"):
    importlib.import_module(f"sensorppo.encoders.{_name}")

__all__ = ["Encoder", "EncoderConfig", "State", "build_encoder", "known_encoders", "register_encoder"]
