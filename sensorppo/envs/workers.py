"""The K envs of a pipeline stepped in N worker processes (``--env-workers N``), bit-identical to N = 1.

For simulators slow enough that stepping K envs one after another dominates a run (a physics engine
behind a socket, a rendering sim, anything whose ``step`` takes milliseconds), the K envs (one per seed)
are split into N contiguous groups, each group living in its own process. A pipeline step sends the K
actions to all workers at once, each worker steps its envs exactly as the training process would (the
batched MuJoCo stepper, a FastStepper per env, or ``env.step``) and resets the envs whose episode ended, and
the K results come back in seed order. Everything else (normalization, failure masks, statistics) stays in
the training process, so the numbers are the same bits as with N = 1.

The processes are gymnasium's :class:`~gymnasium.vector.AsyncVectorEnv` (spawned, with its pipes, error
propagation and shutdown); each of its sub-envs is a :class:`EnvGroup`, driven only through
``AsyncVectorEnv.call``: gymnasium's own ``step``/``reset`` carry one env's scalar reward and autoreset on
their own schedule, while a group holds several envs and sensorppo decides when each one resets.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from sensorppo.envs.custom import EnvSpec, allow_spec


def split(k: int, n: int) -> list[range]:
    """``k`` env indices in ``n`` contiguous groups, sizes differing by at most one (the first ones larger)."""
    if not 1 <= n <= k:
        raise ValueError(f"env_workers must be between 1 and the number of seeds ({k}), got {n}")
    size, extra = divmod(k, n)
    starts = np.cumsum([0] + [size + (i < extra) for i in range(n)])
    return [range(int(a), int(b)) for a, b in zip(starts[:-1], starts[1:], strict=True)]


class EnvGroup(gym.Env):
    """The envs ``ids`` of a pipeline, inside one worker process.

    Its spaces are the single env's; gymnasium's ``step``/``reset`` are not used. The envs are made on the
    first call, so the copy ``AsyncVectorEnv`` builds in the training process to read the spaces makes none.
    """

    def __init__(self, env_id: str | EnvSpec, ids: Sequence[int], observation_space: gym.Space,
                 action_space: gym.Space, fast_env: bool = True, batched_env: bool = True):
        self.env_id, self.ids = env_id, list(ids)
        self.observation_space, self.action_space = observation_space, action_space
        self._fast_env, self._batched_env = fast_env, batched_env
        self._envs: list[gym.Env] | None = None

    def _ready(self) -> None:
        if self._envs is not None:
            return
        # Imported here: the worker is a fresh process that needs them only once it makes its envs.
        from sensorppo.envs.batched_mujoco import make_batched_stepper
        from sensorppo.envs.fast_mujoco import make_fast_stepper
        from sensorppo.envs.making import make_env

        allow_spec(self.env_id)  # the training process made this env already: its imports were named there
        self._envs = [make_env(self.env_id) for _ in self.ids]
        # As in the training process: a batch for two or more envs, a FastStepper for one.
        batch = self._fast_env and self._batched_env and len(self._envs) > 1
        self._batched = make_batched_stepper(self._envs) if batch else None
        self._fast = [make_fast_stepper(e) if self._fast_env and self._batched is None else None
                      for e in self._envs]

    def group_reset(self, seeds: dict[int, int | None]) -> dict[int, np.ndarray]:
        """Reset this group's envs among ``seeds`` (pipeline index -> seed or None); their observations."""
        self._ready()
        out = {}
        for i, k in enumerate(self.ids):
            if k in seeds:
                out[k] = self._reset(i, seeds[k])
        return out

    def _reset(self, i: int, seed: int | None) -> np.ndarray:
        if self._batched is not None:
            return self._batched.reset(i, seed)
        return self._envs[i].reset(seed=seed)[0]

    def group_step(self, actions: np.ndarray) -> tuple[np.ndarray, ...]:
        """Step this group's envs with their rows of ``actions [K, ...]``, then reset the ones that ended.

        Returns ``(obs, reward, terminated, truncated, reset_obs)`` for the group's rows; ``reset_obs`` holds
        the first observation of the next episode where one ended (the pipeline resets every ended env right
        after the step, with no seed, so doing it here gives the same observation).
        """
        self._ready()
        mine = actions[self.ids[0]:self.ids[-1] + 1]
        if self._batched is not None:
            obs, reward, term, trunc = self._batched.step(mine)
        else:
            obs = np.empty((len(self.ids), *self.observation_space.shape))
            reward = np.empty(len(self.ids))
            term, trunc = np.zeros(len(self.ids), dtype=bool), np.zeros(len(self.ids), dtype=bool)
            for i, env in enumerate(self._envs):
                fast = self._fast[i]
                out = fast.step(mine[i]) if fast is not None else env.step(mine[i])[:4]
                obs[i], reward[i], term[i], trunc[i] = out
        reset_obs = np.full_like(obs, np.nan, dtype=np.float64)
        for i in np.flatnonzero(term | trunc):
            reset_obs[i] = self._reset(int(i), None)
        return obs, reward, term, trunc, reset_obs

    def group_snapshots(self) -> list[dict[str, Any]]:
        """:func:`~sensorppo.envs.snapshot.snapshot_env` of each env of the group."""
        from sensorppo.envs.snapshot import snapshot_env

        self._ready()
        if self._batched is not None:
            self._batched.sync_envs()
        return [snapshot_env(e) for e in self._envs]

    def group_restore(self, snaps: Sequence[dict[str, Any]]) -> None:
        """Restore this group's envs from the pipeline's K snapshots."""
        from sensorppo.envs.snapshot import restore_env

        self._ready()
        for i, k in enumerate(self.ids):
            restore_env(self._envs[i], snaps[k])
        if self._batched is not None:
            self._batched.load_envs()

    def close(self) -> None:
        for env in self._envs or []:
            env.close()


