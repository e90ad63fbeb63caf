"""Fault modes per group: each group of sensors reports its own kind of fault (an IMU that holds its last
reading, a camera that goes to 0, a bus whose values drift).

:class:`GroupFaultModel` has the interface and the state format of
:class:`~sensorppo.failure.faults.FaultModel` (``reset``, ``readings``, ``state_dict``), with one
:class:`~sensorppo.failure.faults.FaultSpec` per feature column. When any column draws random numbers it
draws ``d`` standard normals per row and observation, as ``FaultModel`` does, and each column uses its own
entry, so a column's readings do not depend on the other columns' modes. :func:`make_fault_model` picks
the model a failure model needs: none for zeroing everywhere, ``FaultModel`` for one mode everywhere (so
those paths are exactly what they were), this one otherwise.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from sensorppo.failure.faults import FaultModel, FaultSpec
from sensorppo.failure.features import group_fault

if TYPE_CHECKING:
    from sensorppo.failure.model import FailureParams


class GroupFaultModel(FaultModel):
    """Fault state of ``n`` envs with ``d`` sensors, the mode of sensor ``i`` being ``specs[i]``."""

    def __init__(self, specs: Sequence[FaultSpec], n: int, rngs: Sequence[np.random.Generator] | None = None,
                 fill_value: float = 0.0) -> None:
        specs = list(specs)
        needs_rng = any(s.needs_rng for s in specs)
        self.specs = specs  # before the base class, which asks :attr:`samples`
        # The base class keeps the arrays and generators; its spec is one that draws iff any column does.
        base = next((s for s in specs if s.needs_rng), specs[0])
        super().__init__(base, n, len(specs), rngs, fill_value)
        self._needs_rng = needs_rng
        columns: dict[FaultSpec, list[int]] = {}
        for i, spec in enumerate(specs):
            columns.setdefault(spec, []).append(i)
        self._columns = {s: np.asarray(c, dtype=np.int64) for s, c in columns.items()}

    @property
    def samples(self) -> bool:
        """Whether some column's mode is ``sample``."""
        return any(s.kind == "sample" for s in self.specs)

    def readings(self, features: np.ndarray, mask: np.ndarray,
                 rows: Sequence[int] | np.ndarray | None = None, dist: tuple[Any, Any] | None = None) -> np.ndarray:
        """Readings ``[len(rows), d]`` of faulty sensors, each column by its own mode (see FaultModel)."""
        idx = np.arange(self.n) if rows is None else np.asarray(rows, dtype=np.int64).reshape(-1)
        f = np.asarray(features, dtype=np.float64).reshape(len(idx), self.d)
        down = np.asarray(mask).reshape(len(idx), self.d) <= 0
        normals = self._normals(idx) if self._needs_rng else None
        # The healthy distribution of every column (the running estimate is kept for all alike).
        healthy = self.distribution(idx, f, down, dist) if self.samples else None
        out = np.full_like(f, self.fill_value)
        for spec, cols in self._columns.items():
            cell = np.ix_(idx, cols)
            fc, dc = f[:, cols], down[:, cols]
            if spec.kind == "hold":
                held = self.last[cell].copy()
                self.last[cell] = np.where(dc, held, fc)  # a healthy reading becomes the one to hold
                out[:, cols] = held
            elif spec.kind == "noise":
                assert normals is not None
                out[:, cols] = fc + spec.scale * normals[:, cols]
            elif spec.kind == "sample":
                assert normals is not None and healthy is not None
                out[:, cols] = healthy[0][:, cols] + healthy[1][:, cols] * normals[:, cols]
            elif spec.kind == "drift":
                if spec.drift_kind == "walk":
                    assert normals is not None
                    step: np.ndarray | float = spec.scale * normals[:, cols]
                else:
                    step = spec.scale
                bias = self.bias[cell]
                healthy_bias = np.zeros_like(bias) if spec.drift_reset else bias
                bias = np.where(dc, bias + step, healthy_bias)
                self.bias[cell] = bias
                out[:, cols] = fc + bias
        return out


def feature_faults(params: FailureParams, obs_dim: int) -> list[FaultSpec]:
    """The fault mode of each feature: its group's."""
    groups = params.group_index(obs_dim)
    return [group_fault(params, int(g)) for g in groups]


def make_fault_model(params: FailureParams, n: int, obs_dim: int,
                     rngs: Sequence[np.random.Generator] | None, fill_value: float = 0.0) -> FaultModel | None:
    """The fault model ``params`` needs for ``n`` envs: None when every failed feature reads 0 (nothing to
    keep), a :class:`FaultModel` for one mode everywhere, a :class:`GroupFaultModel` for modes per group."""
    if params.zeroes_faults:
        return None
    specs = feature_faults(params, obs_dim)
    if len(set(specs)) == 1:
        return FaultModel(specs[0], n, obs_dim, rngs, fill_value)
    return GroupFaultModel(specs, n, rngs, fill_value)


__all__ = ["GroupFaultModel", "feature_faults", "make_fault_model"]
