"""A slow simulator for the ``--env-workers`` measurements: Pendulum-v1 that sleeps 2 ms in every step.

Importing this module registers ``SleepyPendulum-v0`` (200-step episodes, like Pendulum-v1); the sleep
stands for a simulator whose step takes milliseconds of someone else's time (a socket, a GPU, a
separate physics server), so it leaves the CPU free. ``sleep_s`` changes the sleep.

    sensorppo train --env slow_env:SleepyPendulum-v0 --num-seeds 8 --env-workers 2   # PYTHONPATH=benchmarks
"""

from __future__ import annotations

import time

import gymnasium as gym
from gymnasium.envs.classic_control.pendulum import PendulumEnv


class SleepyPendulum(PendulumEnv):
    """Pendulum-v1 with a ``time.sleep(sleep_s)`` before every step."""

    def __init__(self, sleep_s: float = 0.002, **kwargs):
        super().__init__(**kwargs)
        self.sleep_s = sleep_s

    def step(self, action):
        time.sleep(self.sleep_s)
        return super().step(action)


if "SleepyPendulum-v0" not in gym.registry:
    gym.register("SleepyPendulum-v0", entry_point=f"{__name__}:SleepyPendulum", max_episode_steps=200)
