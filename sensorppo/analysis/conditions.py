"""Evaluation conditions: what ``sensorppo evaluate`` plays a trained policy under.

Three kinds, each ending as one :class:`EvalCondition` (a label for eval.csv, the failure settings, the
resolved chains):

- a named condition, ``PRESET[+FAULT][+hidden][+unannounced]``: the failure grammar of
  :func:`sensorppo.failure.settings.parse_condition`, plus the evaluation-only ``+unannounced`` (the mask
  bits are fed as all ones: the policy is told every sensor is healthy, an undetected failure);
- the availability sweep: the training condition's chains rescaled to each stationary availability
  pi_x (:mod:`sensorppo.failure.severity`, as the bound's sweep does), labelled ``CONDITION@LEVEL``;
- the fault-mode matrix: the training preset with each fault mode, the mask shown or unannounced (hidden
  for a policy trained without the mask bits).

A run trained under ``none`` never saw a failure and its chains cannot be rescaled: the sweep and the
matrix use the ``paper`` chains for it, as the bound does. docs/evaluation.md has the definitions. This
module imports neither torch nor matplotlib, so the report can use it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

from sensorppo.failure.faults import FAULT_KINDS
from sensorppo.failure.model import FailureParams
from sensorppo.failure.settings import UNANNOUNCED_MODIFIER, FailureSettings, parse_condition
from sensorppo.failure.severity import severity_for_pi_x

FULL = "none"
FALLBACK_PRESET = "paper"
"""The chains a run trained under ``none`` is swept and faulted with (nothing of its own to rescale)."""
SWEEP_SEPARATOR = "@"
MASK_SHOWN, UNANNOUNCED, HIDDEN = "mask shown", "unannounced", "hidden"
VISIBILITIES = (MASK_SHOWN, UNANNOUNCED, HIDDEN)
"""How a matrix column presents the mask to the policy, in display order."""


@dataclass(frozen=True)
class EvalCondition:
    """One evaluation condition, ready for a pipeline.

    ``availability`` is the sweep's target pi_x (NaN for a named condition); ``unannounced`` feeds the
    mask bits as all ones (the features still fail as ``settings`` says).
    """

    label: str
    settings: FailureSettings
    params: FailureParams
    availability: float = math.nan
    unannounced: bool = False


# ------------------------------------------------------------------------------------- named conditions


def split_unannounced(name: str) -> tuple[str, bool]:
    """``("paper+hold", True)`` for ``"paper+hold+unannounced"``; the rest is checked by parse_condition."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"an evaluation condition must be a non-empty string such as 'paper' or "
                         f"'paper+unannounced', got {name!r}")
    parts = name.split("+")
    count = parts.count(UNANNOUNCED_MODIFIER)
    if count > 1:
        raise ValueError(f"evaluation condition {name!r} repeats a modifier")
    if parts[0] == UNANNOUNCED_MODIFIER:
        raise ValueError(f"evaluation condition {name!r} needs a preset first, e.g. paper+{UNANNOUNCED_MODIFIER}")
    rest = "+".join(p for p in parts if p != UNANNOUNCED_MODIFIER)
    parse_condition(rest)  # unknown presets and modifiers are rejected with the known ones
    return rest, count == 1


def named_condition(trained: FailureSettings, name: str) -> EvalCondition:
    """A run trained with ``trained`` evaluated under the condition ``name`` (see the module docstring).

    ``+unannounced`` needs the mask bits in the policy's input: a policy trained with the mask hidden is
    refused (every failure is unannounced to it already).
    """
    base, unannounced = split_unannounced(name)
    settings = trained.under(base)  # the trained layout carries over; +hidden on a mask-seeing policy is refused
    if unannounced and not settings.mask_visible:
        raise ValueError(f"condition {name!r} feeds the mask bits as all ones, but this policy was trained with the "
                         f"mask hidden (its input has no mask bits, so every failure is unannounced to it); give "
                         f"{base!r} instead")
    return EvalCondition(name, settings, settings.resolve(), unannounced=unannounced)


# ------------------------------------------------------------------------------------- availability sweep


def sweep_base(trained: FailureSettings) -> FailureSettings:
    """The settings the sweep and the matrix start from: the training ones, with ``paper`` chains for a run
    trained under ``none`` (its overrides, fault mode and visibility kept, as the bound does)."""
    if trained.preset == FULL:
        return dataclasses.replace(trained, preset=FALLBACK_PRESET)
    return trained


