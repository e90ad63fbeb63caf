"""All K envs of a process in one MuJoCo call: gymnasium's v4 step, vectorised over envs, bit for bit.

A :class:`BatchedStepper` takes K envs made with ``gym.make`` of one supported task (Hopper-v4,
Walker2d-v4, HalfCheetah-v4, Ant-v4 with their default arguments, as :mod:`sensorppo.envs.fast_mujoco`
accepts them) and advances all of them with one ``mujoco.batch.Batch.step`` call: MuJoCo's own batch of
simulations, which loads each simulation's ``mjSTATE_INTEGRATION`` row into an ``MjData``, runs
``mj_step`` ``frame_skip`` times and saves the row back, in C, bit-identical to a loop over one
``MjData`` per simulation. Rewards, health checks, observations and time limits are then computed with
numpy over the K rows, with the same IEEE operations in the same order as the env's per-env step.

While the stepper runs, the batch's state rows are the envs' physics state and the stepper's counters
their ``TimeLimit`` counters; the envs' own ``MjData`` go stale. Resets go through :meth:`reset` (which
calls the env's own ``reset``, so its ``np_random`` draws the initial state, and loads the result);
:meth:`sync_envs` writes the state back into the envs and :meth:`load_envs` takes it from them;
:meth:`snapshots` and :meth:`restore` wrap :mod:`sensorppo.envs.snapshot` around them.
``docs/fast-envs.md`` explains it; ``tests/test_batched_mujoco.py`` checks it against ``env.step``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.error import ResetNeeded
from gymnasium.wrappers import OrderEnforcing, TimeLimit
from mujoco import batch as mj_batch

from sensorppo.envs.fast_mujoco import (
    AntStepper,
    HalfCheetahStepper,
    HopperStepper,
    Walker2dStepper,
    _find_wrapper,
    unsupported_reason,
)
from sensorppo.envs.snapshot import restore_env, snapshot_env

_INTEGRATION = mujoco.mjtState.mjSTATE_INTEGRATION
_NO_LIMIT = np.iinfo(np.int64).max  # an env without TimeLimit never truncates


class BatchedStepper:
    """Steps K supported gymnasium MuJoCo envs of one task like K calls of ``env.step``, minus the infos.

    Build it with :func:`make_batched_stepper` (``None`` when the envs cannot be batched); the constructor
    raises ``ValueError`` with the reason. ``nthread``: threads of the MuJoCo batch, the caller's included
    (1: the calling thread only; results are the same bits at any count).
    """

    _env_class: type[gym.Env]  # the exact base class a subclass replicates

    def __init__(self, envs: Sequence[gym.Env], nthread: int = 1):
        reason = batch_unsupported_reason(envs)
        if reason is not None:
            raise ValueError(f"BatchedStepper cannot step these envs: {reason}")
        bases = [e.unwrapped for e in envs]
        if type(bases[0]) is not self._env_class:
            raise ValueError(f"{type(self).__name__} steps {self._env_class.__name__}, got {bases[0]}")
        self.envs = list(envs)
        self.k = len(envs)
        base = bases[0]
        self._base = base
        self._frame_skip = base.frame_skip
        self._nu = base.model.nu
        self._nq = base.model.nq
        self._ctrl_cost_weight = base._ctrl_cost_weight
        self._batch = mj_batch.Batch(base.model, self.k, nthread=nthread)
        # Each simulation runs on its own env's model, as env.step would (the envs' models stay alive).
        self._batch.set_models([b.model for b in bases])
        # MujocoEnv.dt, per env: timestep * frame_skip with the same Python float arithmetic.
        self._dt = np.array([b.model.opt.timestep * b.frame_skip for b in bases])
        self._qpos, self._qvel = self._batch.bind("qpos"), self._batch.bind("qvel")
        self._ctrl = self._batch.bind("ctrl")
        self._bound_xpos = self._batch.bind("xpos")
        # xpos as each env's MjData holds it: after a step the batch's copy-out, after a reset the env's
        # forward pass. Ant's reward differences it; the snapshots keep it.
        self._xpos = np.zeros((self.k, *base.data.xpos.shape))
        self._limits = [_find_wrapper(e, TimeLimit) for e in envs]
        self._orders = [_find_wrapper(e, OrderEnforcing) for e in envs]
        self._max_steps = np.array([_NO_LIMIT if w is None else w._max_episode_steps for w in self._limits],
                                   dtype=np.int64)
        self.elapsed = np.zeros(self.k, dtype=np.int64)  # the TimeLimit counters while batched
        self._ready = np.zeros(self.k, dtype=bool)  # reset at least once (OrderEnforcing, TimeLimit)
        self.load_envs()

    # ---- the envs' lifecycle ----
    def reset(self, k: int, seed: int | None = None) -> np.ndarray:
        """``env.reset(seed=seed)`` for env ``k`` (its own code and generator), then load its new state."""
        obs, _ = self.envs[k].reset(seed=seed)
        self.load_env(k)
        return obs

    def load_envs(self) -> None:
        """Take every env's current state (physics, xpos, step counter) into the batch."""
        for k in range(self.k):
            self.load_env(k)

    def sync_envs(self) -> None:
        """Write the batch's state back into every env, so ``snapshot_env`` (or ``env.step``) sees it."""
        for k, env in enumerate(self.envs):
            if not self._ready[k]:
                continue  # never reset: the env holds its own state
            base = env.unwrapped
            mujoco.mj_setState(base.model, base.data, self._batch.state[k], _INTEGRATION)
            mujoco.mj_forward(base.model, base.data)
            base.data.xpos[:] = self._xpos[k]  # what the last step left there, not the forward pass's
            if self._limits[k] is not None:
                self._limits[k]._elapsed_steps = int(self.elapsed[k])

    def snapshots(self) -> list[dict[str, Any]]:
        """:func:`~sensorppo.envs.snapshot.snapshot_env` of every env, after writing the batch's state back."""
        self.sync_envs()
        return [snapshot_env(e) for e in self.envs]

    def restore(self, snaps: Sequence[dict[str, Any]]) -> None:
        """Restore every env from ``snaps`` (:func:`~sensorppo.envs.snapshot.restore_env`) and load them."""
        for env, snap in zip(self.envs, snaps, strict=True):
            restore_env(env, snap)
        self.load_envs()

    def close(self) -> None:
        """Nothing to release: the envs are the caller's (close them), the batch is freed with the stepper."""

    def load_env(self, k: int) -> None:
        """Take env ``k``'s current state into the batch (after anything set it outside the stepper)."""
        base = self.envs[k].unwrapped
        mujoco.mj_getState(base.model, base.data, self._batch.state[k], _INTEGRATION)
        self._xpos[k] = base.data.xpos
        limit, order = self._limits[k], self._orders[k]
        counted = limit is None or limit._elapsed_steps is not None
        self._ready[k] = counted and (order is None or order._has_reset)
        self.elapsed[k] = 0 if limit is None or limit._elapsed_steps is None else limit._elapsed_steps

    # ---- the step ----
    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One step of every env: ``(obs [K, D] float64, reward [K] float64, terminated [K], truncated [K])``.

        Row k equals ``envs[k].step(actions[k])[:4]`` bit for bit. The actions are used as given (the
        envs do not clip them); their dtype sets the control cost's precision, as in gymnasium.
        """
        a = np.ascontiguousarray(actions)
        if a.shape != (self.k, self._nu):
            raise ValueError(f"Action dimension mismatch. Expected {(self.k, self._nu)}, found {a.shape}")
        if not self._ready.all():
            raise ResetNeeded(f"Cannot step env(s) {np.flatnonzero(~self._ready).tolist()} before reset")
        x_before = self._x_position()
        self._ctrl[:] = a  # MujocoEnv.do_simulation: data.ctrl[:] = action
        self._batch.step(nstep=self._frame_skip)
        # mj_rnePostConstraint (which gymnasium runs after the substeps) only fills cacc/cfrc_*, which no
        # supported task reads and no state row holds, so it is skipped.
        self._xpos[:] = self._bound_xpos
        x_velocity = (self._x_position() - x_before) / self._dt
        # np.sum(np.square(action)) per row: numpy's pairwise sum over each contiguous row is the 1-D sum.
        ctrl_cost = self._ctrl_cost_weight * np.add.reduce(np.square(a), axis=1)
        state = np.concatenate((self._qpos, self._qvel), axis=1)  # state_vector() of every env
        obs, reward, terminated = self._outcome(state, x_velocity, ctrl_cost)
        self.elapsed += 1
        return obs, reward, terminated, self.elapsed >= self._max_steps

    # ---- per task ----
    def _x_position(self) -> np.ndarray:
        """The x coordinate the forward reward differentiates, per env (the root slide joint)."""
        return self._qpos[:, 0].copy()

    def _outcome(self, state: np.ndarray, x_velocity: np.ndarray,
                 ctrl_cost: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError


class _PlanarBatched(BatchedStepper):
    """Hopper-v4 and Walker2d-v4: healthy bonus, termination when unhealthy, velocities clipped to ±10.

    Health is one test of the state columns from 1 on against per-column open intervals: the torso height
    (column 1), the angle (column 2) and, for Hopper, every later column. Where the env tests one column
    twice (Hopper's angle is also in ``state_vector()[2:]``), the interval is the intersection:
    ``a < x and b < x`` is ``max(a, b) < x`` for doubles, NaN failing both, so the verdict is the same.
    """

    def __init__(self, envs: Sequence[gym.Env], nthread: int = 1):
        super().__init__(envs, nthread)
        base = self._base
        self._forward_reward_weight = base._forward_reward_weight
        self._healthy_reward = _terminating_healthy_reward(base)
        z_range, angle_range = base._healthy_z_range, base._healthy_angle_range
        ncol = 2 + self._state_columns()
        self._low, self._high = np.full(ncol, -np.inf), np.full(ncol, np.inf)
        self._low[:2], self._high[:2] = (z_range[0], angle_range[0]), (z_range[1], angle_range[1])
        self._restrict_state_range()

    def _state_columns(self) -> int:
        """How many state columns after the angle the health test reads (Walker2d: none)."""
        return 0

    def _restrict_state_range(self) -> None:
        """Intersect the later columns' intervals with a state range (Hopper)."""

    def _is_healthy(self, state: np.ndarray) -> np.ndarray:
        """The env's ``is_healthy`` per row: the same strict comparisons on the same doubles (NaN fails)."""
        cols = state[:, 1:1 + len(self._low)]
        return np.logical_and(self._low < cols, cols < self._high).all(axis=1)

    def _outcome(self, state: np.ndarray, x_velocity: np.ndarray,
                 ctrl_cost: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        healthy = self._is_healthy(state)
        reward = (self._forward_reward_weight * x_velocity + self._healthy_reward) - ctrl_cost
        obs = state[:, 1:]  # a fresh array: concatenate copied the rows
        np.clip(obs[:, self._nq - 1:], -10.0, 10.0, out=obs[:, self._nq - 1:])  # after health read them
        return obs, reward, ~healthy


class HopperBatched(_PlanarBatched):
    """Hopper-v4: healthy also needs every state entry after the first two inside ``healthy_state_range``."""

    _env_class = HopperStepper._env_class

    def _state_columns(self) -> int:
        return self._nq + self._base.model.nv - 3  # state_vector()[3:]: the angle is column 2 already

    def _restrict_state_range(self) -> None:
        low, high = self._base._healthy_state_range
        self._low[1:] = np.maximum(self._low[1:], low)  # the angle, and the columns after it
        self._high[1:] = np.minimum(self._high[1:], high)


class Walker2dBatched(_PlanarBatched):
    """Walker2d-v4: healthy is torso height and angle only."""

    _env_class = Walker2dStepper._env_class


class HalfCheetahBatched(BatchedStepper):
    """HalfCheetah-v4: forward reward minus control cost; never terminates."""

    _env_class = HalfCheetahStepper._env_class

    def __init__(self, envs: Sequence[gym.Env], nthread: int = 1):
        super().__init__(envs, nthread)
        self._forward_reward_weight = self._base._forward_reward_weight

    def _outcome(self, state: np.ndarray, x_velocity: np.ndarray,
                 ctrl_cost: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        reward = self._forward_reward_weight * x_velocity - ctrl_cost
        return state[:, 1:], reward, np.zeros(len(state), dtype=bool)


class AntBatched(BatchedStepper):
    """Ant-v4 (``use_contact_forces=False``): torso-x velocity, healthy bonus, control cost."""

    _env_class = AntStepper._env_class

    def __init__(self, envs: Sequence[gym.Env], nthread: int = 1):
        super().__init__(envs, nthread)
        base = self._base
        self._torso = mujoco.mj_name2id(base.model, mujoco.mjtObj.mjOBJ_BODY, "torso")
        self._healthy_reward = _terminating_healthy_reward(base)
        self._z_low, self._z_high = base._healthy_z_range

    def _x_position(self) -> np.ndarray:
        # get_body_com("torso")[0] from the xpos each env's MjData would hold (one substep behind).
        return self._xpos[:, self._torso, 0].copy()

    def _outcome(self, state: np.ndarray, x_velocity: np.ndarray,
                 ctrl_cost: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        z = state[:, 2]
        healthy = np.isfinite(state).all(axis=1) & (self._z_low <= z) & (z <= self._z_high)
        reward = (x_velocity + self._healthy_reward) - ctrl_cost
        return state[:, 2:], reward, ~healthy


def _terminating_healthy_reward(base: gym.Env) -> float:
    """The env's ``healthy_reward`` property, ``float(is_healthy or terminate_when_unhealthy) * healthy_reward``,
    which is the same for every state: only default arguments are accepted, so ``terminate_when_unhealthy``
    is True (and ``terminated`` is ``not is_healthy``)."""
    if base._terminate_when_unhealthy is not True:
        raise ValueError("the batched stepper replicates terminate_when_unhealthy=True only")
    return float(True) * base._healthy_reward


_BATCHED: dict[type, type[BatchedStepper]] = {
    cls._env_class: cls for cls in (HopperBatched, Walker2dBatched, HalfCheetahBatched, AntBatched)
}


def batch_unsupported_reason(envs: Sequence[gym.Env]) -> str | None:
    """Why :class:`BatchedStepper` cannot step ``envs`` exactly, or ``None`` when it can."""
    if not envs:
        return "no envs"
    for k, env in enumerate(envs):
        reason = unsupported_reason(env)
        if reason is not None:
            return f"env {k}: {reason}"
    bases = [e.unwrapped for e in envs]
    if len({type(b) for b in bases}) != 1:
        return f"the envs are of different tasks: {sorted({type(b).__name__ for b in bases})}"
    if len({id(b) for b in bases}) != len(bases):
        return "the same env appears more than once"
    first = bases[0]
    for k, b in enumerate(bases[1:], 1):
        if b.frame_skip != first.frame_skip or b.fullpath != first.fullpath:
            return f"env {k} has another frame_skip or model file than env 0"
    return None


def make_batched_stepper(envs: Sequence[gym.Env], nthread: int = 1) -> BatchedStepper | None:
    """A :class:`BatchedStepper` over ``envs``, or ``None`` when they must be stepped one by one."""
    if batch_unsupported_reason(envs) is not None:
        return None
    return _BATCHED[type(envs[0].unwrapped)](envs, nthread)
