"""Failure settings in one place: a failure condition, its per-field overrides, the start mode, the fault
mode and the mask's visibility, resolved once.

Every part that needs a failure process (training, evaluation, the bound, the ``failure`` command, the
standalone wrapper) describes it with a :class:`FailureSettings` and calls :meth:`FailureSettings.resolve`.
The override names are the dataclass's chain fields; :data:`OVERRIDE_NAMES` is derived from them, so a new
setting is one new field here (plus its flat twin in ``TrainConfig``, which a test keeps in step).

A *failure condition* is ``PRESET[+MODIFIER...]`` (:func:`parse_condition`): a preset name, then at most one
fault modifier (``hold``, ``noise``, ``drift``, ``sample``) and the visibility modifier ``hidden`` (the 0/1
mask is not appended), e.g. ``paper``, ``paper+hold``, ``paper+drift+hidden``. Conditions are accepted wherever a preset
name is: ``TrainConfig.failure``, ``sensorppo evaluate --failure``, grid specs, the wrapper's ``preset``.
The preset may be a condition file, a path ending in ``.toml`` (:mod:`sensorppo.failure.condition_file`):
its content is read once into :attr:`FailureSettings.file` and travels with the settings from then on.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal, NamedTuple

import numpy as np
import tyro

from sensorppo.failure.condition_file import ConditionFile, is_condition_file, read_condition_file
from sensorppo.failure.faults import DRIFT_KINDS, FAULT_KINDS, FaultSpec
from sensorppo.failure.layouts import STATIC_PRESETS, static_hidden
from sensorppo.failure.model import FailureParams, GroupsSpec
from sensorppo.failure.presets import check_preset_name, get_preset
from sensorppo.failure.process import START_MODES

FAULT_MODIFIERS = tuple(k for k in FAULT_KINDS if k != "zero")
"""Condition modifiers that set the fault mode."""
HIDDEN_MODIFIER = "hidden"
"""Condition modifier that hides the 0/1 mask from the policy."""
UNANNOUNCED_MODIFIER = "unannounced"
"""Evaluation-only modifier: the mask bits are appended but all ones, so the policy is told that every
sensor is healthy (undetected failures). :mod:`sensorppo.analysis.conditions` parses it; every other
reader of conditions refuses it (a policy cannot be trained on a mask that never changes)."""


class Condition(NamedTuple):
    """A parsed failure condition: the preset and what its modifiers say (None: nothing)."""

    preset: str
    fault: str | None
    mask_visible: bool | None


def parse_condition(name: str) -> Condition:
    """Parse ``PRESET[+MODIFIER...]``; unknown presets and modifiers are rejected with the known ones."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"a failure condition must be a non-empty string such as 'paper' or 'paper+hold', "
                         f"got {name!r}")
    preset, *modifiers = name.split("+")
    if not is_condition_file(preset):  # a file is read where the settings are built, not here
        check_preset_name(preset)
    known = (*FAULT_MODIFIERS, HIDDEN_MODIFIER)
    for mod in modifiers:
        if mod == UNANNOUNCED_MODIFIER:
            raise ValueError(f"failure condition {name!r}: +{UNANNOUNCED_MODIFIER} is an evaluation-side modifier "
                             "(the mask bits are fed as all ones); only `sensorppo evaluate --failure` accepts it, "
                             f"not training, grid specs or the wrapper; modifiers here: {', '.join(known)}")
        if mod not in known:
            raise ValueError(f"unknown modifier {mod!r} in failure condition {name!r}; modifiers: "
                             f"{', '.join(known)} (e.g. paper+hold, paper+hidden)")
    if len(set(modifiers)) != len(modifiers):
        raise ValueError(f"failure condition {name!r} repeats a modifier")
    faults = [m for m in modifiers if m in FAULT_MODIFIERS]
    if len(faults) > 1:
        raise ValueError(f"failure condition {name!r} names {len(faults)} faults ({', '.join(faults)}); "
                         "give at most one")
    return Condition(preset, faults[0] if faults else None, False if HIDDEN_MODIFIER in modifiers else None)