def check_levels(levels: Sequence[Any]) -> list[float]:
    """The availability levels as floats: each finite and in (0, 1], no two alike."""
    out: list[float] = []
    for v in levels:
        try:
            level = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"availability level {v!r} is not a number; give stationary availabilities pi_x "
                             "in (0, 1], e.g. 1.0 0.9 0.8") from None
        if not (math.isfinite(level) and 0.0 < level <= 1.0):
            raise ValueError(f"availability level {v!r} is not in (0, 1]; a level is the stationary "
                             "availability pi_x of the rescaled chains, e.g. 1.0 0.9 0.8 0.7 0.6 0.5")
        if level in out:
            raise ValueError(f"availability level {level!r} is given twice")
        out.append(level)
    return out


def sweep_label(condition: str, level: float) -> str:
    """``paper@0.8``: the swept condition and the level (shortest float repr, so 1.0 stays ``1.0``)."""
    return f"{condition}{SWEEP_SEPARATOR}{float(level)!r}"


def sweep_conditions(trained: FailureSettings, levels: Sequence[float]) -> list[EvalCondition]:
    """The training chains rescaled to each availability (``p_fail`` and ``p_group_fail`` scaled together,
    :func:`sensorppo.failure.severity.severity_for_pi_x`). Unreachable levels are an error before any work."""
    base = sweep_base(trained)
    params = base.resolve()
    out = []
    for level in check_levels(levels):
        try:
            scaled = severity_for_pi_x(params, level)
        except ValueError as err:
            raise ValueError(f"availability {level!r} for the chains of {base.condition!r}: {err}") from None
        out.append(EvalCondition(sweep_label(base.condition, level), base, scaled, availability=level))
    return out


def sweep_of(label: str) -> str | None:
    """The swept condition of a sweep label (``paper`` for ``paper@0.8``), None for any other label."""
    head, sep, _ = str(label).rpartition(SWEEP_SEPARATOR)
    return head if sep else None


# ------------------------------------------------------------------------------------------ fault matrix


def matrix_conditions(trained: FailureSettings) -> list[str]:
    """The fault-mode matrix of a run: its preset (paper for none) with each fault mode, then the same with
    ``+unannounced``; for a run trained with the mask hidden, each fault mode with ``+hidden``."""
    preset = sweep_base(trained).preset
    faults = [preset if f == "zero" else f"{preset}+{f}" for f in FAULT_KINDS]
    if trained.mask_visible:
        return faults + [f"{c}+{UNANNOUNCED_MODIFIER}" for c in faults]
    return [f"{c}+hidden" for c in faults]


class MatrixCell(NamedTuple):
    """Where a named evaluation condition sits in a fault-mode matrix."""

    preset: str
    fault: str
    visibility: str


def matrix_cell(label: str, train_failure: str | None = None) -> MatrixCell | None:
    """``MatrixCell("paper", "hold", "unannounced")`` for ``paper+hold+unannounced``; None for a sweep label
    or a name that does not parse. A label without a visibility modifier presents the mask as in training:
    hidden when ``train_failure`` says ``+hidden``, shown otherwise."""
    if sweep_of(label) is not None:
        return None
    try:
        base, unannounced = split_unannounced(label)
        cond = parse_condition(base)
    except ValueError:
        return None
    hidden = cond.mask_visible is False or (train_failure is not None and _trained_hidden(train_failure))
    visibility = UNANNOUNCED if unannounced else (HIDDEN if hidden else MASK_SHOWN)
    return MatrixCell(cond.preset, cond.fault or "zero", visibility)


def _trained_hidden(train_failure: str) -> bool:
    try:
        return parse_condition(str(train_failure)).mask_visible is False
    except ValueError:
        return False


def matrix_preset(train_failure: str) -> str | None:
    """The preset a run's matrix is taken under: its training preset, paper for none; None if unparseable."""
    try:
        preset = parse_condition(str(train_failure)).preset
    except ValueError:
        return None
    return FALLBACK_PRESET if preset == FULL else preset


__all__ = ["FALLBACK_PRESET", "HIDDEN", "MASK_SHOWN", "UNANNOUNCED", "VISIBILITIES", "EvalCondition", "MatrixCell",
           "check_levels", "matrix_cell", "matrix_conditions", "matrix_preset", "named_condition",
           "split_unannounced", "sweep_base", "sweep_conditions", "sweep_label", "sweep_of"]
