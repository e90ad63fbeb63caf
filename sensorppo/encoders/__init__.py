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

# Modules that may not exist yet are skipped so that a partial tree still imports.
for _name in ("mlp", "gru", "lstm", "lru", "transformer", "gtrxl", "units", "mamba", "linoss"):
    try:
        importlib.import_module(f"sensorppo.encoders.{_name}")
    except ModuleNotFoundError as _err:
        if _err.name != f"sensorppo.encoders.{_name}":
            raise

__all__ = ["Encoder", "EncoderConfig", "State", "build_encoder", "known_encoders", "register_encoder"]
