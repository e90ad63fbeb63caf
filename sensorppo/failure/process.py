"""Simulation of one environment's mask process with its own random generator.

The generators themselves (``failure_rng``, ``episode_failure_rng``) are derived in
:mod:`sensorppo.seeds` and importable from here too.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np

from sensorppo.failure.features import stationary_up
from sensorppo.failure.model import FailureParams
from sensorppo.seeds import episode_failure_rng, failure_rng

__all__ = ["START_MODES", "MaskProcess", "episode_failure_rng", "failure_rng"]

START_MODES = ("stationary", "all_up")


class MaskProcess:
    """The chain (z, y) of one environment and the mask x_i = z_i * y_{g(i)} it produces.

    Every ``reset`` and ``step`` draws exactly ``obs_dim + G`` uniforms (sensors first, then groups),
    whatever the start mode or the current state, so the masks a generator produces depend only on
    that generator and on the number of calls. Hidden features (``params.hidden``) are 0 in every mask;
    their chains run all the same.
    """

    def __init__(
        self,
        params: FailureParams,
        obs_dim: int,
        rng: np.random.Generator,
        start: str = "stationary",
    ) -> None:
        if start not in START_MODES:
            raise ValueError(f"start must be one of {START_MODES}, got {start!r}")
        self.params = params
        self.obs_dim = int(obs_dim)
        self.group_index = params.group_index(self.obs_dim)
        # None when nothing is hidden, so the default mask is computed exactly as before.
        self._observed = params.observed(self.obs_dim) if params.hidden else None
        self.n_groups = params.n_groups
        # Per-chain rates as arrays (all equal with shared rates: the same comparisons, the same masks).
        self._p_fail, self._p_recover = params.sensor_arrays(self.obs_dim)
        self._p_group_fail, self._p_group_recover = params.group_arrays()
        self._pi_z = stationary_up(self._p_fail, self._p_recover)
        self._pi_y = stationary_up(self._p_group_fail, self._p_group_recover)
        self.rng = rng
        self.start = start
        self._z: np.ndarray | None = None
        self._y: np.ndarray | None = None

    def _draw(self) -> tuple[np.ndarray, np.ndarray]:
        u = self.rng.random(self.obs_dim + self.n_groups)
        return u[: self.obs_dim], u[self.obs_dim :]

    def _mask(self) -> np.ndarray:
        assert self._z is not None and self._y is not None
        up = self._z & self._y[self.group_index]
        if self._observed is not None:
            up = up & self._observed
        return up.astype(np.float32)

    def reset(self) -> np.ndarray:
        """Draw a start state (stationary law, or everything up) and return its mask (float32 0/1)."""
        u_z, u_y = self._draw()
        if self.start == "stationary":
            self._z = u_z < self._pi_z
            self._y = u_y < self._pi_y
        else:
            self._z = np.ones(self.obs_dim, dtype=bool)
            self._y = np.ones(self.n_groups, dtype=bool)
        return self._mask()

    def step(self) -> np.ndarray:
        """Advance every sensor and group chain one step and return the new mask."""
        if self._z is None or self._y is None:
            raise RuntimeError("MaskProcess.step() called before reset()")
        u_z, u_y = self._draw()
        # An up chain stays up unless u < p_fail; a down chain comes back if u < p_recover.
        self._z = np.where(self._z, u_z >= self._p_fail, u_z < self._p_recover)
        self._y = np.where(self._y, u_y >= self._p_group_fail, u_y < self._p_group_recover)
        return self._mask()

    @property
    def mask(self) -> np.ndarray:
        """The current mask (float32, shape [obs_dim])."""
        if self._z is None:
            raise RuntimeError("MaskProcess has no state before reset()")
        return self._mask()

    @property
    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the sensor states z [obs_dim] and group states y [G] (bool)."""
        if self._z is None or self._y is None:
            raise RuntimeError("MaskProcess has no state before reset()")
        return self._z.copy(), self._y.copy()

    def set_state(self, z: np.ndarray, y: np.ndarray) -> None:
        """Restore sensor and group states (e.g. from a checkpoint); restore ``rng`` separately."""
        z = np.asarray(z).astype(bool).reshape(-1)
        y = np.asarray(y).astype(bool).reshape(-1)
        if z.shape != (self.obs_dim,) or y.shape != (self.n_groups,):
            raise ValueError(
                f"state shapes must be z: ({self.obs_dim},), y: ({self.n_groups},); got {z.shape}, {y.shape}"
            )
        self._z, self._y = z.copy(), y.copy()

    def get_full_state(self) -> dict[str, Any]:
        """Everything a resume needs: z and y (None before the first reset) and the generator state."""
        return {
            "z": None if self._z is None else self._z.copy(),
            "y": None if self._y is None else self._y.copy(),
            "rng": copy.deepcopy(self.rng.bit_generator.state),
        }

    def set_full_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`get_full_state` returned; the process then continues exactly as before."""
        from sensorppo.seeds import restore_generator

        self.rng = restore_generator(state["rng"])
        if state["z"] is None or state["y"] is None:
            self._z = self._y = None
        else:
            self.set_state(state["z"], state["y"])
