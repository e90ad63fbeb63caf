"""A small runtime check of JSON/TOML values against dataclass annotations (config files, grid specs)."""

from __future__ import annotations

import types
import typing
from typing import Any


def type_ok(value: Any, hint: Any) -> bool:
    """Whether ``value`` (from JSON or TOML) fits the annotation ``hint``; unknown hints pass."""
    origin = typing.get_origin(hint)
    if origin is typing.Annotated:
        return type_ok(value, typing.get_args(hint)[0])
    if origin is typing.Literal:
        return value in typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return any(type_ok(value, arg) for arg in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if isinstance(hint, type):
        return isinstance(value, hint)
    return True


def describe(hint: Any) -> str:
    """``int``, ``float | None``, ``'paper' | 'cleanrl'``: the annotation in file terms."""
    origin = typing.get_origin(hint)
    if origin is typing.Annotated:
        return describe(typing.get_args(hint)[0])
    if origin is typing.Literal:
        return " | ".join(repr(a) for a in typing.get_args(hint))
    if origin in (typing.Union, types.UnionType):
        return " | ".join(describe(a) for a in typing.get_args(hint))
    if hint is type(None):
        return "None (omit the key)"
    return getattr(hint, "__name__", str(hint))
