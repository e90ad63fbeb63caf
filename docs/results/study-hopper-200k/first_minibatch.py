"""The first minibatch of every update, before any gradient step, per job: how far the update's forward
(training mode: dropout on) already is from the rollout's (dropout off). Reads each job's metrics.csv;
prints one markdown row per job: the medians over seeds of each seed's median over iterations 1-10 and
over the last 20 iterations. Jobs trained before the log-ratio columns existed show them as n/a."""
import glob
import sys

import pandas as pd

root = sys.argv[1] if len(sys.argv) > 1 else "docs/results/study-hopper-200k"
COLUMNS = ("first_clipfrac", "first_approx_kl", "logratio_start_mean", "clipfrac")


def window_median(m: pd.DataFrame, column: str, rows: slice) -> str:
    if column not in m or m[column].isna().all():
        return "n/a"
    per_seed = m.groupby("seed")[column].apply(lambda s: s.iloc[rows].median())
    return f"{per_seed.median():.3g}"


print("| job | dropout | " + " | ".join(f"{c} it 1-10 / last 20" for c in COLUMNS) + " |")
print("|---|---:|" + "---|" * len(COLUMNS))
for path in sorted(glob.glob(f"{root}/Hopper-v4/*/*/seeds-*/metrics.csv")):
    job = path[len(root) + 1:].rsplit("/", 1)[0]
    cfg = pd.read_json(path.replace("metrics.csv", "config.json"), typ="series")
    dropout = cfg["arch"].get("dropout")
    if dropout is None:  # the encoder's default: the paper's 0.1 for the Transformer, 0 for the GRU, none in an MLP
        dropout = {"transformer": "0.1 (default)", "gru": "0 (default)"}.get(cfg["encoder"], "none")
    m = pd.read_csv(path)
    cells = [f"{window_median(m, c, slice(0, 10))} / {window_median(m, c, slice(-20, None))}" for c in COLUMNS]
    print(f"| {job} | {dropout} | " + " | ".join(cells) + " |")
