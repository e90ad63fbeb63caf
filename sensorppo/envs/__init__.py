"""Environments: the batched wrapper pipeline, env snapshots, and small memory tasks."""

from sensorppo.envs.memory_tasks import PENDULUM_NO_VEL, register_memory_tasks

register_memory_tasks()

__all__ = ["PENDULUM_NO_VEL"]
