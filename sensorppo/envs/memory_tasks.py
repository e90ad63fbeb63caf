"""Small tasks that need memory, for checking that sequence encoders use history.

``sensorppo/PendulumNoVel-v1``: Pendulum-v1 with the angular velocity removed from the observation
(only cos θ and sin θ remain), so a Markov policy cannot tell which way the pendulum is swinging.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control.pendulum import PendulumEnv

PENDULUM_NO_VEL = "sensorppo/PendulumNoVel-v1"


class PendulumNoVelEnv(PendulumEnv):
    """Pendulum whose observation is (cos θ, sin θ): the velocity must be inferred from history."""

    def __init__(self, render_mode: str | None = None, g: float = 10.0):
        super().__init__(render_mode=render_mode, g=g)
        self.observation_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

    def _get_obs(self) -> np.ndarray:
        theta, _ = self.state
        return np.array([np.cos(theta), np.sin(theta)], dtype=np.float32)


def register_memory_tasks() -> None:
    if PENDULUM_NO_VEL not in gym.envs.registry:
        gym.register(PENDULUM_NO_VEL, entry_point=PendulumNoVelEnv, max_episode_steps=200)