def resolve_mask_visible(*, default: bool, **given: bool | None) -> bool:
    """Whether the mask is appended: every visibility that is given (not None) must agree; none: ``default``.

    The names are those of the settings that say it: ``append_mask`` (the architecture-side name),
    ``mask_visible`` (the failure-side name) and the condition's ``+hidden`` (False).
    """
    said = {name: bool(v) for name, v in given.items() if v is not None}
    if len(set(said.values())) > 1:
        both = ", ".join("the condition's +hidden" if name == "condition" else f"{name}={v}"
                         for name, v in said.items())
        raise ValueError(f"the mask's visibility is given both ways ({both}); they must agree: mask_visible is "
                         "the failure-side name of append_mask, and a condition's +hidden means False")
    return next(iter(said.values())) if said else default


@dataclass(frozen=True)
class FailureSettings:
    """A failure condition with optional overrides of its fields (``None``: keep the preset's value).

    A condition in ``preset`` is normalised on construction: ``FailureSettings(preset="paper+hold")`` equals
    ``FailureSettings(preset="paper", fault="hold")``. A modifier and a field that disagree (``+hold`` with
    ``fault="noise"``) are an error; ``fault="zero"`` and ``mask_visible=True`` (the defaults) give way to
    the modifiers.
    """

    preset: str = "paper"
    """Failure condition: a preset (none, paper, fast-individual, fast-group, mixed, slow-recovery,
    iid-dropout, flicker, velocity-only, position-only), optionally with +hold, +noise, +drift, +sample,
    +hidden."""
    p_fail: float | None = None
    """Override the preset's per-sensor failure probability."""
    p_recover: float | None = None
    """Override the preset's per-sensor recovery probability."""
    p_group_fail: float | None = None
    """Override the preset's group failure probability."""
    p_group_recover: float | None = None
    """Override the preset's group recovery probability."""
    groups: int | str | None = None
    """Override the sensor groups: a number (contiguous split of the observation) or explicit index lists,
    groups separated by ';' (e.g. "0,1,2;3,4,5")."""
    start: Literal["stationary", "all_up"] = "stationary"
    """Failure-chain state at each episode start: a stationary draw, or every sensor up."""
    env: str | None = field(default=None, compare=False)
    """Env id, for the presets defined by an env's observation layout (velocity-only, position-only).
    Context, not part of the setting: it takes no part in comparisons."""
    fault: Literal["zero", "hold", "noise", "drift", "sample"] = "zero"
    """What a faulty sensor reports: zero (0), hold (its last healthy reading), noise (reading plus
    Gaussian noise of scale fault_scale), drift (reading plus a bias growing while faulty), sample (a draw
    from the feature's distribution under healthy operation)."""
    fault_scale: float = 0.1
    """noise: standard deviation; drift: step of the random walk or slope of the ramp (normalized units)."""
    drift_kind: Literal["walk", "ramp"] = "walk"
    """drift: a random walk (step fault_scale) or a linear ramp (fault_scale per step)."""
    drift_reset: bool = True
    """drift: clear the bias when the sensor recovers (False: keep it for the next fault)."""
    mask_visible: bool = True
    """Append the 0/1 mask to the observation (False: the policy sees the features only)."""
    file: Annotated[ConditionFile | None, tyro.conf.Suppress] = None
    """A condition file's content (read from ``preset`` when that is a path ending in .toml and this is
    not given; given, e.g. from a run's record, the file is not read)."""

    def __post_init__(self) -> None:
        self._check_file()
        self._check_fields()

    def _check_file(self) -> None:
        preset = self.preset.split("+")[0] if isinstance(self.preset, str) else self.preset
        if not is_condition_file(preset):
            object.__setattr__(self, "file", None)  # the content belongs to its file condition only
            return
        if self.file is None or self.file.source != preset:
            object.__setattr__(self, "file", read_condition_file(preset))
        given = [name for name in OVERRIDE_NAMES if getattr(self, name) is not None]
        if given:
            raise ValueError(f"failure condition {preset} is a file, which sets its own rates and groups; "
                             f"edit the file instead of overriding {', '.join(given)}")

    def _check_fields(self) -> None:
        cond = parse_condition(self.preset)  # unknown names are rejected with the list of known ones
        if cond.fault is not None:
            if self.fault not in ("zero", cond.fault):
                raise ValueError(f"failure condition {self.preset!r} sets fault {cond.fault!r} but fault is "
                                 f"{self.fault!r}; give the fault once")
            object.__setattr__(self, "fault", cond.fault)
        if cond.mask_visible is False:
            object.__setattr__(self, "mask_visible", False)
        object.__setattr__(self, "preset", cond.preset)
        for name in ("p_fail", "p_recover", "p_group_fail", "p_group_recover"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int | float) and math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"{name} must be in [0, 1], got {v!r}")
        if self.groups is not None:
            parse_groups(self.groups)
        if self.start not in START_MODES:
            raise ValueError(f"start must be one of {', '.join(START_MODES)}, got {self.start!r}")
        if not isinstance(self.mask_visible, bool | np.bool_):
            raise ValueError(f"mask_visible must be True or False, got {self.mask_visible!r}")
        _ = self.fault_spec  # validates fault, fault_scale, drift_kind and drift_reset
        if self.env is not None and self.preset in STATIC_PRESETS:
            static_hidden(self.preset, self.env)  # an env without a layout is rejected now, not at resolve

    @property
    def fault_spec(self) -> FaultSpec:
        """The fault mode and its parameters."""
        return FaultSpec(kind=self.fault, scale=self.fault_scale, drift_kind=self.drift_kind,
                         drift_reset=self.drift_reset)

    @property
    def condition(self) -> str:
        """The condition string: ``paper``, ``paper+hold``, ``paper+drift+hidden``."""
        mods = ([] if self.fault == "zero" else [self.fault]) + ([] if self.mask_visible else [HIDDEN_MODIFIER])
        return "+".join([self.preset, *mods])

    def overrides(self) -> dict[str, Any]:
        """The overrides that are set, by name (groups as a count or index lists)."""
        out = {name: getattr(self, name) for name in OVERRIDE_NAMES if getattr(self, name) is not None}
        if "groups" in out:
            out["groups"] = parse_groups(out["groups"])
        return out

    def resolve(self, obs_dim: int | None = None) -> FailureParams:
        """The preset's parameters with the overrides and the fault applied (and validated).

        ``obs_dim`` matters only to the static presets, for an observation with extra features (Ant-v4
        with contact forces); by default they use the env's default observation.
        """
        spec = self.fault_spec
        if self.file is not None:
            params = self.file.params()
            # A fault asked for by name (+hold, --fault) replaces the file's modes in every group.
            return params if spec.is_zero else dataclasses.replace(params, fault=spec, group_faults=())
        params = resolve_params(get_preset(self.preset, self.env, obs_dim), self.overrides())
        return params if spec.is_zero else dataclasses.replace(params, fault=spec)

    def under(self, condition: str) -> FailureSettings:
        """The same layout under another condition (evaluation of a run under other conditions).

        The group override, start mode, env, fault parameters and mask visibility carry over; the
        condition sets the preset and the fault mode (``zero`` unless it names one). A run trained with the
        mask visible cannot be evaluated under ``+hidden``: its policy's input has the mask bits.
        """
        cond = parse_condition(condition)
        if cond.mask_visible is False and self.mask_visible:
            raise ValueError(f"condition {condition!r} hides the mask, but this policy was trained with the mask "
                             "visible (its input has the mask bits); give a condition without +hidden")
        file = self.file if cond.preset == self.preset else None  # the trained file's recorded content
        groups = None if is_condition_file(cond.preset) else self.groups
        return FailureSettings(preset=cond.preset, groups=groups, start=self.start, env=self.env,
                               fault=cond.fault or "zero", fault_scale=self.fault_scale,
                               drift_kind=self.drift_kind, drift_reset=self.drift_reset,
                               mask_visible=self.mask_visible, file=file)


