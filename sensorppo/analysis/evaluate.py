"""``sensorppo evaluate RUN_DIR``: deterministic evaluation under any set of failure conditions.

- Actions are the policy mean; the training normalization statistics are loaded and frozen.
- The encoder's memory is reset at each episode start (through the episode-start flags).
- Evaluation seeds are fixed and distinct from training seeds (:mod:`sensorppo.seeds`): training seed
  ``s`` is evaluated on env seed ``eval_seed + s``, and its k-th evaluation episode draws its failures
  from a stream of its own, keyed by ``(eval_seed, s, k)``, so the k-th episode of every encoder faces
  the same masks however long the earlier episodes lasted (common random numbers).
- Seeds that failed during training (``failed_seeds`` in status.json) are left out.
- Per-episode returns and lengths go to ``RUN_DIR/eval.csv`` (rows of re-evaluated conditions replaced).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from sensorppo.checkpoint import LoadedRun, load_run
from sensorppo.envs.pipeline import EnvPipeline
from sensorppo.failure.settings import parse_condition
from sensorppo.seeds import episode_failure_rng, eval_env_seed
from sensorppo.util import atomic_write

EVAL_COLUMNS = ["env", "encoder", "train_failure", "eval_failure", "seed", "episode", "return", "length"]
DEFAULT_EVAL_FAILURES = ("none", "paper")


def make_eval_pipeline(run: LoadedRun, eval_failure: str, eval_seed: int) -> EnvPipeline:
    """Envs for evaluating ``run`` under ``eval_failure``, with its training statistics frozen."""
    cfg = run.config
    seeds = [eval_env_seed(eval_seed, s) for s in cfg.seeds]
    settings = cfg.failure_settings.under(eval_failure)  # the trained group layout carries over
    params = settings.resolve()

    def episode_rng(k: int, episode: int) -> np.random.Generator:
        return episode_failure_rng(eval_seed, cfg.seeds[k], episode)

    pipe = EnvPipeline(cfg.env, seeds, params, gamma=cfg.gamma, obs_clip=cfg.obs_clip,
                       reward_clip=cfg.reward_clip, append_mask=cfg.mask_appended,
                       failure_start=settings.start, fast_env=cfg.fast_env,
                       episode_failure_rng=episode_rng)
    pipe.obs_rms.load_state_dict(run.obs_rms)
    pipe.frozen = True
    return pipe


def run_episodes(run: LoadedRun, pipe: EnvPipeline, episodes: int, max_steps: int | None = None,
                 skip: set[int] | frozenset[int] = frozenset()) -> list[list[tuple[float, int]]]:
    """Play ``episodes`` deterministic episodes per seed; returns per-seed lists of (return, length).

    Seed indices in ``skip`` (failed in training) act with zeros and their episodes are not counted.
    """
    agent, k = run.agent, pipe.k
    dev = agent.device
    idle = torch.tensor([i in skip for i in range(k)], device=dev)
    agent.eval()
    results: list[list[tuple[float, int]]] = [[] for _ in range(k)]
    obs = torch.as_tensor(pipe.reset(), device=dev)
    start = torch.ones(k, dtype=torch.bool, device=dev)
    state = agent.initial_state(1)
    steps = 0
    with torch.no_grad():
        while min(len(r) for i, r in enumerate(results) if i not in skip) < episodes:
            mean, state = agent.policy_mean(obs.view(1, k, 1, -1), state, start.view(1, k, 1))
            action = mean.view(k, -1).masked_fill(idle.view(k, 1), 0.0)
            res = pipe.step(action.cpu().numpy())
            for i, ret, length in res.episodes:
                if len(results[i]) < episodes:
                    results[i].append((ret, length))
            obs = torch.as_tensor(res.obs, device=dev)
            start = torch.as_tensor(res.done, device=dev)
            steps += 1
            if max_steps is not None and steps >= max_steps:
                break
    return results


def evaluate_run(
    run_dir: str | Path,
    eval_failures: list[str] | None = None,
    episodes: int = 100,
    eval_seed: int = 1_000_000,
    which: str = "final",
    device: str = "cpu",
) -> pd.DataFrame:
    """Evaluate a trained run under each failure condition; writes and returns the tidy eval table.

    ``device`` (cpu, cuda, cuda:N, auto) is where the policy runs; the results do not depend on where the
    run was trained."""
    run_dir = Path(run_dir)
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    conditions = list(eval_failures or DEFAULT_EVAL_FAILURES)
    for name in conditions:
        parse_condition(name)  # rejects unknown presets and modifiers before any work
    run = load_run(run_dir, which, device=device)
    cfg = run.config
    failed = failed_seeds(run_dir)
    skip = {i for i, s in enumerate(cfg.seeds) if s in failed}
    if len(skip) == len(cfg.seeds):
        raise ValueError(f"{run_dir}: every seed failed in training ({failed}); nothing to evaluate")
    rows = []
    for cond in conditions:
        pipe = make_eval_pipeline(run, cond, eval_seed)
        try:
            per_seed = run_episodes(run, pipe, episodes, skip=skip)
        finally:
            pipe.close()
        for i, (seed, eps) in enumerate(zip(cfg.seeds, per_seed, strict=True)):
            if i in skip:
                continue
            for j, (ret, length) in enumerate(eps):
                rows.append({"env": cfg.env, "encoder": cfg.encoder, "train_failure": cfg.failure,
                             "eval_failure": cond, "seed": seed, "episode": j, "return": ret, "length": length})
    table = pd.DataFrame(rows, columns=EVAL_COLUMNS)
    path = run_dir / "eval.csv"
    if path.exists():
        old = pd.read_csv(path)
        table = pd.concat([old[~old.eval_failure.isin(conditions)], table], ignore_index=True)
    atomic_write(path, lambda tmp: table.to_csv(tmp, index=False))
    return table


def failed_seeds(run_dir: str | Path) -> dict[int, str]:
    """Seeds a run froze during training (from ``status.json``), with the reason."""
    path = Path(run_dir) / "status.json"
    if not path.exists():
        return {}
    return {int(s): why for s, why in (json.loads(path.read_text()).get("failed_seeds") or {}).items()}


def summarize(table: pd.DataFrame) -> pd.DataFrame:
    """Median, mean and episode count per (eval condition, seed), for the command line."""
    return (table.groupby(["eval_failure", "seed"])["return"]
            .agg(median="median", mean="mean", episodes="count").reset_index())
