"""Making one env: ``gymnasium.make`` after the user's imports, with the spaces sensorppo supports checked.

Its own module so that the pipeline and the env workers (processes of their own) both build envs the same
way without importing each other.
"""

from __future__ import annotations

import warnings

import gymnasium as gym

from sensorppo.envs.custom import EnvSpec, make_gym_env


def make_env(env_id: str | EnvSpec) -> gym.Env:
    """``gym.make(env_id)`` with the MuJoCo-v4 deprecation chatter silenced; checks the spaces."""
    # An id, MODULE:ENV_ID, or an EnvSpec with the modules to import and the constructor's kwargs.
    spec, env_id = EnvSpec.of(env_id), str(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = make_gym_env(spec)
    obs_space, act_space = env.observation_space, env.action_space
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        raise ValueError(f"{env_id}: observation space must be a flat Box, got {obs_space}")
    action_space_kind(act_space, env_id)  # a flat Box or Discrete(n), else one clear error
    return env


def action_space_kind(space: gym.Space, env_id: str = "the env") -> str:
    """``box`` for a flat Box action space, ``discrete`` for ``Discrete(n)`` starting at 0; else an error."""
    if isinstance(space, gym.spaces.Box) and len(space.shape) == 1:
        return "box"
    if isinstance(space, gym.spaces.Discrete):
        if int(space.start) != 0:
            raise ValueError(f"{env_id}: a Discrete action space must start at 0, got {space}")
        return "discrete"
    raise ValueError(f"{env_id}: action space must be a flat Box (continuous actions) or Discrete(n), "
                     f"got {space}")


__all__ = ["action_space_kind", "make_env"]
