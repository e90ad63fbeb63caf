"""Fast stepping for gymnasium's MuJoCo v4 locomotion tasks, bit-identical to ``env.step``.

A :class:`FastStepper` wraps an env made with ``gym.make`` (Hopper-v4, Walker2d-v4, HalfCheetah-v4,
Ant-v4 with their default arguments) and steps it with direct ``mujoco`` calls on the base env's
``model``/``data``: the same ``ctrl`` assignment, ``mj_step`` with the env's ``frame_skip`` and
``mj_rnePostConstraint`` as ``MujocoEnv.do_simulation``, then the reward, termination and observation of
the v4 env computed with the same floating-point operations in the same order. It skips the wrapper chain
(``TimeLimit``/``OrderEnforcing``/``PassiveEnvChecker``), the info dict and the duplicate ``is_healthy``
evaluations, so the Python work around the physics shrinks to a handful of numpy calls.

The stepper keeps no episode state of its own: the step counter is the ``TimeLimit`` wrapper's
``_elapsed_steps`` (advanced here), the physics state is the env's ``MjData``, and resets go through the
env's own ``reset``. Snapshots taken with :mod:`sensorppo.envs.snapshot` therefore stay valid whichever
path stepped the env. ``tests/test_fast_mujoco.py`` checks the exactness; ``docs/fast-envs.md`` explains it.
"""

from __future__ import annotations

import inspect
import math
import statistics
import time
import warnings

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.envs.mujoco.ant_v4 import AntEnv
from gymnasium.envs.mujoco.half_cheetah_v4 import HalfCheetahEnv
from gymnasium.envs.mujoco.hopper_v4 import HopperEnv
from gymnasium.envs.mujoco.mujoco_env import expand_model_path
from gymnasium.envs.mujoco.walker2d_v4 import Walker2dEnv
from gymnasium.error import ResetNeeded
from gymnasium.wrappers import OrderEnforcing, PassiveEnvChecker, TimeLimit

# Wrappers whose step only counts, checks order or validates once: skipping them changes no output.
_TRANSPARENT_WRAPPERS = (TimeLimit, OrderEnforcing, PassiveEnvChecker)


class FastStepper:
    """Steps a supported gymnasium MuJoCo env like ``env.step``, minus the info dict.

    Build it with :func:`make_fast_stepper` (which returns ``None`` for unsupported envs); the
    constructor raises ``ValueError`` for an unsupported env. Reset the env with ``env.reset`` as usual.
    """

    _env_class: type[gym.Env]  # the exact base class a subclass replicates

    def __init__(self, env: gym.Env):
        reason = unsupported_reason(env)
        if reason is not None:
            raise ValueError(f"FastStepper cannot step {env}: {reason}")
        if type(env.unwrapped) is not self._env_class:
            raise ValueError(f"{type(self).__name__} steps {self._env_class.__name__}, got {env.unwrapped}")
        self.env = env
        base = env.unwrapped
        self._base = base
        self._time_limit = _find_wrapper(env, TimeLimit)
        self._order = _find_wrapper(env, OrderEnforcing)
        self._model, self._data = base.model, base.data
        self._opt = base.model.opt
        # Views into MjData's buffers; gymnasium never reallocates MjData, and mj_resetData/mj_setState
        # write in place, so these stay live across resets and snapshot restores.
        self._qpos, self._qvel, self._ctrl = base.data.qpos, base.data.qvel, base.data.ctrl
        self._act_shape = (base.model.nu,)
        self._ctrl_cost_weight = base._ctrl_cost_weight

    def step(self, action: np.ndarray) -> tuple[np.ndarray, np.float64, bool, bool]:
        """One env step: ``(obs, reward, terminated, truncated)``, equal bit for bit to ``env.step``'s.

        The action is used as given (the env does not clip it, so neither does this); it must have the
        action space's shape. Stepping before ``env.reset`` raises ``ResetNeeded`` like gymnasium does.
        """
        a = np.asarray(action)
        if a.shape != self._act_shape:
            raise ValueError(f"Action dimension mismatch. Expected {self._act_shape}, found {a.shape}")
        limit = self._time_limit
        if (self._order is not None and not self._order._has_reset) or (
            limit is not None and limit._elapsed_steps is None
        ):
            raise ResetNeeded("Cannot call env.step() before calling env.reset()")
        x_before = self._x_position()
        frame_skip = self._base.frame_skip
        self._ctrl[:] = action
        mujoco.mj_step(self._model, self._data, nstep=frame_skip)
        # MujocoEnv calls this after every step so cacc/cfrc_* are current; keep MjData identical.
        mujoco.mj_rnePostConstraint(self._model, self._data)
        # Same expressions as MujocoEnv.dt and the env's control_cost (np.sum is add.reduce over all axes).
        x_velocity = (self._x_position() - x_before) / (self._opt.timestep * frame_skip)
        ctrl_cost = self._ctrl_cost_weight * np.add.reduce(np.square(a), axis=None)
        obs, reward, terminated = self._outcome(x_velocity, ctrl_cost)
        truncated = False
        if limit is not None:
            limit._elapsed_steps += 1
            truncated = limit._elapsed_steps >= limit._max_episode_steps
        return obs, reward, terminated, truncated

    # ---- per task ----
    def _x_position(self) -> np.float64:
        """The x coordinate the forward reward differentiates (the root slide joint by default)."""
        return self._qpos[0]

    def _outcome(self, x_velocity: np.float64, ctrl_cost: np.float64) -> tuple[np.ndarray, np.float64, bool]:
        """``(obs, reward, terminated)`` after the physics step."""
        raise NotImplementedError