FAULT_NAMES: tuple[str, ...] = ("fault", "fault_scale", "drift_kind", "drift_reset")
"""The fields that set the fault mode (:class:`sensorppo.failure.faults.FaultSpec`)."""

OVERRIDE_NAMES: tuple[str, ...] = tuple(
    f.name for f in dataclasses.fields(FailureSettings)
    if f.name not in ("preset", "start", "env", *FAULT_NAMES, "mask_visible", "file"))
"""The fields that override a preset's parameters, in order."""


def parse_groups(value: int | str | GroupsSpec) -> GroupsSpec:
    """Groups as a count or explicit index lists: ``3``, ``"3"``, ``"0,1,2;3,4,5"`` or lists of indices.

    The lists must be disjoint; that they cover the observation is checked where its size is known.
    """
    how = "give a count (3) or index lists, groups separated by ';' (\"0,1,2;3,4,5\")"
    if isinstance(value, bool):
        raise ValueError(f"groups must be an integer >= 1 or index lists; {how}, got {value!r}")
    if isinstance(value, int | np.integer):
        if value < 1:
            raise ValueError(f"groups must be an integer >= 1, got {value!r}")
        return int(value)
    if isinstance(value, str):
        text = value.strip()
        if text.isdigit():
            return parse_groups(int(text))
        try:
            lists = tuple(tuple(int(i) for i in part.split(",")) for part in text.split(";"))
        except ValueError:
            raise ValueError(f"groups {value!r}: not a count or index lists; {how}") from None
    else:
        lists = value  # already lists (the Python API)
    try:
        checked = FailureParams(0.0, 1.0, 0.0, 1.0, groups=lists).groups  # disjoint, non-negative, non-empty
    except (TypeError, ValueError) as err:
        raise ValueError(f"groups {value!r}: {err}; {how}") from None
    return checked


