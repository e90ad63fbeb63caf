"""Retention under paper+hold minus under paper (zero), per encoder, for the none-trained agents: the
paired effect in the report's bootstrap (sensorppo.analysis.effects; 2000 resamples, report seed 0)."""
import glob
import sys

import pandas as pd

from sensorppo.analysis import effects
from sensorppo.analysis.tables import cell_resampler

root = sys.argv[1] if len(sys.argv) > 1 else "docs/results/study-hopper-200k"
files = sorted(glob.glob(f"{root}/Hopper-v4/*/none/seeds-*/eval.csv"))
df = pd.concat([pd.read_csv(f).assign(run=f.rsplit("/", 1)[0]) for f in files], ignore_index=True)
df = df[df["eval_failure"].isin(["none", "paper", "paper+hold"])]
rs = cell_resampler(df, 2000, 0)
for enc in ("mlp", "gru", "transformer"):
    cells = {c: rs.stat(("Hopper-v4", enc, "none", c)) for c in ("none", "paper", "paper+hold")}
    e = effects.effect(cells, lambda v: effects.ratio(v["paper+hold"], v["none"])
                       - effects.ratio(v["paper"], v["none"]),
                       "hold - zero", 0.0, "above", digits=3)
    med = df[df.encoder == enc].groupby(["run", "seed", "eval_failure"])["return"].median().unstack()
    print(f"{enc}: retention hold {effects.ratio(cells['paper+hold'].point, cells['none'].point):.3f}, zero "
          f"{effects.ratio(cells['paper'].point, cells['none'].point):.3f}; hold - zero {e.estimate:+.3f} "
          f"[{e.low:+.3f}, {e.high:+.3f}] {e.verdict}, detectable ±{e.detectable:.3f}; seeds hold > zero "
          f"{int((med['paper+hold'] > med['paper']).sum())} of {len(med)}")