def _clip_inplace(x: np.ndarray, low: float, high: float) -> None:
    """``x[:] = np.clip(x, low, high)`` for float64 with nonzero bounds, via the cheaper ufuncs.

    numpy's clip loop is max-then-min with NaN propagation, which is what ``np.maximum``/``np.minimum``
    do, so the results are the same bits (the bounds are nonzero, so no signed-zero tie arises).
    """
    np.minimum(np.maximum(x, low, out=x), high, out=x)


class _PlanarHealthyStepper(FastStepper):
    """Hopper-v4 and Walker2d-v4: planar walkers with a healthy bonus and clipped velocities."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        base = self._base
        self._nq = base.model.nq
        self._forward_reward_weight = base._forward_reward_weight
        self._healthy_reward = base._healthy_reward
        self._terminate_when_unhealthy = base._terminate_when_unhealthy
        self._z_low, self._z_high = base._healthy_z_range
        self._angle_low, self._angle_high = base._healthy_angle_range

    def _is_healthy(self, state: list[float]) -> bool:
        """The env's ``is_healthy`` on ``state_vector()`` as Python floats (same doubles, same comparisons)."""
        return self._z_low < state[1] < self._z_high and self._angle_low < state[2] < self._angle_high

    def _outcome(self, x_velocity: np.float64, ctrl_cost: np.float64) -> tuple[np.ndarray, np.float64, bool]:
        state = np.concatenate((self._qpos, self._qvel))  # state_vector()
        healthy = self._is_healthy(state.tolist())  # once; the env evaluates the same property twice
        healthy_reward = float(healthy or self._terminate_when_unhealthy) * self._healthy_reward
        reward = (self._forward_reward_weight * x_velocity + healthy_reward) - ctrl_cost
        _clip_inplace(state[self._nq:], -10.0, 10.0)  # the velocities, after the health check read them
        terminated = (not healthy) if self._terminate_when_unhealthy else False
        return state[1:], reward, terminated


class HopperStepper(_PlanarHealthyStepper):
    """Hopper-v4: healthy also needs every state entry after the first two inside ``healthy_state_range``."""

    _env_class = HopperEnv

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self._state_low, self._state_high = self._base._healthy_state_range

    def _is_healthy(self, state: list[float]) -> bool:
        if not super()._is_healthy(state):
            return False
        low, high = self._state_low, self._state_high
        # A plain loop beats numpy's reductions on ten numbers; NaN fails both comparisons, as in numpy.
        for value in state[2:]:
            if not low < value < high:
                return False
        return True


class Walker2dStepper(_PlanarHealthyStepper):
    """Walker2d-v4: healthy is torso height and angle only."""

    _env_class = Walker2dEnv


class HalfCheetahStepper(FastStepper):
    """HalfCheetah-v4: forward reward minus control cost; never terminates."""

    _env_class = HalfCheetahEnv

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self._forward_reward_weight = self._base._forward_reward_weight

    def _outcome(self, x_velocity: np.float64, ctrl_cost: np.float64) -> tuple[np.ndarray, np.float64, bool]:
        reward = self._forward_reward_weight * x_velocity - ctrl_cost
        return np.concatenate((self._qpos[1:], self._qvel)), reward, False