def resolve_params(base: FailureParams, overrides: dict[str, Any]) -> FailureParams:
    """``base`` with each given override replaced; ``dataclasses.replace`` re-validates the result."""
    unknown = set(overrides) - set(OVERRIDE_NAMES)
    if unknown:
        raise ValueError(f"unknown failure overrides {sorted(unknown)}; known: {', '.join(OVERRIDE_NAMES)}")
    given = {k: v for k, v in overrides.items() if v is not None}
    if "groups" in given:
        given["groups"] = parse_groups(given["groups"])
    if given and (base.heterogeneous or base.names):
        where = f" of {base.label}" if base.label else ""
        raise ValueError(f"the failure model{where} has named sensors or rates per sensor or group; overriding "
                         f"{', '.join(sorted(given))} would not reach them: change the model itself")
    return dataclasses.replace(base, **given) if given else base


def apply_mask(features: np.ndarray, mask: np.ndarray, append_mask: bool,
               fill_value: float | np.ndarray = 0.0) -> np.ndarray:
    """What a policy sees: failed features replaced by ``fill_value``, then the 0/1 mask appended.

    ``fill_value`` is a number (0: zeroed, the paper's model) or an array shaped like ``features``: the
    readings of a fault mode (:class:`sensorppo.failure.faults.FaultModel`), used only where the mask is 0,
    so healthy features pass unchanged whatever the mode. ``where`` rather than a product, so a failed
    reading is replaced whatever it was (``inf * 0`` is NaN). The result keeps the features' dtype. The
    single place where the mask meets the features: the training pipeline, the standalone wrapper and the
    bound's rollouts all call it.
    """
    seen = np.where(mask > 0, features, np.asarray(fill_value, dtype=features.dtype))
    if append_mask:
        return np.concatenate([seen, mask.astype(seen.dtype, copy=False)], axis=-1)
    return seen


def describe_settings(settings: FailureSettings) -> str:
    """``paper``, ``paper (p_fail=0.05)`` or ``paper+noise (fault_scale=0.2)``: a one-line name for logs."""
    extra = settings.overrides()
    extra.update({k: v for k, v in settings.fault_spec.describe().items() if k != "fault"})
    if not extra:
        return settings.condition
    return settings.condition + " (" + ", ".join(f"{k}={v}" for k, v in extra.items()) + ")"


__all__ = ["DRIFT_KINDS", "FAULT_KINDS", "FAULT_MODIFIERS", "FAULT_NAMES", "HIDDEN_MODIFIER", "OVERRIDE_NAMES",
           "UNANNOUNCED_MODIFIER",
           "Condition", "FailureSettings", "GroupsSpec", "apply_mask", "describe_settings", "parse_condition",
           "parse_groups", "resolve_failure", "resolve_mask_visible", "resolve_params"]


def resolve_failure(preset: str | FailureParams = "paper", **overrides: float | GroupsSpec | None) -> FailureParams:
    """Start from ``preset`` (a failure condition such as ``paper`` or ``paper+hold``, or a FailureParams)
    and replace every override given as non-None.

    The override names are :data:`sensorppo.failure.settings.OVERRIDE_NAMES` (p_fail, p_recover,
    p_group_fail, p_group_recover, groups); others are rejected with that list. A condition's fault
    modifier sets the fault (default parameters); its visibility modifier concerns the observation, not
    the process, and is not part of the result.
    """
    base = FailureSettings(preset=preset).resolve() if isinstance(preset, str) else preset
    if not isinstance(base, FailureParams):
        raise TypeError(f"preset must be a preset name or FailureParams, got {preset!r}")
    return resolve_params(base, overrides)
