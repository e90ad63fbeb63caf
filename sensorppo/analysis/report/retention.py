"""The report's robustness section (partial against full observability) for any reward scale.

Each row of :func:`sensorppo.analysis.tables.retention_table` has three measures: the ratio of medians
(partial / full, the paper's), the return loss (full − partial, in return units) and, where the runs were
evaluated with ``--reference random``, the normalized retention (partial − random) / (full − random). The
ratio needs a positive full-observability median; where it is not positive the row says so and the figure
draws the normalized retention, or the return loss without a reference. An estimate or bound that is
undefined is written as such, never as ``nan``; a cell of one seed shows its estimate without an interval.
"""

from __future__ import annotations

import math

import pandas as pd

from sensorppo.analysis.report.render import Block
from sensorppo.analysis.tables import LOSS, LOSS_METHOD, NORMALIZED, NORMALIZED_METHOD, PER_SEED_RETENTION_METHOD

ONE_SEED = "one seed: no interval"


def interval_text(estimate: float, low: float, high: float, n_seeds: int, digits: int = 1,
                  undefined: str = "undefined") -> str:
    """"12.3 [10.1, 14.0]"; with one seed the estimate and a note instead of a zero-width interval; an
    undefined estimate or bound written as such."""
    if not math.isfinite(estimate):
        return undefined
    point = f"{estimate:.{digits}f}"
    if n_seeds < 2:
        return f"{point} ({ONE_SEED})"
    if not (math.isfinite(low) and math.isfinite(high)):
        return f"{point} [interval undefined]"
    return f"{point} [{low:.{digits}f}, {high:.{digits}f}]"


def retention_view(retention: pd.DataFrame) -> pd.DataFrame:
    """The retention table as the report prints it: the three measures, the seeds, what the figure draws
    and why."""
    n = [min(p, f) for p, f in zip(retention["n_seeds_partial"], retention["n_seeds_full"], strict=True)]
    view = retention[["env", "encoder", "condition", "trained"]].copy()
    view["retention of median [CI]"] = [
        interval_text(e, lo, hi, k, 3, "undefined (full median not positive)")
        for e, lo, hi, k in zip(retention["estimate"], retention["low"], retention["high"], n, strict=True)]
    view["return loss (none − partial) [CI]"] = [
        interval_text(e, lo, hi, k) for e, lo, hi, k in zip(retention["loss"], retention["loss_low"],
                                                            retention["loss_high"], n, strict=True)]
    has_ref = retention["reference_median"].notna()
    view["normalized retention [CI]"] = [
        interval_text(e, lo, hi, k, 3, "undefined (full not above random)") if ref else "no reference"
        for e, lo, hi, k, ref in zip(retention["normalized"], retention["normalized_low"],
                                     retention["normalized_high"], n, has_ref, strict=True)]
    view["median of per-seed retentions [CI]"] = [
        "" if not math.isfinite(m) else interval_text(m, lo, hi, k, 3)
        for m, lo, hi, k in zip(retention["per_seed_median"], retention["per_seed_low"], retention["per_seed_high"],
                                n, strict=True)]
    view["seeds (partial, full)"] = [f"{p}, {f}" for p, f in zip(retention["n_seeds_partial"],
                                                               retention["n_seeds_full"], strict=True)]
    view["figure draws"] = retention["measure"]
    view["note"] = retention["note"]
    return view


def undefined_ratio_text(retention: pd.DataFrame) -> str:
    """Why the ratio is undefined where it is, and what stands in for it (empty when it is defined)."""
    bad = retention[~(retention["full_median"] > 0)].drop_duplicates(["env", "encoder"])
    if bad.empty:
        return ""
    cells = ", ".join(f"{r.encoder} on {r.env} ({r.full_median:.1f})" for r in bad.itertuples())
    return ("Where the full-observability median is not positive (" + cells + "), the ratio partial / full is "
            "undefined: a ratio to zero or to a negative return says nothing about the share of return kept (with "
            "negative returns a smaller loss can even give a larger ratio). The return loss (none − partial, in "
            "return units; above 0 = a loss) is defined at any reward scale, and the normalized retention "
            "(partial − random) / (full − random) puts the loss on the ratio's scale (1 = nothing lost, 0 = no "
            "better than a uniform random policy) where the runs were evaluated with `sensorppo evaluate RUN_DIR "
            "--reference random`. The figure draws the ratio where it is defined, else the normalized retention "
            "(hatched), else the return loss.")


def figure_table(retention: pd.DataFrame) -> tuple[pd.DataFrame, str, float] | str:
    """What the retention figure draws from the matched rows: the ratio and normalized retentions on one
    scale, or, when neither is defined anywhere, the return losses; or the reason nothing can be drawn."""
    matched = retention[retention["trained"] == "matched"]
    if matched.empty:
        return ("no env x encoder evaluated under both full and partial observability (the Retention section "
                "lists which runs lack which evaluation)")
    unit = matched[matched["measure"] != LOSS]
    if not unit.empty:
        norm = unit["measure"] == NORMALIZED
        table = unit[["env", "encoder", "condition", "measure"]].assign(
            estimate=unit["estimate"].where(~norm, unit["normalized"]),
            low=unit["low"].where(~norm, unit["normalized_low"]),
            high=unit["high"].where(~norm, unit["normalized_high"]))
        return table, "retention (partial / full; hatched: normalized)", 1.0
    table = matched[["env", "encoder", "condition"]].assign(estimate=matched["loss"], low=matched["loss_low"],
                                                           high=matched["loss_high"], measure=LOSS)
    return table, "return loss (none − partial)", 0.0


def retention_blocks(retention: pd.DataFrame) -> list[Block]:
    """The method paragraph, the explanation of undefined ratios, and the table."""
    if retention.empty:
        return []
    out = [Block("p", f"Method: {retention['method'].iloc[0]}; {LOSS_METHOD}; {NORMALIZED_METHOD}. trained = "
                      "matched: agents trained under the partial condition; full: agents trained under full "
                      "observability. For the latter (the same agents in both cells) the median of per-seed "
                      "retentions is shown beside the ratio of pooled medians, which mixes the seeds' composition "
                      f"with the loss: {PER_SEED_RETENTION_METHOD}. A cell of one seed shows its estimate without "
                      "an interval (an interval over one seed has zero width and says nothing).")]
    text = undefined_ratio_text(retention)
    if text:
        out.append(Block("p", text))
    return [*out, Block("table", retention_view(retention))]


__all__ = ["ONE_SEED", "figure_table", "interval_text", "retention_blocks", "retention_view", "undefined_ratio_text"]