class AntStepper(FastStepper):
    """Ant-v4 (``use_contact_forces=False``): torso-x velocity, healthy bonus, control cost."""

    _env_class = AntEnv

    def __init__(self, env: gym.Env):
        super().__init__(env)
        base = self._base
        self._xpos = base.data.xpos
        self._torso = mujoco.mj_name2id(base.model, mujoco.mjtObj.mjOBJ_BODY, "torso")
        self._healthy_reward = base._healthy_reward
        self._terminate_when_unhealthy = base._terminate_when_unhealthy
        self._z_low, self._z_high = base._healthy_z_range

    def _x_position(self) -> np.float64:
        # get_body_com("torso")[0]; the env differences the xy pair elementwise, the same IEEE operation.
        return self._xpos[self._torso, 0]

    def _outcome(self, x_velocity: np.float64, ctrl_cost: np.float64) -> tuple[np.ndarray, np.float64, bool]:
        state = np.concatenate((self._qpos, self._qvel))  # state_vector()
        values = state.tolist()  # Python floats hold the same doubles; math.isfinite == np.isfinite
        healthy = self._z_low <= values[2] <= self._z_high and all(map(math.isfinite, values))
        healthy_reward = float(healthy or self._terminate_when_unhealthy) * self._healthy_reward
        reward = (x_velocity + healthy_reward) - ctrl_cost
        terminated = (not healthy) if self._terminate_when_unhealthy else False
        return state[2:], reward, terminated


_STEPPERS: dict[type, type[FastStepper]] = {
    cls._env_class: cls for cls in (HopperStepper, Walker2dStepper, HalfCheetahStepper, AntStepper)
}


def _find_wrapper(env: gym.Env, kind: type) -> gym.Wrapper | None:
    while isinstance(env, gym.Wrapper):
        if type(env) is kind:
            return env
        env = env.env
    return None


def _non_default_args(base: gym.Env) -> list[str]:
    """Constructor arguments of ``base`` whose stored value differs from the class default."""
    changed = []
    for name, param in inspect.signature(type(base).__init__).parameters.items():
        if param.default is inspect.Parameter.empty:
            continue
        if name == "xml_file":  # Ant keeps only the expanded path
            if base.fullpath != expand_model_path(param.default):
                changed.append(f"{name}={base.fullpath!r}")
        elif getattr(base, f"_{name}") != param.default:
            changed.append(f"{name}={getattr(base, f'_{name}')!r}")
    return changed


def unsupported_reason(env: gym.Env) -> str | None:
    """Why :class:`FastStepper` cannot replicate ``env.step`` exactly, or ``None`` when it can."""
    wrapper = env
    while isinstance(wrapper, gym.Wrapper):
        if type(wrapper) not in _TRANSPARENT_WRAPPERS:
            return (f"wrapper {type(wrapper).__name__} is not one of "
                    f"{', '.join(w.__name__ for w in _TRANSPARENT_WRAPPERS)} (what gym.make adds)")
        wrapper = wrapper.env
    base = env.unwrapped
    if type(base) not in _STEPPERS:
        names = ", ".join(f"{c.__module__.rsplit('.', 1)[-1]}.{c.__name__}" for c in _STEPPERS)
        return f"base env {type(base).__name__} is not one of {names} (Hopper/Walker2d/HalfCheetah/Ant-v4)"
    if base.render_mode == "human":
        return "render_mode='human' renders inside step"
    changed = _non_default_args(base)
    if changed:
        return f"non-default arguments {', '.join(changed)}; only the defaults are replicated"
    return None


def make_fast_stepper(env: gym.Env) -> FastStepper | None:
    """A :class:`FastStepper` for ``env``, or ``None`` when ``env.step`` must be used instead."""
    if unsupported_reason(env) is not None:
        return None
    return _STEPPERS[type(env.unwrapped)](env)


# ---- measurement (print only; run ``python -m sensorppo.envs.fast_mujoco``) ----
def benchmark(env_id: str = "Hopper-v4", steps: int = 2000, repeats: int = 5, seed: int = 0) -> dict[str, float]:
    """Median steps/s of ``env.step`` and of the fast path, interleaved, same actions, resets included."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make(env_id)
    fast = make_fast_stepper(env)
    if fast is None:
        raise ValueError(f"{env_id}: {unsupported_reason(env)}")
    space = env.action_space
    actions = np.random.default_rng(seed).uniform(space.low, space.high, (steps, *space.shape))

    def run(step) -> float:
        env.reset(seed=seed)
        start = time.perf_counter()
        for a in actions:
            out = step(a)
            if out[2] or out[3]:
                env.reset()
        return steps / (time.perf_counter() - start)

    rates: dict[str, list[float]] = {"gymnasium": [], "fast": []}
    for _ in range(repeats):
        rates["gymnasium"].append(run(env.step))
        rates["fast"].append(run(fast.step))
    env.close()
    result = {name: statistics.median(r) for name, r in rates.items()}
    result["ratio"] = result["fast"] / result["gymnasium"]
    return result


if __name__ == "__main__":
    res = benchmark()
    print(f"Hopper-v4 steps/s (median of 5): gymnasium {res['gymnasium']:.0f}, fast {res['fast']:.0f}, "
          f"ratio {res['ratio']:.2f}x")
