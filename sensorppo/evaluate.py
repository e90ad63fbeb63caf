"""``sensorppo evaluate RUN_DIR``: deterministic evaluation under any set of failure conditions.

- Actions are the policy mean; the training normalization statistics are loaded and frozen.
- The encoder's memory is reset at each episode start (through the episode-start flags).
- Evaluation seeds are fixed and distinct from training seeds: training seed ``s`` is evaluated on env
  and failure seed ``eval_seed + s``, whatever the encoder, so two encoders face the same patterns.
- Per-episode returns and lengths go to ``RUN_DIR/eval.csv`` (rows of re-evaluated conditions replaced).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pandas as pd
import torch

from sensorppo.checkpoint import LoadedRun, load_run
from sensorppo.envs.pipeline import EnvPipeline
from sensorppo.failure import get_preset

EVAL_COLUMNS = ["env", "encoder", "train_failure", "eval_failure", "seed", "episode", "return", "length"]
DEFAULT_EVAL_FAILURES = ("none", "paper")


def make_eval_pipeline(run: LoadedRun, eval_failure: str, eval_seed: int) -> EnvPipeline:
    """Envs for evaluating ``run`` under ``eval_failure``, with its training statistics frozen."""
    cfg = run.config
    seeds = [eval_seed + s for s in cfg.seeds]
    params = get_preset(eval_failure)
    if cfg.groups is not None:  # keep the trained group layout when it was overridden
        params = dataclasses.replace(params, groups=cfg.groups)
    pipe = EnvPipeline(cfg.env, seeds, params, gamma=cfg.gamma, obs_clip=cfg.obs_clip,
                       reward_clip=cfg.reward_clip, append_mask=cfg.mask_appended,
                       failure_start=cfg.failure_start, fast_env=cfg.fast_env)
    pipe.obs_rms.load_state_dict(run.obs_rms)
    pipe.frozen = True
    return pipe


def run_episodes(run: LoadedRun, pipe: EnvPipeline, episodes: int, max_steps: int | None = None,
                 ) -> list[list[tuple[float, int]]]:
    """Play ``episodes`` deterministic episodes per seed; returns per-seed lists of (return, length)."""
    agent, k = run.agent, pipe.k
    agent.eval()
    results: list[list[tuple[float, int]]] = [[] for _ in range(k)]
    obs = torch.as_tensor(pipe.reset())
    start = torch.ones(k, dtype=torch.bool)
    state = agent.initial_state(1)
    steps = 0
    with torch.no_grad():
        while min(len(r) for r in results) < episodes:
            mean, state = agent.policy_mean(obs.view(1, k, 1, -1), state, start.view(1, k, 1))
            res = pipe.step(mean.view(k, -1).numpy())
            for i, ret, length in res.episodes:
                if len(results[i]) < episodes:
                    results[i].append((ret, length))
            obs = torch.as_tensor(res.obs)
            start = torch.as_tensor(res.done)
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
) -> pd.DataFrame:
    """Evaluate a trained run under each failure condition; writes and returns the tidy eval table."""
    torch.set_num_threads(1)
    run_dir = Path(run_dir)
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    conditions = list(eval_failures or DEFAULT_EVAL_FAILURES)
    for name in conditions:
        get_preset(name)  # rejects unknown presets before any work
    run = load_run(run_dir, which)
    cfg = run.config
    rows = []
    for cond in conditions:
        pipe = make_eval_pipeline(run, cond, eval_seed)
        try:
            per_seed = run_episodes(run, pipe, episodes)
        finally:
            pipe.close()
        for seed, eps in zip(cfg.seeds, per_seed, strict=True):
            for j, (ret, length) in enumerate(eps):
                rows.append({"env": cfg.env, "encoder": cfg.encoder, "train_failure": cfg.failure,
                             "eval_failure": cond, "seed": seed, "episode": j, "return": ret, "length": length})
    table = pd.DataFrame(rows, columns=EVAL_COLUMNS)
    path = run_dir / "eval.csv"
    if path.exists():
        old = pd.read_csv(path)
        table = pd.concat([old[~old.eval_failure.isin(conditions)], table], ignore_index=True)
    tmp = path.with_name("eval.csv.tmp")
    table.to_csv(tmp, index=False)
    tmp.replace(path)
    return table


def summarize(table: pd.DataFrame) -> pd.DataFrame:
    """Median, mean and episode count per (eval condition, seed), for the command line."""
    return (table.groupby(["eval_failure", "seed"])["return"]
            .agg(median="median", mean="mean", episodes="count").reset_index())
