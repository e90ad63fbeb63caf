"""The Hopper study's Transformer without dropout against the study's 8 seeds with the paper's dropout 0.1.

Reads the committed run directories only (no training): training returns at equal steps, the first
minibatch's PPO ratio, and, where the runs are evaluated, each seed's median under ``none`` and ``paper``
with a rank test (scipy's exact Mann-Whitney U) of the dropout-0 seeds against the dropout-0.1 seeds.

    python docs/results/study-hopper-200k-dropout0/compare.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import pandas as pd
from scipy.stats import mannwhitneyu

HERE = Path(__file__).resolve().parent
STUDY = HERE.parent / "study-hopper-200k"
MARKS = (50_000, 100_000, 150_000, 200_000)
WINDOW = 10_000  # episodes ending in the WINDOW steps before a mark


def _runs() -> dict[str, list[Path]]:
    return {
        "dropout 0.1 (study)": sorted((STUDY / "Hopper-v4/transformer/none").glob("seeds-*")),
        "dropout 0": sorted((HERE / "Hopper-v4/transformer/none").glob("seeds-*")),
    }


def training_table(runs: dict[str, list[Path]]) -> pd.DataFrame:
    """Mean training return per seed of the episodes ending in the window before each mark."""
    rows = []
    for label, dirs in runs.items():
        for run in dirs:
            ep = pd.read_csv(run / "episodes.csv")
            for seed, e in ep.groupby("seed"):
                row = {"dropout": label, "seed": int(seed)}
                for mark in MARKS:
                    w = e[(e.global_step > mark - WINDOW) & (e.global_step <= mark)]
                    reached = e.global_step.max() >= mark - 2048  # the last rollout ends at 198,656
                    row[f"{mark // 1000}k"] = w["return"].mean() if len(w) and reached else None
                rows.append(row)
    return pd.DataFrame(rows)


def ratio_table(runs: dict[str, list[Path]]) -> pd.DataFrame:
    """Median over seeds of each seed's median first-minibatch columns, the last 20 iterations all runs reached."""
    metrics = {label: pd.concat([pd.read_csv(run / "metrics.csv") for run in dirs]) for label, dirs in runs.items()}
    end = min(int(m.iteration.max()) for m in metrics.values())
    rows = []
    for label, m in metrics.items():
        last = m[(m.iteration > end - 20) & (m.iteration <= end)]
        per_seed = last.groupby("seed")[["first_clipfrac", "first_approx_kl", "clipfrac"]].median()
        rows.append({"dropout": label, "iterations": f"{last.iteration.min()}-{last.iteration.max()}",
                     **per_seed.median().to_dict()})
    return pd.DataFrame(rows)


def evaluation_table(runs: dict[str, list[Path]]) -> pd.DataFrame | None:
    """Per-seed medians under none and paper, and retention, for every evaluated seed."""
    frames = []
    for label, dirs in runs.items():
        for run in dirs:
            if (run / "eval.csv").exists():
                ev = pd.read_csv(run / "eval.csv")
                med = ev.groupby(["seed", "eval_failure"])["return"].median().unstack()
                med["dropout"] = label
                frames.append(med.reset_index())
    if not frames:
        return None
    table = pd.concat(frames, ignore_index=True)
    table["retention"] = table["paper"] / table["none"]
    return table[["dropout", "seed", "none", "paper", "retention"]]


def main() -> int:
    runs = _runs()
    if not runs["dropout 0"]:
        print(f"no dropout-0 runs under {HERE}; run the grid in its README first", file=sys.stderr)
        return 1
    pd.set_option("display.width", 160)
    print(f"Training return, mean of episodes ending in the {WINDOW:,} steps before each mark:")
    print(training_table(runs).round(1).to_string(index=False))
    print("\nFirst minibatch before any gradient step, and the update's clip fraction")
    print("(medians over seeds; the last 20 iterations every run reached):")
    print(ratio_table(runs).to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    table = evaluation_table(runs)
    if table is None or not (table.dropout == "dropout 0").any():
        print("\nno evaluations of the dropout-0 runs yet")
        return 0
    print("\nEvaluation, 100 deterministic episodes per seed and condition (per-seed medians):")
    print(table.round(3).to_string(index=False))
    new, old = table[table.dropout == "dropout 0"], table[table.dropout != "dropout 0"]
    for column in ("none", "paper", "retention"):
        test = mannwhitneyu(new[column], old[column], alternative="two-sided", method="exact")
        above = int((new[column].to_numpy()[:, None] > old[column].to_numpy()[None, :]).sum())
        print(f"{column:>9}: dropout-0 seeds above {above} of {len(new) * len(old)} pairs; "
              f"Mann-Whitney U exact two-sided p = {test.pvalue:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
