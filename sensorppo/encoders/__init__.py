"""Sequence-model encoders behind one interface (see :mod:`sensorppo.encoders.base`).

Each encoder lives in its own module and registers itself by name on import.
"""

import importlib
import pkgutil

from sensorppo.encoders.base import (
    Encoder,
    EncoderConfig,
    State,
    build_encoder,
    known_encoders,
    register_encoder,
)

# Every public module of this package is an encoder that registers itself on import (shared code lives in
# modules whose names start with "_", and in base): adding an encoder is adding its file.
ENCODER_MODULES = tuple(sorted(m.name for m in pkgutil.iter_modules(__path__)
                               if not m.name.startswith("_") and m.name != "base"))
for _name in ENCODER_MODULES:
    importlib.import_module(f"sensorppo.encoders.{_name}")

__all__ = ["ENCODER_MODULES", "Encoder", "EncoderConfig", "State", "build_encoder", "known_encoders",
           "register_encoder"]
