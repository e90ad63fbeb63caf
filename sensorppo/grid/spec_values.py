"""Checks of one value of a grid spec: each names the spec, the key and what is allowed (:class:`SpecError`)."""

from __future__ import annotations

from typing import Any

from sensorppo.grid.gpus import GpuError, check_gpu_count

ORDERS = ("env", "failure")
"""Job order: ``env`` (env, encoder, failure, seeds: the default) or ``failure`` (failure outermost, then env,
encoder, seeds: every cell of the first failure condition runs before the next's)."""


class SpecError(ValueError):
    """A grid spec or override is invalid; the message says what and what is allowed."""


def _str_list(value: Any, key: str, source: str) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise SpecError(f"{source}: {key} must be a list of strings, got {value!r}")
    if not value:
        raise SpecError(f"{source}: axis {key} is empty; give at least one value")
    if len(set(value)) != len(value):
        raise SpecError(f"{source}: {key} lists a value twice: {value}")
    return tuple(value)


def _levels(value: Any, key: str, source: str) -> tuple[float, ...]:
    """Availability levels in (0, 1]."""
    if not isinstance(value, list) or not all(isinstance(v, int | float) and not isinstance(v, bool)
                                              and 0 < v <= 1 for v in value):
        raise SpecError(f"{source}: {key} must be a list of availabilities in (0, 1], got {value!r}")
    return tuple(float(v) for v in value)


def _steps(value: Any, key: str, source: str, kept: Any) -> tuple[int, ...]:
    """Snapshot steps to evaluate: each one the spec's ``[train] keep_models_at`` keeps."""
    if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0
                                              for v in value):
        raise SpecError(f"{source}: {key} must be a list of step counts, got {value!r}")
    missing = [v for v in value if not isinstance(kept, list | tuple) or v not in kept]
    if missing:
        raise SpecError(f"{source}: {key} {missing} not kept: add them to [train] keep_models_at "
                        f"(now {kept!r})")
    return tuple(value)


def _order(value: Any, source: str) -> str:
    if value not in ORDERS:
        raise SpecError(f"{source}: order must be one of {', '.join(ORDERS)}, got {value!r}")
    return value


def _int(value: Any, key: str, source: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise SpecError(f"{source}: {key} must be an integer >= {minimum}, got {value!r}")
    return value


def _per_encoder_ints(value: Any, key: str, source: str) -> dict[str, int]:
    if not isinstance(value, dict):
        raise SpecError(f"{source}: {key} must be a table of encoder = integer (e.g. {{ transformer = 1 }}), "
                        f"got {value!r}")
    return {str(name): _int(n, f"{key}.{name}", source, 1) for name, n in value.items()}


def _gpus(value: Any, key: str, source: str) -> float:
    try:
        return check_gpu_count(value, key)
    except GpuError as err:
        raise SpecError(f"{source}: {err}") from None
