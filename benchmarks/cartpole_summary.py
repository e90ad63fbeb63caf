"""Summarize CartPole-v1 evaluations (docs/results/cartpole.md): per-seed numbers and the median with intervals.

    python -m benchmarks.cartpole_summary RUN_DIR [RUN_DIR ...]

For each run's ``eval.csv`` and each evaluated condition it prints the per-seed mean and median returns,
then three summaries of the seeds:

- the median of the per-seed means with the order-statistic interval [min, max] of those means (for 4
  seeds it covers the population median of seed means with probability 1 - 2 * 0.5**4 = 87.5%);
- the median of all pooled episodes with the stratified (seed-cluster) bootstrap 95% interval
  (:func:`sensorppo.analysis.stats.stratified_bootstrap_ci`: seeds are the unit of replication);
- the same median with the paper's pooled-episode bootstrap interval (narrower; labelled).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pandas as pd

from sensorppo.analysis.stats import median_ci_pooled, stratified_bootstrap_ci


def summarize(run_dir: Path) -> list[str]:
    """Lines describing ``run_dir/eval.csv``."""
    df = pd.read_csv(run_dir / "eval.csv")
    lines = []
    for cond, rows in df.groupby("eval_failure", sort=False):
        by_seed = {int(s): g["return"].to_numpy() for s, g in rows.groupby("seed")}
        means = pd.Series({s: r.mean() for s, r in by_seed.items()})
        per_seed = ", ".join(f"seed {s}: mean {r.mean():.1f} / median {pd.Series(r).median():.1f} ({len(r)} ep.)"
                             for s, r in by_seed.items())
        coverage = 1 - 2 * 0.5 ** len(means)
        strat = stratified_bootstrap_ci(list(by_seed.values()), "median")
        pooled = median_ci_pooled(list(by_seed.values()))
        lines += [f"{run_dir} | eval {cond} | {per_seed}",
                  f"  median of seed means {means.median():.1f}, order-statistic interval [{means.min():.1f}, "
                  f"{means.max():.1f}] ({coverage:.1%} for {len(means)} seeds)",
                  f"  pooled-episode median {strat.format()} (stratified bootstrap over seeds, 95%); "
                  f"pooled-episode bootstrap {pooled.format()}"]
    return lines


if __name__ == "__main__":
    for arg in sys.argv[1:]:
        print("\n".join(summarize(Path(arg))))
