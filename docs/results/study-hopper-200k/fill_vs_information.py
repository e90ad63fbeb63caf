"""What a failed sensor reads, or what it still tells: the none-trained agents under short and long outages.

For each encoder, outage length (``paper``: mean feature outage 1.13 steps; ``slow-recovery``: 33.4 steps) and
fill (``hold``: the last healthy reading; ``sample``: a draw from the feature's normalization statistics, in
distribution but uninformative), the per-seed paired difference of retention against zeroing:
``median(seed, X+fill) / median(seed, none) - median(seed, X) / median(seed, none)``, summarised by the median
over the seeds, with the percentile interval of the seeds' bootstrap (10,000 resamples, report seed 0; the report's
per-seed contrasts, sensorppo.analysis.recipes.SeedRecipe), the paired seed-permutation p, and Holm's
adjustment over the 18 contrasts (these 12 and, per encoder and outage length, hold - sample, the direct test of
"the agents recover under sample as under hold"). Usage: python fill_vs_information.py [STUDY_DIR]
"""
import glob
import sys
from dataclasses import replace

import numpy as np
import pandas as pd

from sensorppo.analysis.effects import ratio
from sensorppo.analysis.inference import holm
from sensorppo.analysis.recipes import SeedRecipe, measure
from sensorppo.analysis.tables import cell_resampler
from sensorppo.analysis.verdicts import ABOVE

ENCODERS = ("mlp", "gru", "transformer")
OUTAGES = ("paper", "slow-recovery")
FILLS = ("hold", "sample")

root = sys.argv[1] if len(sys.argv) > 1 else "docs/results/study-hopper-200k"
files = sorted(glob.glob(f"{root}/Hopper-v4/*/none/seeds-*/eval.csv"))
df = pd.concat([pd.read_csv(f).assign(run=f.rsplit("/", 1)[0]) for f in files], ignore_index=True)
wanted = ["none", *OUTAGES, *(f"{o}+{f}" for o in OUTAGES for f in FILLS)]
df = df[df["eval_failure"].isin(wanted)]
rs = cell_resampler(df, 10_000, 0)  # the report's resamples


def per_seed_retention(v):
    return ratio(v["condition"], v["none"]), ratio(v["baseline"], v["none"])


def per_seed_difference(v):
    x, y = per_seed_retention(v)
    return x - y


def contrast(enc, cond, base, what):
    """The per-seed paired retention difference ``cond - base`` of one encoder's none-trained agents."""
    keys = {"condition": ("Hopper-v4", enc, "none", cond), "baseline": ("Hopper-v4", enc, "none", base),
            "none": ("Hopper-v4", enc, "none", "none")}
    recipe = SeedRecipe(tuple(keys.items()), per_seed_difference, per_seed_retention)
    e = measure(rs, recipe, f"{enc}: {what}", 0.0, ABOVE, digits=3)
    _, d = recipe.per_seed(rs)
    _, values = recipe._values(rs, frozenset())
    ret_c, ret_b = per_seed_retention(values)
    return {"encoder": enc, "effect": e, "d": d, "retention_condition": float(np.median(ret_c)),
            "retention_baseline": float(np.median(ret_b))}


rows = [dict(contrast(enc, f"{o}+{f}", o, f"{o}+{f} - {o}"), outage=o, fill=f)
        for enc in ENCODERS for o in OUTAGES for f in FILLS]
direct = [dict(contrast(enc, f"{o}+hold", f"{o}+sample", f"{o}+hold - {o}+sample"), outage=o)
          for enc in ENCODERS for o in OUTAGES]
adjusted = holm([r["effect"].p for r in rows + direct])  # one family: every contrast below


def cells(r, p_adj):
    e = replace(r["effect"], p_adjusted=float(p_adj))
    perm = e.permutation.p if e.permutation is not None else float("nan")
    holm_p = "<0.001" if p_adj < 0.001 else f"{p_adj:.3f}"
    return (f"{e.estimate:+.2f} [{e.low:+.2f}, {e.high:+.2f}] | {int(np.sum(r['d'] > 0))} of {r['d'].size} | "
            f"{perm:.3f} | {holm_p} | {e.verdict} | ±{e.detectable:.2f} |")


print("| encoder | outages | fill | retention, zero | retention, fill | fill − zero [95% CI] | seeds fill > zero | "
      "permutation p | Holm p | verdict | detectable |")
print("|---|---|---|---|---|---|---|---|---|---|---|")
for r, p_adj in zip(rows, adjusted[: len(rows)], strict=True):
    print(f"| {r['encoder']} | {r['outage']} | {r['fill']} | {r['retention_baseline']:.2f} | "
          f"{r['retention_condition']:.2f} | " + cells(r, p_adj))
print()
print("| encoder | outages | retention, hold | retention, sample | hold − sample [95% CI] | seeds hold > sample | "
      "permutation p | Holm p | verdict | detectable |")
print("|---|---|---|---|---|---|---|---|---|---|")
for r, p_adj in zip(direct, adjusted[len(rows):], strict=True):
    print(f"| {r['encoder']} | {r['outage']} | {r['retention_condition']:.2f} | {r['retention_baseline']:.2f} | "
          + cells(r, p_adj))
print()
print("per seed, in seed order (retention units):")
for r in rows:
    print(f"  {r['encoder']:>11} {r['outage']:>13} {r['fill']:>6} - zero: " + " ".join(f"{x:+.2f}" for x in r["d"]))
for r in direct:
    print(f"  {r['encoder']:>11} {r['outage']:>13} hold - sample: " + " ".join(f"{x:+.2f}" for x in r["d"]))
