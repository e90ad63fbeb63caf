"""Builds the report over a tree of run directories: runs, evaluation statistics, retention, figures, claims.

``write_report(root)`` walks every run directory under ``root`` (a directory holding config.json),
reads what each holds (a failed, unfinished or empty run is listed with its state, never fatal; so is
a seed that failed inside a finished run, whose rows are left out of the statistics),
computes the tables with :mod:`sensorppo.analysis.stats`, draws the figures from those tables with
:mod:`sensorppo.analysis.figures`, checks the paper's claims with :mod:`sensorppo.analysis.claims`
(rendered by :mod:`sensorppo.analysis.report.claims`, which also writes the opening ``Scale:`` line), and
writes report.md, a self-contained report.html (:mod:`sensorppo.analysis.report.render`), figures/ and
tables/ (CSV) under ``root``. One seed of one agent found in two run directories is an error.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from sensorppo.analysis import figures, lengths, robustness
from sensorppo.analysis.claims import check_claims
from sensorppo.analysis.claims_encoders import KEY_ENCODERS
from sensorppo.analysis.claims_paired import KEY_HOLD, KEY_MASK, paired_table
from sensorppo.analysis.family import correction
from sensorppo.analysis.names import FULL, is_paper_env
from sensorppo.analysis.plan import load_plan
from sensorppo.analysis.report.claims import claim_sections, claims_table, scale_of
from sensorppo.analysis.report.encoders import encoder_blocks
from sensorppo.analysis.report.lengths import length_sections
from sensorppo.analysis.report.missing import missing_evaluations, summary_line
from sensorppo.analysis.report.paired import paired_blocks
from sensorppo.analysis.report.render import Block, render_html, render_markdown
from sensorppo.analysis.report.retention import figure_table, interval_text, retention_blocks
from sensorppo.analysis.runs import (  # noqa: F401  (the report's reading, re-exported)
    EVAL_COLUMNS,
    FAILED_COLUMNS,
    NUMERIC_COLUMNS,
    RunRecord,
    check_has_runs,
    collect_runs,
    env_label,
    failed_table,
    read_run,
    runs_table,
    training_seconds,
)
from sensorppo.analysis.tables import (
    CELL,
    cell_resampler,
    check_pooling,
    evaluation_summary,
    probability_of_improvement_table,
    retention_table,
)
from sensorppo.rundir import publish
from sensorppo.util import counted, utc_timestamp

REPORT_OUTPUTS = ("tables", "figures", "report.md", "report.html")
"""What the report writes; each is moved into place only once all are written."""
REPORT_RESAMPLES = 2000  # Monte Carlo error of the CI bounds ~1-2% of the CI width (docs/statistics.md)


def write_report(root: Path | str, out_dir: Path | str | None = None, n_resamples: int = REPORT_RESAMPLES,
                 seed: int = 0) -> Path:
    """Write report.md, report.html (self-contained), figures/ and tables/ for the runs under ``root``.

    Returns the path of report.html. ``n_resamples`` and ``seed`` drive every bootstrap (an analysis plan
    in ``root/analysis.toml`` may fix ``n_resamples``, and then it wins). Everything is
    written to a temporary directory first and moved into place at the end, so a report that fails
    half-way leaves the previous one as it was.
    """
    if n_resamples < 1:
        raise ValueError(f"n_resamples must be >= 1, got {n_resamples}")
    check_has_runs(root)
    plan = load_plan(root)  # before any work: a plan that does not parse stops the report
    n_resamples = plan.n_resamples or n_resamples  # a plan fixes its analysis, its resamples included
    target = Path(out_dir) if out_dir is not None else Path(root)
    html = publish(target, REPORT_OUTPUTS, lambda staging: _write_report(Path(root), staging, n_resamples, seed))
    return target / html.name


def curve_metrics(records: Sequence[RunRecord]) -> list[pd.DataFrame]:
    """metrics.csv of the runs drawn as training curves (figures, learning-curve table): in a cell (env,
    encoder, training condition) with a finished run only the finished runs, since a run still training
    ends early and its seeds would leave the median where it stops (a step in the curve that is only the
    seeds changing); in a cell without one, every run, so that a live grid still shows its curves."""
    def cell(r: RunRecord) -> tuple:
        return (r.env, r.encoder, r.failure)

    with_metrics = [r for r in records if r.metrics is not None]
    finished = {cell(r) for r in with_metrics if r.state == "done"}
    return [r.metrics for r in with_metrics if r.state == "done" or cell(r) not in finished]


def _write_report(root: Path, out: Path, n_resamples: int, seed: int) -> Path:
    """:func:`write_report` into the directory ``out``."""
    plan = load_plan(root)  # before any work: a plan that does not parse stops the report
    records = collect_runs(root)
    (out / "tables").mkdir(parents=True, exist_ok=True)
    runs, failed = runs_table(records), failed_table(records)
    evals = [r.eval for r in records if r.eval is not None]
    metrics = curve_metrics(records)
    eval_df = pd.concat(evals, ignore_index=True) if evals else pd.DataFrame(columns=[*EVAL_COLUMNS, "run"])
    check_pooling(eval_df)  # one seed in two run directories would count twice
    eval_df, sweep_df = robustness.split_sweep(eval_df)  # sweep rows have their own curves and AUC
    summary = evaluation_summary(eval_df, n_resamples, seed)
    cells = cell_resampler(eval_df, n_resamples, seed)  # one bootstrap for retention and every claim
    refs = [r.reference for r in records if r.reference is not None]
    reference_df = pd.concat(refs, ignore_index=True) if refs else None
    retention = retention_table(eval_df, resampler=cells, reference_df=reference_df)
    poi = probability_of_improvement_table(eval_df, summary, n_resamples, seed)
    claims = check_claims(eval_df, resampler=cells, plan=plan)  # one family over every judged case
    by_key = {cl.key: cl for cl in claims}
    paired = {key: paired_table(by_key[key], cells) for key in (KEY_MASK, KEY_HOLD)}
    frames = lengths.length_frames(records)
    known = {next(iter(frames)): claims} if len(frames) == 1 and not any(r.evals_at for r in records) else None
    by_length = lengths.claims_by_length(frames, n_resamples, seed, plan, known)
    metrics_df = pd.concat(metrics, ignore_index=True) if metrics else None
    learning = lengths.learning_curves(metrics_df, n_resamples, seed)
    curves = robustness.curve_table(sweep_df, n_resamples, seed, full_df=eval_df)
    auc = robustness.auc_table(sweep_df, n_resamples, seed)
    matrix = robustness.matrix_table(summary)
    for name, table in (("runs", runs), ("failed", failed), ("evaluation", summary), ("retention", retention),
                        ("mask_input", paired[KEY_MASK]), ("hold_vs_zero", paired[KEY_HOLD]), ("poi", poi),
                        ("curves", curves), ("auc", auc), ("fault_matrix", matrix), ("claims", claims_table(claims)),
                        ("claims_by_length", by_length), ("learning_curves", learning)):
        table.to_csv(out / "tables" / f"{name}.csv", index=False)
    figs = _draw_figures(out / "figures", eval_df, summary, retention, metrics, n_resamples, seed)
    if reference_df is not None:
        reference_df.to_csv(out / "tables" / "reference.csv", index=False)
    blocks = _blocks(root, records, runs, failed, summary, retention, paired, poi, claims, figs,
                     f"{correction(claims, plan)}; {n_resamples:,} bootstrap resamples", plan.decisive_seeds)
    blocks.insert(1, Block("p", scale_of(records, eval_df)))  # the Scale line opens every report
    blocks += length_sections(out / "figures", by_length, learning, metrics_df)
    left_out = [r.name for r in records if r.metrics is not None and not any(r.metrics is m for m in metrics)]
    if left_out:
        blocks.append(Block("p", f"The training curves and the learning-curve table leave out "
                                 f"{counted(len(left_out), 'run')} still training beside finished runs of their "
                                 f"cell: {', '.join(left_out)}."))
    traces = robustness.collect_traces([(r.name, r.path) for r in records])
    blocks += [Block(*s) for s in robustness.sections(out / "figures", curves, auc, matrix, traces)]
    (out / "report.md").write_text(render_markdown(blocks, out))
    html = out / "report.html"
    html.write_text(render_html(blocks, title=f"sensorppo report: {root.resolve().name}"))
    return html


def _draw_figures(fig_dir: Path, eval_df, summary, retention, metrics, n_resamples: int,
                  seed: int) -> dict[str, Path | str]:
    """Each figure's PNG path, or the reason it was not drawn. ``n_resamples`` and ``seed`` reach any
    interval a figure computes itself (those in ``summary`` are read, not recomputed)."""
    out: dict[str, Path | str] = {}
    jobs = {
        "training_curves": (lambda p: figures.training_curves_figure(pd.concat(metrics, ignore_index=True),
                                                                     p))
        if metrics else "no metrics.csv with episodes",
        "eval_violins": (lambda p: figures.violin_figure(eval_df, p, summary=summary, n_resamples=n_resamples,
                                                         seed=seed))
        if not eval_df.empty else "no eval.csv",
        "eval_violins_trained_full": (lambda p: figures.violin_figure(eval_df, p, train_failure=FULL,
                                                                      summary=summary, n_resamples=n_resamples,
                                                                      seed=seed))
        if (not eval_df.empty and eval_df[eval_df["train_failure"] == FULL]["eval_failure"].nunique() > 1)
        else "no agents trained under full observability and evaluated under failures",
        "retention": (lambda p: figures.retention_figure(drawn[0], p, ylabel=drawn[1], null=drawn[2]))
        if not isinstance(drawn := figure_table(retention), str) else drawn,
    }
    for name, job in jobs.items():
        if isinstance(job, str):
            out[name] = job
            continue
        try:
            out[name] = job(fig_dir / name)[0]
        except ValueError as exc:  # e.g. metrics without a finished episode
            out[name] = str(exc)
    return out


def _ci(df: pd.DataFrame, est: str, low: str, high: str, digits: int = 1, seeds: str | None = None) -> pd.Series:
    """"est [low, high]" per row; with ``seeds`` (a column of seed counts) a one-seed row gets a note instead
    of its zero-width interval."""
    n = df[seeds].astype(int).to_list() if seeds else [2] * len(df)
    return pd.Series([interval_text(e, lo, hi, k, digits) for e, lo, hi, k in zip(df[est], df[low], df[high], n,
                                                                                   strict=True)], index=df.index,
                     dtype=object)


def _summary_view(summary: pd.DataFrame) -> pd.DataFrame:
    view = summary[CELL].rename(columns={"train_failure": "trained", "eval_failure": "evaluated"})
    view["median [CI] pooled"] = _ci(summary, "median", "median_low", "median_high")
    view["median [CI] stratified"] = _ci(summary, "median", "median_strat_low", "median_strat_high", seeds="n_seeds")
    view["IQM of run scores [CI] (rliable)"] = _ci(summary, "iqm_runs", "iqm_runs_low", "iqm_runs_high",
                                                   seeds="n_seeds")
    view["mean [CI] stratified"] = _ci(summary, "mean", "mean_low", "mean_high", seeds="n_seeds")
    view["seeds"], view["episodes"] = summary["n_seeds"], summary["n_episodes"]
    return view


def _methods(summary: pd.DataFrame) -> str:
    if summary.empty:
        return ""
    r = summary.iloc[0]
    return (f"Methods: pooled = {r['median_method']}; stratified = {r['median_strat_method']} "
            f"(likewise {r['mean_method']}); IQM = {r['iqm_runs_method']} (tables/evaluation.csv also keeps "
            f"the {r['iqm_method']}). See docs/statistics.md.")


def _blocks(root, records, runs, failed, summary, retention, paired, poi, claims, figs, correction_text: str,
            decisive_seeds: int) -> list[Block]:
    states = runs["state"].value_counts().to_dict() if not runs.empty else {}
    n_failed_seeds = sum(len(r.failed_seeds) for r in records)
    seed_note = f"; {counted(n_failed_seeds, 'failed seed')} inside them" if n_failed_seeds else ""
    b: list[Block] = [
        Block("h1", f"sensorppo report: {root}"),
        Block("p", f"Generated {utc_timestamp()}; {counted(len(records), 'run directory', 'run directories')} "
                   f"({', '.join(f'{v} {k}' for k, v in states.items()) or 'none'}{seed_note})."
                   " Full observability = failure condition 'none'; any other condition is partial."),
        Block("h2", "Runs"), Block("table", runs),
        Block("h2", "Failed, unfinished and missing"),
        Block("table", failed) if not failed.empty else Block("p", "Every run is done and evaluated."),
    ]
    if n_failed_seeds:
        b.append(Block("p", "A failed seed's rows in eval.csv and metrics.csv are left out of every statistic "
                            "below."))
    b.append(Block("h2", "Evaluation: trained and evaluated under the same condition"))
    if summary.empty:
        b.append(Block("p", "No eval.csv in any run: run `sensorppo evaluate RUN_DIR` first."))
    else:
        matched = summary["train_failure"] == summary["eval_failure"]
        b += [Block("p", _methods(summary)), Block("table", _summary_view(summary[matched]))]
        b += [Block("h2", "Evaluation: cross conditions (trained under one, evaluated under another)")]
        b.append(Block("table", _summary_view(summary[~matched])) if (~matched).any()
                 else Block("p", "No cross-condition evaluations."))
    b.append(Block("h2", "Retention (partial / full)"))
    missing = missing_evaluations(records)
    if retention.empty and missing.empty:
        b.append(Block("p", "Needs finished runs evaluated under both full and partial observability."))
    if not missing.empty:
        b += [Block("p", summary_line(missing)), Block("table", missing)]
    b += retention_blocks(retention)
    b += paired_blocks(KEY_MASK, paired[KEY_MASK]) + paired_blocks(KEY_HOLD, paired[KEY_HOLD])
    b.append(Block("h2", "Probability of improvement under partial observability"))
    if poi.empty:
        b.append(Block("p", "Needs at least two encoders evaluated under a partial condition."))
    else:
        view = poi[["env", "condition", "best", "other"]].copy()
        view["P(best > other) [CI]"] = [
            f"{e:.2f} (one seed in a cell: no interval)" if min(map(int, n.split(", "))) < 2
            else f"{e:.2f} [{lo:.2f}, {hi:.2f}]" for e, lo, hi, n in zip(poi["estimate"], poi["low"], poi["high"],
                                                                         poi["seeds"], strict=True)]
        view["seeds (best, other)"] = poi["seeds"]
        b += [Block("p", f"best = highest pooled median. Method: {poi['method'].iloc[0]}."),
              Block("table", view)]
    b.append(Block("h2", "The paper's claims on these data"))
    own = {KEY_MASK, KEY_HOLD, KEY_ENCODERS}  # in their own sections (the same family)
    b += [Block(*s) for s in claim_sections([c for c in claims if c.key not in own], correction_text,
                                             decisive_seeds)]
    comparison = encoder_blocks([c for c in claims if c.key == KEY_ENCODERS], summary, decisive_seeds, KEY_ENCODERS)
    if any(not is_paper_env(r.env) for r in records if r.env):  # a study of its own envs: its question first
        at = next(i for i, blk in enumerate(b) if blk.kind == "h2" and blk.content.startswith("Retention"))
        b[at:at] = comparison
    else:
        b += comparison
    b.append(Block("h2", "Figures"))
    captions = {
        "training_curves": "Training curves: median episodic return across seeds (line) and inter-quartile "
                           "range (band), smoothed; columns = training condition.",
        "eval_violins": "Evaluation returns (pooled episodes of all seeds), agents evaluated under the "
                        "condition they were trained in; black: median with its 95% stratified bootstrap "
                        "interval over seeds.",
        "eval_violins_trained_full": "Agents trained under full observability, evaluated under each "
                                     "condition; black: median with its 95% stratified bootstrap interval "
                                     "over seeds.",
        "retention": "Retention, agents trained and evaluated under the partial condition: the ratio of medians "
                     "(partial / full) where the full-observability median is positive, else the normalized "
                     "retention against a random policy (hatched), else (no retention defined anywhere) the "
                     "return loss; error bars: stratified bootstrap over seeds, 95%.",
    }
    for name, value in figs.items():
        b.append(Block("img", value, captions[name]) if isinstance(value, Path)
                 else Block("p", f"{captions[name].split(':')[0]}: not drawn ({value})."))
    return b


def main(argv: Sequence[str] | None = None) -> Path:
    """Command line: ``python -m sensorppo.analysis.report DIR [--out DIR] [--n-resamples N] [--seed S]``."""
    parser = argparse.ArgumentParser(prog="sensorppo report", description=__doc__.splitlines()[0])
    parser.add_argument("root", type=Path, help="directory holding run directories")
    parser.add_argument("--out", type=Path, default=None, help="output directory (default: ROOT)")
    parser.add_argument("--n-resamples", type=int, default=REPORT_RESAMPLES, help="bootstrap resamples")
    parser.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    args = parser.parse_args(argv)
    path = write_report(args.root, args.out, args.n_resamples, args.seed)
    print(path)
    return path
