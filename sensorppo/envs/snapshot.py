"""Save and restore a live gymnasium env mid-episode, so a resumed run continues exactly.

Pickling a gymnasium env rebuilds it from its constructor arguments (``EzPickle``) and loses its state,
so the state is captured explicitly: the full MuJoCo integration state (``mj_getState`` with
``mjSTATE_INTEGRATION``, which includes the solver warm start), the env's ``np_random`` generator, the
``TimeLimit`` step counter, and for non-MuJoCo envs the numpy/scalar attributes of the base env.

A MuJoCo snapshot also holds ``data.xpos`` as the last step left it. ``mj_step`` leaves the derived
fields one substep behind the state, and ``mj_forward`` at restore would recompute them at the state
itself; Ant-v4 reads the torso's ``xpos`` before stepping (its forward reward), so without the stored
copy the first reward after a restore would differ in the last bits. Snapshots that predate the field
restore as before.
"""

from __future__ import annotations

import copy
from typing import Any

import gymnasium as gym
import numpy as np

WRAPPER_STATE = ("_elapsed_steps", "_has_reset")
"""The wrapper attributes a snapshot holds (the TimeLimit step counter, the order-enforcing reset flag)."""


def _data_attribute(base: gym.Env, name: str) -> bool:
    """Whether a snapshot may set ``name``: a data attribute, not a method or property of the env's class."""
    held = getattr(type(base), name, None)
    return (isinstance(name, str) and not name.startswith(("__", "_np_random"))
            and not (callable(held) or isinstance(held, property)))


def _wrappers(env: gym.Env):
    while isinstance(env, gym.Wrapper):
        yield env
        env = env.env


def snapshot_env(env: gym.Env) -> dict[str, Any]:
    """A picklable snapshot of ``env``'s dynamic state."""
    base = env.unwrapped
    snap: dict[str, Any] = {
        "wrappers": [
            {k: copy.deepcopy(v) for k, v in vars(w).items() if k in WRAPPER_STATE}
            for w in _wrappers(env)
        ],
        "np_random": base.np_random.bit_generator.state if base._np_random is not None else None,
    }
    if hasattr(base, "model") and hasattr(base, "data"):
        import mujoco

        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(base.model, spec))
        mujoco.mj_getState(base.model, base.data, state, spec)
        snap["mujoco"] = state
        snap["mujoco_xpos"] = base.data.xpos.copy()
    else:
        snap["attrs"] = {
            k: copy.deepcopy(v)
            for k, v in vars(base).items()
            if isinstance(v, np.ndarray | float | int | bool | tuple) and not k.startswith("_np_random")
        }
    return snap


def restore_env(env: gym.Env, snap: dict[str, Any]) -> None:
    """Put ``env`` back into the state captured by :func:`snapshot_env`."""
    base = env.unwrapped
    for w, attrs in zip(_wrappers(env), snap["wrappers"], strict=False):
        for k, v in attrs.items():
            if k in WRAPPER_STATE:  # a snapshot is data from a file: it sets these counters, nothing else
                setattr(w, k, copy.deepcopy(v))
    if snap["np_random"] is not None:
        rng = np.random.Generator(np.random.PCG64())
        rng.bit_generator.state = snap["np_random"]
        base._np_random = rng
    if "mujoco" in snap:
        import mujoco

        mujoco.mj_setState(base.model, base.data, snap["mujoco"], mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(base.model, base.data)
        if "mujoco_xpos" in snap:
            xpos = np.asarray(snap["mujoco_xpos"])
            if xpos.shape != base.data.xpos.shape or xpos.dtype != np.float64:
                raise ValueError(f"snapshot xpos has shape {xpos.shape} and dtype {xpos.dtype}; this env's is "
                                 f"{base.data.xpos.shape} float64")
            base.data.xpos[:] = xpos  # the derived positions the last step left, read before the next one
    else:
        for k, v in snap["attrs"].items():
            if _data_attribute(base, k):
                setattr(base, k, copy.deepcopy(v))
