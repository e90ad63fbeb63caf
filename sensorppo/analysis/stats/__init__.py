"""Statistics for evaluation returns: point estimates with bootstrap confidence intervals.

Every function is pure: it takes returns grouped by seed and gives back an :class:`Estimate`. Seeds are
the unit of replication (episodes of one seed share one trained policy and are not independent), so two
families of intervals are offered and labelled:

- *pooled*: episodes of all seeds are pooled and resampled as if independent (what the paper reports;
  too narrow when seeds differ);
- *stratified*: seeds are resampled with replacement, each drawn seed bringing its episodes (a cluster
  bootstrap, as rliable resamples runs); optionally the episodes within each drawn seed are resampled too.

All intervals are percentile bootstrap intervals. One cell's estimates and the resampling live in
:mod:`~sensorppo.analysis.stats.estimates`; retention, the probability of improvement and the area under a
robustness curve in :mod:`~sensorppo.analysis.stats.comparisons`. Tests, p-values and BCa intervals are in
:mod:`sensorppo.analysis.inference`. docs/statistics.md explains the choices.
"""

from sensorppo.analysis.stats.comparisons import (
    area_under_curve,
    auc_stratified_ci,
    mean_retention,
    probability_of_improvement,
    retention,
)
from sensorppo.analysis.stats.estimates import (
    DEFAULT_RESAMPLES,
    STATISTICS,
    TAIL_QUANTILE,
    Estimate,
    ReturnsBySeed,
    StatisticName,
    as_seed_arrays,
    iqm,
    median_ci_pooled,
    point_estimate,
    pooled_bootstrap_ci,
    pooled_replicates,
    replicates_from_draws,
    seed_draws,
    stratified_bootstrap_ci,
)

__all__ = [
    "DEFAULT_RESAMPLES", "STATISTICS", "TAIL_QUANTILE", "Estimate", "ReturnsBySeed", "StatisticName",
    "area_under_curve", "as_seed_arrays", "auc_stratified_ci", "iqm", "mean_retention", "median_ci_pooled",
    "point_estimate", "pooled_bootstrap_ci", "pooled_replicates", "probability_of_improvement",
    "replicates_from_draws", "retention", "seed_draws", "stratified_bootstrap_ci",
]
