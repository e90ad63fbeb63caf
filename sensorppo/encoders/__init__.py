"""Sequence-model encoders behind one interface (see :mod:`sensorppo.encoders.base`).

Each encoder lives in its own module and registers itself by name, with its own config class, on import;
:data:`EncoderConfig` composes those configs into the one flat ``arch`` of a run.
"""

import importlib
import pkgutil

from sensorppo.encoders.base import (
    AttentionConfig,
    CommonConfig,
    Encoder,
    State,
    StateSpaceConfig,
    WindowConfig,
    build_encoder,
    compose_encoder_config,
    encoder_config,
    encoder_config_class,
    known_encoders,
    register_encoder,
)

# Every public module of this package is an encoder that registers itself on import (shared code lives in
# modules whose names start with "_", and in base): adding an encoder is adding its file.
ENCODER_MODULES = tuple(sorted(m.name for m in pkgutil.iter_modules(__path__)
                               if not m.name.startswith("_") and m.name != "base"))
for _name in ENCODER_MODULES:
    importlib.import_module(f"sensorppo.encoders.{_name}")

# The ``arch`` config of a run: every registered encoder's knobs in one flat dataclass (flags, config.json).
EncoderConfig = compose_encoder_config()

__all__ = ["ENCODER_MODULES", "AttentionConfig", "CommonConfig", "Encoder", "EncoderConfig", "State",
           "StateSpaceConfig", "WindowConfig", "build_encoder", "encoder_config", "encoder_config_class",
           "known_encoders", "register_encoder"]
