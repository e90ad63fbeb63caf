"""The study's claims with either replicate of the `none`-trained seeds 1-4.

The `none` cells' seeds 1-4 exist twice: the originals of the 4-seed study (../study-hopper-200k-4seed/,
trained on an Intel Xeon, no model kept) and the retrained runs of this folder (an AMD EPYC, models kept).
Both are equally valid replicates of the same seeds; this script judges the claims with each, everything
else (seeds 5-8, the `paper` cells) as in this folder, with the folder's analysis plan (analysis.toml:
family, resamples) and the report's machinery.

    python docs/results/study-hopper-200k/replicates.py
"""
import pandas as pd

from sensorppo.analysis import robustness
from sensorppo.analysis.claims import check_claims
from sensorppo.analysis.plan import load_plan
from sensorppo.analysis.report import collect_runs
from sensorppo.analysis.tables import cell_resampler

HERE, ORIGINALS = "docs/results/study-hopper-200k", "docs/results/study-hopper-200k-4seed"
FIRST = {"seeds-1-4", "seeds-1-1", "seeds-2-2", "seeds-3-3", "seeds-4-4"}


def evaluations(records) -> pd.DataFrame:
    df = pd.concat([r.eval for r in records if r.eval is not None], ignore_index=True)
    return robustness.split_sweep(df)[0]


def first_none(records) -> list:
    return [r for r in records if r.failure == "none" and r.name.split("/")[-1] in FIRST]


plan = load_plan(HERE)
here = collect_runs(HERE)
retrained = evaluations(here)
kept = [r for r in here if r not in first_none(here)]
originals = evaluations(kept + first_none(collect_runs(ORIGINALS)))
# Only the conditions both replicates were evaluated under (the originals have none and paper).
originals = originals[originals["eval_failure"].isin(["none", "paper"])]
retrained = retrained[retrained["eval_failure"].isin(["none", "paper"])]
for label, df in (("retrained seeds 1-4 (this folder)", retrained), ("original seeds 1-4 (4-seed study)", originals)):
    claims = check_claims(df, resampler=cell_resampler(df, plan.n_resamples or 2000, 0), plan=plan)
    print(f"== none-trained seeds 1-4: {label}; family: the claim cases judged on none and paper")
    for cl in claims:
        for c in cl.cases:
            e = c.effect
            if e.role == "descriptive" or not pd.notna(e.p):
                continue
            print(f"  {cl.key} {c.name}: {e.estimate:.3f} [{e.low:.3f}, {e.high:.3f}] raw p {e.p:.3g}, "
                  f"adjusted p {e.p_adjusted:.3g}: {e.verdict}")
