"""Output of ``sensorppo failure``: the closed forms as JSON, one line per key and one line per feature for a
model with per-feature values (a condition file), so the table stays readable and the output stays JSON."""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

from sensorppo.failure.model import FailureParams


def _short(value: Any) -> Any:
    """Floats to 6 significant digits (a table to read; the model's own numbers are exact)."""
    return float(f"{value:.6g}") if isinstance(value, float) else value


def describe_json(info: dict[str, Any]) -> str:
    """``info`` as JSON with one top-level key per line and each row of ``per_feature`` on a line of its own."""
    lines = []
    for key, value in info.items():
        if key == "per_feature":
            rows = ",\n".join("    " + json.dumps({k: _short(v) for k, v in r.items()}, default=str) for r in value)
            lines.append(f'  "per_feature": [\n{rows}\n  ]')
        else:
            lines.append(f"  {json.dumps(key)}: {json.dumps(value, default=str)}")
    return "{\n" + ",\n".join(lines) + "\n}"


def check_file_against_env(params: FailureParams, env: str | None, env_size: Callable[[], int]) -> int:
    """The number of sensors a condition file describes; with ``env`` (``--env``) it must be the env's
    observation size ``env_size()``, else one error naming both."""
    assert params.dim is not None  # a file lists its sensors
    if env is not None and (size := env_size()) != params.dim:
        raise ValueError(f"failure condition {params.label} describes {params.dim} sensors, but {env}'s "
                         f"observation has {size} features; give a file with one sensor per feature")
    return params.dim


__all__ = ["check_file_against_env", "describe_json"]
