"""Retention under paper+hold minus under paper (zeroed), per encoder, for the agents trained under none:
the report's own numbers, whatever path the folder is given by.

The runs are read as the report reads them (run names relative to the folder, so each cell's seed draws,
keyed by its seeds, are the report's), and the contrast is the report's: the median over seeds of each
seed's retention under paper+hold minus under paper (each over that seed's median under none), in the
cells' one bootstrap, with the number of resamples and the family of the folder's analysis.toml. The
verdicts are the report's adjusted ones (tables/hold_vs_zero.csv holds the same rows).

    python docs/results/study-hopper-200k/hold_vs_zero.py [FOLDER]
"""
import sys

import pandas as pd

from sensorppo.analysis import robustness
from sensorppo.analysis.claims import check_claims
from sensorppo.analysis.claims_paired import KEY_HOLD, paired_table
from sensorppo.analysis.plan import load_plan
from sensorppo.analysis.report import REPORT_RESAMPLES, collect_runs
from sensorppo.analysis.tables import cell_resampler

root = sys.argv[1] if len(sys.argv) > 1 else "docs/results/study-hopper-200k"
plan = load_plan(root)
records = collect_runs(root)
df = robustness.split_sweep(pd.concat([r.eval for r in records if r.eval is not None], ignore_index=True))[0]
rs = cell_resampler(df, plan.n_resamples or REPORT_RESAMPLES, 0)
hold = next(c for c in check_claims(df, resampler=rs, plan=plan) if c.key == KEY_HOLD)
table = paired_table(hold, rs)
for r in table[table["condition"] == "paper+hold"].itertuples():
    print(f"{r.encoder}: retention hold {r.retention_condition:.3f}, zero {r.retention_baseline:.3f} (pooled medians); "
          f"per-seed median hold - zero {r.estimate:+.3f} [{r.low:+.3f}, {r.high:+.3f}], raw p {r.p:.3g}, "
          f"adjusted p {r.p_adjusted:.3g}: {r.verdict}; detectable ±{r.detectable:.3f}; seeds hold > zero "
          f"{r.seeds_higher} of {r.n_seeds}; permutation p {r.permutation_p:.3g}; {r.stability}")
