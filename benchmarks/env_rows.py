"""The environment-only rows of the throughput benchmark: how fast K envs step, by stepping path.

``benchmarks/throughput.py`` runs each configuration in a fresh interpreter and calls the measurement here.
Paths, cheapest work last:

- ``gym``: ``env.step`` of each of K ``gym.make`` envs (the wrapper chain, the info dict).
- ``fast``: :class:`sensorppo.envs.fast_mujoco.FastStepper` per env (the same numbers, direct ``mujoco``).
- ``batched``: :class:`sensorppo.envs.batched_mujoco.BatchedStepper`, all K envs in one MuJoCo call.
- ``physics``: only ``data.ctrl[:] = a; mj_step(model, data, nstep=frame_skip)`` per env, with the episode
  end read as two floats (torso height and angle) and gymnasium's reset: the floor under every path.

``env-pipeline`` rows put sensorppo's whole ``EnvPipeline`` (normalization, failure masks, episode
bookkeeping) on top of one of the paths (``batched``: the pipeline's default for K >= 2, forced at K = 1,
where the pipeline itself steps a FastStepper; ``per-env``: FastStepper per env; ``gym``). Every row steps
uniform random actions and resets where an episode ends.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

ENV_PATHS = ("physics", "gym", "fast", "batched")
PIPELINE_PATHS = ("batched", "per-env", "gym")
SENSORPPO_ENV_PATHS = ("batched", "per-env")


def plan(env_ids: list[str], seeds: list[int], default_env: str) -> list[dict[str, Any]]:
    """The env-only configurations: each path at each K for each env, then the pipeline on each path."""
    configs: list[dict[str, Any]] = []
    for env_id in env_ids:
        configs += [{"name": f"env/{env_id}/{path}/K{k}", "kind": "env-loop", "env_id": env_id, "path": path,
                     "seeds": k} for path in ENV_PATHS for k in seeds]
        for path in PIPELINE_PATHS:
            for k in seeds:
                # The default env's batched pipeline keeps its historical name (the ratios use it).
                name = f"env-pipeline/K{k}" if (env_id, path) == (default_env, "batched") else \
                    f"env-pipeline/{env_id}/{path}/K{k}"
                configs.append({"name": name, "kind": "env-pipeline", "env_id": env_id, "path": path, "seeds": k})
    return configs


def ratios(env_ids: list[str], k: int, default_env: str) -> list[tuple[str, str, str, float | None]]:
    """(label, numerator, denominator, target) rows comparing the paths, for ``throughput.RATIOS``."""
    out: list[tuple[str, str, str, float | None]] = []
    for env_id in env_ids:
        pipe = f"env-pipeline/K{k}" if env_id == default_env else f"env-pipeline/{env_id}/batched/K{k}"
        gym1 = f"env/{env_id}/gym/K1"
        out += [
            (f"{env_id}: env pipeline K={k} (batched) / raw gymnasium, one env", pipe, gym1, 2.0),
            (f"{env_id}: env pipeline K={k}, batched / per-env FastStepper", pipe,
             f"env-pipeline/{env_id}/per-env/K{k}", None),
            (f"{env_id}: env pipeline K={k}, batched / gymnasium env.step", pipe,
             f"env-pipeline/{env_id}/gym/K{k}", None),
            (f"{env_id}: batched stepper K={k} / gymnasium K={k}", f"env/{env_id}/batched/K{k}",
             f"env/{env_id}/gym/K{k}", None),
            (f"{env_id}: FastStepper K={k} / gymnasium K={k}", f"env/{env_id}/fast/K{k}",
             f"env/{env_id}/gym/K{k}", None),
            (f"{env_id}: physics alone K={k} / gymnasium K={k} (bound on any path)", f"env/{env_id}/physics/K{k}",
             f"env/{env_id}/gym/K{k}", None),
        ]
    return out


def _actions(space: Any, steps: int, k: int, dtype: Any = None) -> Any:
    import numpy as np

    a = np.random.default_rng(0).uniform(space.low, space.high, (steps, k, *space.shape))
    return a.astype(dtype or space.dtype)


def loop_runner(env_id: str, path: str, k: int) -> tuple[Callable[[Any], int], Any, Callable[[], None]]:
    """``(run, action_space, close)``: ``run(actions [T, K, A])`` steps K fresh envs of ``env_id`` along ``path``
    (resetting where an episode ends) and returns the number of episodes that ended."""
    import mujoco

    from sensorppo.envs.batched_mujoco import make_batched_stepper
    from sensorppo.envs.fast_mujoco import make_fast_stepper
    from sensorppo.envs.pipeline import make_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        envs = [make_env(env_id) for _ in range(k)]
    for i, env in enumerate(envs):
        env.reset(seed=1 + i)

    def close() -> None:
        for env in envs:
            env.close()

    if path == "batched":
        stepper = make_batched_stepper(envs)
        for i in range(k):
            stepper.reset(i, seed=1 + i)

        def run(actions: Any) -> int:
            ends = 0
            for a in actions:
                _, _, term, trunc = stepper.step(a)
                for i in (term | trunc).nonzero()[0]:
                    stepper.reset(int(i))
                    ends += 1
            return ends
    elif path in ("gym", "fast"):
        steps_of = [e.step for e in envs] if path == "gym" else [make_fast_stepper(e).step for e in envs]

        def run(actions: Any) -> int:
            ends = 0
            for a in actions:
                for i, step in enumerate(steps_of):
                    out = step(a[i])
                    if out[2] or out[3]:
                        envs[i].reset()
                        ends += 1
            return ends
    elif path == "physics":
        bases = [e.unwrapped for e in envs]
        model_data = [(b.model, b.data) for b in bases]
        frame_skip = bases[0].frame_skip
        unbounded = (-float("inf"), float("inf"))
        planar = hasattr(bases[0], "_healthy_angle_range")  # Hopper, Walker2d: z is qpos[1]; Ant: qpos[2]
        z_at = 1 if planar else 2
        z_low, z_high = getattr(bases[0], "_healthy_z_range", unbounded)
        a_low, a_high = bases[0]._healthy_angle_range if planar else unbounded

        def run(actions: Any) -> int:
            ends = 0
            for a in actions:
                for i, (model, data) in enumerate(model_data):
                    data.ctrl[:] = a[i]
                    mujoco.mj_step(model, data, nstep=frame_skip)
                    qpos = data.qpos
                    if not (z_low < qpos[z_at] < z_high and a_low < qpos[2] < a_high):
                        envs[i].reset()
                        ends += 1
            return ends
    else:
        raise ValueError(f"unknown env path {path!r}; known: {', '.join(ENV_PATHS)}")
    return run, envs[0].action_space, close


def measure_env_loop(c: dict[str, Any], timed_section: Callable) -> dict[str, Any]:
    """K envs of ``c["env_id"]`` stepped along ``c["path"]`` with random actions, reset at episode ends."""
    k, steps = c["seeds"], c["env_steps"]
    run, space, close = loop_runner(c["env_id"], c["path"], k)
    actions = _actions(space, steps, k)
    out: dict[str, Any] = {"params_per_seed": 0}
    with timed_section(out, c.get("profile", False)):
        episodes = run(actions)
    close()
    return out | {"steps": k * steps, "rollout_s": out["wall_s"], "update_s": 0.0, "episodes": episodes}


def use_env_path(pipeline: Any, path: str) -> None:
    """Switch a live ``EnvPipeline`` to stepping ``path`` (``batched``: as built; ``per-env``: a FastStepper
    per env; ``gym``: ``env.step``). Benchmark only: the results are the same bits on every path."""
    from sensorppo.envs.batched_mujoco import make_batched_stepper
    from sensorppo.envs.fast_mujoco import make_fast_stepper

    if path == "batched":
        if getattr(pipeline, "_batched", None) is None:  # K = 1 steps a FastStepper by default: batch it anyway
            pipeline._batched = make_batched_stepper(pipeline.envs)  # the envs hold their state: load it
            if pipeline._batched is None:
                raise ValueError("these envs cannot be batched (unsupported env)")
            pipeline._fast = [None] * len(pipeline.envs)
        return
    if getattr(pipeline, "_batched", None) is not None:
        pipeline._batched.sync_envs()  # the envs' MjData take the state back before stepping on their own
        pipeline._batched = None
    pipeline._fast = [make_fast_stepper(e) if path == "per-env" else None for e in pipeline.envs]


def pipeline_runner(env_id: str, path: str, k: int) -> tuple[Callable[[Any], int], Any, Callable[[], None]]:
    """``(run, pipeline, close)``: ``run(actions [T, K, A])`` steps an ``EnvPipeline`` of K envs (paper failure
    preset) on stepping ``path`` and returns the number of episodes that ended."""
    from sensorppo.envs.pipeline import EnvPipeline
    from sensorppo.failure import resolve_failure

    pipe = EnvPipeline(env_id, list(range(1, k + 1)), resolve_failure("paper"))
    pipe.reset()
    use_env_path(pipe, path)

    def run(actions: Any) -> int:
        return sum(len(pipe.step(a).episodes) for a in actions)

    return run, pipe, pipe.close


def measure_env_pipeline(c: dict[str, Any], timed_section: Callable, default_env: str) -> dict[str, Any]:
    """``EnvPipeline`` with K envs on one stepping path, paper failure preset, uniform random actions."""
    import numpy as np

    k, steps = c["seeds"], c["env_steps"]
    run, pipe, close = pipeline_runner(c.get("env_id", default_env), c.get("path", "batched"), k)
    actions = np.random.default_rng(0).uniform(pipe.act_low, pipe.act_high, size=(steps, k, pipe.act_dim))
    run(actions[:200])  # warm-up
    out: dict[str, Any] = {"params_per_seed": 0}
    with timed_section(out, c.get("profile", False)):
        episodes = run(actions)
    close()
    return out | {"steps": k * steps, "rollout_s": out["wall_s"], "update_s": 0.0, "episodes": episodes}