class WorkerEnvs:
    """K envs in ``n`` worker processes, stepped in one call: the interface the pipeline's batched stepper has.

    ``reset(k, seed)`` / ``step(actions)`` / ``snapshots()`` / ``restore(snaps)`` / ``close()``.
    """

    def __init__(self, env_id: str | EnvSpec, k: int, n: int, observation_space: gym.Space,
                 action_space: gym.Space, fast_env: bool = True, batched_env: bool = True):
        self.k, self.groups = k, split(k, n)
        fns = [functools.partial(EnvGroup, env_id, ids, observation_space, action_space, fast_env, batched_env)
               for ids in self.groups]
        # spawn: the training process holds torch's threads, which a fork would copy in an unknown state.
        self._vec = gym.vector.AsyncVectorEnv(fns, shared_memory=False, context="spawn")
        self._pending: dict[int, np.ndarray] = {}  # reset observations the last step brought back
        self._final: list[dict[str, Any]] | None = None  # the envs' snapshots at close

    def reset(self, k: int, seed: int | None = None) -> np.ndarray:
        """Env ``k``'s first observation: from the last step if it reset there, else a reset now."""
        if seed is None and k in self._pending:
            return self._pending.pop(k)
        self._pending.pop(k, None)
        found = {}
        for part in self._vec.call("group_reset", {k: seed}):
            found |= part
        return found[k]

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(obs, reward, terminated, truncated)`` of all K envs, in seed order."""
        parts = self._vec.call("group_step", np.asarray(actions))
        obs, reward, term, trunc, reset_obs = (np.concatenate(x) for x in zip(*parts, strict=True))
        self._pending = {int(k): reset_obs[k] for k in np.flatnonzero(term | trunc)}
        return obs, reward, term, trunc

    def snapshots(self) -> list[dict[str, Any]]:
        """The K env snapshots, in seed order (taken in the workers)."""
        if self._pending:
            raise RuntimeError("a snapshot between a step and the resets it ended is not supported")
        if self._final is not None:  # closed: the state the envs had then (closed in-process envs keep theirs)
            return self._final
        return [s for part in self._vec.call("group_snapshots") for s in part]

    def restore(self, snaps: Sequence[dict[str, Any]]) -> None:
        """Put the K envs back into the states of ``snaps`` (from :meth:`snapshots` or an in-process run)."""
        if len(snaps) != self.k:
            raise ValueError(f"{len(snaps)} env snapshots for {self.k} envs")
        self._pending = {}
        self._vec.call("group_restore", list(snaps))

    def close(self) -> None:
        """Stop the workers, keeping the envs' last snapshots (a run saves its final model after closing)."""
        if self._final is None and not self._vec.closed:
            try:
                self._final = self.snapshots()
            except Exception:  # a worker that failed has no state to keep; closing must still work
                self._final = None
        self._vec.close()
