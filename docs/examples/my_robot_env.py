"""A small robot env to copy: a wheeled robot on a plane driving to a beacon (docs/custom-envs.md).

Importing this module registers ``MyRobot-v0`` with gymnasium, so sensorppo can train on it with
``--env-import my_robot_env --env MyRobot-v0`` or ``--env my_robot_env:MyRobot-v0`` (the folder holding
this file on ``PYTHONPATH``). It has what sensorppo needs: a flat ``Box`` observation whose features are
named sensors (:data:`SENSORS`, in observation order, for a failure condition file) and ``Box`` actions.
Constructor keyword arguments (``mass``, ``friction``) can be set with ``--env-kwargs '{"mass": 2.0}'``.

The robot is a point mass: the action is a force in x and y (each in [-1, 1]); the reward is the decrease in
distance to the beacon minus a small effort cost; the episode ends when the robot is within 0.1 of the beacon
(terminated) or after 200 steps (truncated, by gymnasium's TimeLimit).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

ENV_ID = "MyRobot-v0"
SENSORS = ("gps_x", "gps_y", "odom_vx", "odom_vy", "beacon_dx", "beacon_dy")
"""The observation, in order: position (GPS), velocity (wheel odometry), beacon offset (radio beacon)."""
ARENA = 2.0  # the robot and the beacon stay in [-ARENA, ARENA]^2
MAX_SPEED = 2.0
DT = 0.05


class MyRobotEnv(gym.Env):
    """A point-mass robot driving to a beacon; observation :data:`SENSORS`, action a force ``[fx, fy]``."""

    metadata = {"render_modes": []}

    def __init__(self, mass: float = 1.0, friction: float = 0.5):
        if not mass > 0 or not friction >= 0:
            raise ValueError(f"mass must be > 0 and friction >= 0, got mass={mass}, friction={friction}")
        self.mass, self.friction = float(mass), float(friction)
        high = np.array([ARENA, ARENA, MAX_SPEED, MAX_SPEED, 2 * ARENA, 2 * ARENA], dtype=np.float32)
        self.observation_space = gym.spaces.Box(-high, high, dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.pos = np.zeros(2)
        self.vel = np.zeros(2)
        self.beacon = np.zeros(2)

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.pos, self.vel, self.beacon - self.pos]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(-ARENA, ARENA, size=2)
        self.vel = np.zeros(2)
        self.beacon = self.np_random.uniform(-ARENA, ARENA, size=2)
        return self._obs(), {}

    def step(self, action):
        force = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        before = np.linalg.norm(self.beacon - self.pos)
        self.vel = np.clip(self.vel + DT * (force / self.mass - self.friction * self.vel), -MAX_SPEED, MAX_SPEED)
        self.pos = np.clip(self.pos + DT * self.vel, -ARENA, ARENA)
        after = np.linalg.norm(self.beacon - self.pos)
        reward = float(10.0 * (before - after) - 0.01 * np.sum(force**2))
        terminated = bool(after < 0.1)
        return self._obs(), reward + (1.0 if terminated else 0.0), terminated, False, {}


if ENV_ID not in gym.envs.registry:  # importing twice (or reloading) registers once
    gym.register(ENV_ID, entry_point=MyRobotEnv, max_episode_steps=200)
