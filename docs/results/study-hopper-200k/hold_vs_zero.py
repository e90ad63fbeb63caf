"""Retention under paper+hold minus under paper (zero), per encoder, for the none-trained agents: the
paired effect in the report's bootstrap (sensorppo.analysis.tables.paired_retention_difference, the
computation of the report's mask-input table; 2000 resamples, report seed 0)."""
import glob
import sys

import pandas as pd

from sensorppo.analysis.tables import cell_resampler, paired_retention_difference

root = sys.argv[1] if len(sys.argv) > 1 else "docs/results/study-hopper-200k"
files = sorted(glob.glob(f"{root}/Hopper-v4/*/none/seeds-*/eval.csv"))
df = pd.concat([pd.read_csv(f).assign(run=f.rsplit("/", 1)[0]) for f in files], ignore_index=True)
df = df[df["eval_failure"].isin(["none", "paper", "paper+hold"])]
rs = cell_resampler(df, 2000, 0)
for enc in ("mlp", "gru", "transformer"):
    d = paired_retention_difference(rs, df, ("Hopper-v4", enc, "none"), "paper+hold", "paper", "hold - zero")
    e = d.effect
    print(f"{enc}: retention hold {d.retention:.3f}, zero {d.retention_baseline:.3f}; hold - zero {e.estimate:+.3f} "
          f"[{e.low:+.3f}, {e.high:+.3f}] {e.verdict}, detectable ±{e.detectable:.3f}; seeds hold > zero "
          f"{d.seeds_higher} of {d.n_seeds}")
