"""Report over a tree of run directories: runs, evaluation statistics, retention, figures and claims.

``write_report(root)`` walks every run directory under ``root`` (a directory holding config.json),
reads what each holds (a failed, unfinished or empty run is listed with its state, never fatal; so is
a seed that failed inside a finished run, whose rows are left out of the statistics),
computes the tables with :mod:`sensorppo.analysis.stats`, draws the figures from those tables with
:mod:`sensorppo.analysis.figures`, checks the paper's claims with :mod:`sensorppo.analysis.claims`
(rendered by :mod:`sensorppo.analysis.report_claims`, which also writes the opening ``Scale:`` line), and
writes report.md, a self-contained report.html (:mod:`sensorppo.analysis.report_render`), figures/ and
tables/ (CSV) under ``root``. One seed of one agent found in two run directories is an error.
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from sensorppo.analysis import figures, robustness
from sensorppo.analysis.claims import check_claims
from sensorppo.analysis.names import FULL
from sensorppo.analysis.report_claims import claim_sections, claims_table, scale_of
from sensorppo.analysis.report_missing import missing_evaluations, summary_line
from sensorppo.analysis.report_render import Block, render_html, render_markdown
from sensorppo.analysis.tables import (
    CELL,
    MASK_INPUT_METHOD,
    cell_resampler,
    check_pooling,
    evaluation_summary,
    mask_input_table,
    probability_of_improvement_table,
    retention_table,
)
from sensorppo.envs.custom import EnvSpec
from sensorppo.failure.settings import OVERRIDE_NAMES
from sensorppo.rundir import publish, read_table
from sensorppo.runlog import METRIC_COLUMNS
from sensorppo.util import counted, fmt_duration, utc_timestamp

EVAL_COLUMNS = ("env", "encoder", "train_failure", "eval_failure", "seed", "episode", "return")
NUMERIC_COLUMNS = {"eval.csv": ("seed", "episode", "return", "length", "availability"), "metrics.csv": METRIC_COLUMNS}
"""Columns whose every cell must be a number (empty allowed for ``availability``); a file with another
cell leaves its run out of the report, with a note naming file, row and column."""
REPORT_OUTPUTS = ("tables", "figures", "report.md", "report.html")
"""What the report writes; each is moved into place only once all are written."""
FAILURE_OVERRIDES = OVERRIDE_NAMES


@dataclass
class RunRecord:
    """What one run directory holds. ``state`` is status.json's state (done, running, failed), or
    no-status / bad-status / bad-config when that file is missing or unreadable. ``failed_seeds`` maps
    a seed that failed while the others went on to its one-line reason (status.json's "failed_seeds")."""

    path: Path
    name: str
    state: str
    env: str | None = None
    encoder: str | None = None
    failure: str | None = None
    seeds: list[int] = field(default_factory=list)
    total_steps: int | None = None
    global_step: int | None = None
    error: str | None = None
    config: dict[str, Any] | None = None
    metrics: pd.DataFrame | None = None
    eval: pd.DataFrame | None = None
    notes: list[str] = field(default_factory=list)
    failed_seeds: dict[int, str] = field(default_factory=dict)


# ------------------------------------------------------------------------------------------- reading


def check_has_runs(root: Path | str) -> None:
    """Refuse (ValueError, one line) a report root that is not a directory or holds no run directory."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"report root {str(root)!r} is not a directory")
    if not any(root.rglob("config.json")):
        raise ValueError(f"{str(root)!r} holds no run directories (searched recursively): a run directory holds "
                         "config.json and status.json, with metrics.csv and, once evaluated, eval.csv; "
                         "sensorppo train and sensorppo grid write them")


def collect_runs(root: Path | str) -> list[RunRecord]:
    """Every run directory under ``root`` (``root`` itself included), sorted by path."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"report root {str(root)!r} is not a directory")
    records = []
    for dirpath, dirnames, filenames in os.walk(root):
        if "config.json" in filenames:
            records.append(read_run(Path(dirpath), root))
            dirnames[:] = []  # a run's own subdirectories (tb/, checkpoints/) hold no runs
        else:
            dirnames.sort()
    return sorted(records, key=lambda r: r.name)


def read_run(path: Path, root: Path) -> RunRecord:
    """Read one run directory; problems become the record's state and notes."""
    name = str(path.relative_to(root)) if path != root else "."
    try:
        config = json.loads((path / "config.json").read_text())
        if not isinstance(config, dict):
            raise ValueError("config.json does not hold an object")
        seed, num_seeds = int(config.get("seed", 0)), int(config.get("num_seeds", 1))
    except (OSError, ValueError, TypeError) as exc:
        return RunRecord(path, name, "bad-config", error=f"config.json unreadable: {exc}")
    encoder, preset = config.get("encoder"), config.get("preset", "paper")
    # A CleanRL-preset agent is a different agent from the paper's encoder of the same name.
    agent = encoder if preset == "paper" else f"{encoder}-{preset}"
    rec = RunRecord(path, name, "no-status", env=env_label(config), encoder=agent,
                    failure=config.get("failure"), seeds=list(range(seed, seed + num_seeds)),
                    total_steps=config.get("total_steps"), config=config)
    overrides = {k: config[k] for k in FAILURE_OVERRIDES if config.get(k) is not None}
    if overrides:
        rec.notes.append(f"failure preset {rec.failure!r} overridden: {overrides}")
    _read_status(rec)
    metrics = _read_table(rec, "metrics.csv", ("seed", "global_step", "episodic_return"))
    rec.metrics = _drop_failed_seeds(rec, metrics, "metrics.csv")
    if rec.metrics is not None:
        rec.metrics = rec.metrics.assign(env=rec.env, encoder=agent, train_failure=rec.failure, run=name)
    rec.eval = _drop_failed_seeds(rec, _read_table(rec, "eval.csv", EVAL_COLUMNS), "eval.csv")
    if rec.eval is not None:
        rec.eval = rec.eval.assign(env=rec.env, encoder=agent, run=name)
    if rec.state == "bad-data":  # a damaged table: the whole run is left out, not half of it
        rec.metrics = rec.eval = None
    return rec


def env_label(config: dict[str, Any]) -> str | None:
    """The env a run's ``config.json`` names, as the report groups it: the registered id (``MyRobot-v0``
    whether it was named ``my_robot_env:MyRobot-v0`` or imported with ``--env-import``), with its
    ``env_kwargs`` appended when it has any (other kwargs, another env)."""
    env = config.get("env")
    if not isinstance(env, str):
        return env
    label = EnvSpec(env).registered_id
    kwargs = config.get("env_kwargs")
    if isinstance(kwargs, dict) and kwargs:
        label += " " + json.dumps(kwargs, sort_keys=True)
    return label


def _read_status(rec: RunRecord) -> None:
    file = rec.path / "status.json"
    if not file.exists():
        rec.notes.append("no status.json")
        return
    try:
        status = json.loads(file.read_text())
        rec.state = str(status["state"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        rec.state, rec.error = "bad-status", f"status.json unreadable: {exc}"
        return
    rec.global_step, rec.error = status.get("global_step"), status.get("error")
    _read_failed_seeds(rec, status.get("failed_seeds"))


def _read_failed_seeds(rec: RunRecord, value: Any) -> None:
    """Parse status.json's "failed_seeds" ({"seed": "reason"}); a malformed entry becomes a note."""
    if value is None:
        return
    if not isinstance(value, dict):
        rec.notes.append(f"status.json failed_seeds is a {type(value).__name__}, expected an object "
                         '{"seed": "reason"}; ignored')
        return
    for key, reason in value.items():
        try:
            seed = int(key)
        except (TypeError, ValueError):
            rec.notes.append(f"status.json failed_seeds key {key!r} is not a seed number; ignored")
            continue
        lines = str(reason).strip().splitlines()
        rec.failed_seeds[seed] = lines[-1][:160] if lines else "no reason given"
        if rec.seeds and seed not in rec.seeds:
            rec.notes.append(f"failed seed {seed} is not among the run's seeds {rec.seeds}")


def _drop_failed_seeds(rec: RunRecord, df: pd.DataFrame | None, filename: str) -> pd.DataFrame | None:
    """``df`` without the rows of failed seeds: a failed seed's partial results are not evidence."""
    if df is None or not rec.failed_seeds:
        return df
    bad = df["seed"].isin(list(rec.failed_seeds))
    if bad.any():
        rec.notes.append(f"{filename}: left out {int(bad.sum())} rows of failed seeds "
                         f"{sorted(set(df.loc[bad, 'seed'].astype(int)))}")
    kept = df[~bad].reset_index(drop=True)
    if kept.empty:
        rec.notes.append(f"{filename} has no rows of a seed that did not fail")
        return None
    return kept


def _read_table(rec: RunRecord, filename: str, required: Sequence[str]) -> pd.DataFrame | None:
    file = rec.path / filename
    if not file.exists():
        rec.notes.append(f"no {filename}")
        return None
    df, problem = read_table(file, required, NUMERIC_COLUMNS.get(filename, ()), allow_empty=("availability",))
    if problem is not None:
        rec.notes.append(f"left out of the report: {problem}")
        rec.state, rec.error = "bad-data", problem
        return None
    if df.empty:
        rec.notes.append(f"{filename} has no rows")
        return None
    return df


# -------------------------------------------------------------------------------------------- tables


def training_seconds(metrics: pd.DataFrame | None) -> float | None:
    """Wall-clock seconds of the training iterations logged in metrics.csv (all seeds of an iteration
    share one row time; an iteration logged twice, by a run resumed behind its last log line, counts
    once). Time lost to a killed attempt and evaluation time are not in it. None without the column."""
    if metrics is None or "wall_time" not in metrics.columns or "iteration" not in metrics.columns:
        return None
    per_iteration = metrics.drop_duplicates("iteration", keep="last")["wall_time"]
    return float(pd.to_numeric(per_iteration, errors="coerce").sum())


def runs_table(records: Sequence[RunRecord]) -> pd.DataFrame:
    """One row per run directory: what it trains, how far it got, how long its training took (one
    process: K seeds share it), its state and error."""
    rows = []
    for r in records:
        seeds = f"{r.seeds[0]}-{r.seeds[-1]} ({len(r.seeds)})" if r.seeds else ""
        if r.failed_seeds:
            seeds += f"; failed: {', '.join(map(str, sorted(r.failed_seeds)))}"
        steps = f"{r.global_step if r.global_step is not None else '?'} / {r.total_steps or '?'}"
        error = (r.error or "").strip().splitlines()
        rows.append({"run": r.name, "env": r.env, "encoder": r.encoder, "train failure": r.failure,
                     "seeds": seeds, "steps": steps,
                     "training time": "" if (t := training_seconds(r.metrics)) is None else fmt_duration(t),
                     "state": r.state,
                     "error": error[-1][:160] if error else "", "notes": "; ".join(r.notes)})
    return pd.DataFrame(rows)


FAILED_COLUMNS = ["run", "env", "encoder", "train failure", "seeds", "what", "reason"]


def failed_table(records: Sequence[RunRecord]) -> pd.DataFrame:
    """What gives no statistics: runs not done, done runs without an evaluation, and failed seeds."""
    rows = []
    for r in records:
        base = {"run": r.name, "env": r.env, "encoder": r.encoder, "train failure": r.failure}
        error = (r.error or "").strip().splitlines()
        if r.state != "done":
            rows.append({**base, "seeds": "all", "what": f"run {r.state}",
                         "reason": error[-1][:160] if error else "; ".join(r.notes)})
        elif r.eval is None:
            rows.append({**base, "seeds": "all", "what": "not evaluated",
                         "reason": next((n for n in r.notes if "eval.csv" in n), "no eval.csv")})
        for seed, reason in sorted(r.failed_seeds.items()):
            rows.append({**base, "seeds": str(seed), "what": "seed failed", "reason": reason})
    return pd.DataFrame(rows, columns=FAILED_COLUMNS)


REPORT_RESAMPLES = 2000  # Monte Carlo error of the CI bounds ~1-2% of the CI width (docs/statistics.md)


def write_report(root: Path | str, out_dir: Path | str | None = None, n_resamples: int = REPORT_RESAMPLES,
                 seed: int = 0) -> Path:
    """Write report.md, report.html (self-contained), figures/ and tables/ for the runs under ``root``.

    Returns the path of report.html. ``n_resamples`` and ``seed`` drive every bootstrap. Everything is
    written to a temporary directory first and moved into place at the end, so a report that fails
    half-way leaves the previous one as it was.
    """
    if n_resamples < 1:
        raise ValueError(f"n_resamples must be >= 1, got {n_resamples}")
    check_has_runs(root)
    target = Path(out_dir) if out_dir is not None else Path(root)
    html = publish(target, REPORT_OUTPUTS, lambda staging: _write_report(Path(root), staging, n_resamples, seed))
    return target / html.name


def _write_report(root: Path, out: Path, n_resamples: int, seed: int) -> Path:
    """:func:`write_report` into the directory ``out``."""
    records = collect_runs(root)
    (out / "tables").mkdir(parents=True, exist_ok=True)
    runs, failed = runs_table(records), failed_table(records)
    evals = [r.eval for r in records if r.eval is not None]
    metrics = [r.metrics for r in records if r.metrics is not None]
    eval_df = pd.concat(evals, ignore_index=True) if evals else pd.DataFrame(columns=[*EVAL_COLUMNS, "run"])
    check_pooling(eval_df)  # one seed in two run directories would count twice
    eval_df, sweep_df = robustness.split_sweep(eval_df)  # sweep rows have their own curves and AUC
    summary = evaluation_summary(eval_df, n_resamples, seed)
    cells = cell_resampler(eval_df, n_resamples, seed)  # one bootstrap for retention and every claim
    retention = retention_table(eval_df, resampler=cells)
    mask_input = mask_input_table(eval_df, resampler=cells)
    poi = probability_of_improvement_table(eval_df, summary, n_resamples, seed)
    claims = check_claims(eval_df, resampler=cells)
    curves = robustness.curve_table(sweep_df, n_resamples, seed, full_df=eval_df)
    auc = robustness.auc_table(sweep_df, n_resamples, seed)
    matrix = robustness.matrix_table(summary)
    for name, table in (("runs", runs), ("failed", failed), ("evaluation", summary), ("retention", retention),
                        ("mask_input", mask_input), ("poi", poi), ("curves", curves), ("auc", auc),
                        ("fault_matrix", matrix), ("claims", claims_table(claims))):
        table.to_csv(out / "tables" / f"{name}.csv", index=False)
    figs = _draw_figures(out / "figures", eval_df, summary, retention, metrics, n_resamples, seed)
    blocks = _blocks(root, records, runs, failed, summary, retention, mask_input, poi, claims, figs)
    blocks.insert(1, Block("p", scale_of(records, eval_df)))  # the Scale line opens every report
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
        "retention": (lambda p: figures.retention_figure(retention[retention["trained"] == "matched"], p))
        if not retention.empty and (retention["trained"] == "matched").any()
        else "no env x encoder evaluated under both full and partial observability (the Retention section "
             "lists which runs lack which evaluation)",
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


def _mask_input_blocks(table: pd.DataFrame) -> list[Block]:
    """The announced-against-unannounced section, or nothing when no agent was evaluated both ways."""
    if table.empty:
        return []
    view = table[["env", "encoder", "trained", "condition"]].copy()
    view["retention announced"] = table["retention_announced"].map(lambda v: f"{v:.3f}")
    view["retention unannounced"] = table["retention_unannounced"].map(lambda v: f"{v:.3f}")
    view["unannounced − announced [CI]"] = _ci(table, "estimate", "low", "high", 3)
    view["verdict"] = table["verdict"]
    view["detectable"] = table["detectable"].map(lambda v: f"±{v:.3f}")
    view["seeds where hiding helped"] = [f"{k} of {n}" for k, n in zip(table["seeds_hiding_helped"],
                                                                       table["n_seeds"], strict=True)]
    return [Block("h2", "Mask input: failures announced or unannounced"),
            Block("p", "The same agents evaluated under a condition with the mask bits shown and with the bits fed as "
                       "all ones (unannounced: failed features zeroed, the policy told every sensor is healthy). "
                       "Above 0, they do better when told nothing failed: the 0 bits themselves hurt them (for "
                       "agents trained under none, an input never seen in training). Below 0, they use the bits; "
                       f"what they lose is the missing information. Method: {MASK_INPUT_METHOD}."),
            Block("table", view)]


def _ci(df: pd.DataFrame, est: str, low: str, high: str, digits: int = 1) -> pd.Series:
    return df.apply(lambda r: f"{r[est]:.{digits}f} [{r[low]:.{digits}f}, {r[high]:.{digits}f}]", axis=1)


def _summary_view(summary: pd.DataFrame) -> pd.DataFrame:
    view = summary[CELL].rename(columns={"train_failure": "trained", "eval_failure": "evaluated"})
    view["median [CI] pooled"] = _ci(summary, "median", "median_low", "median_high")
    view["median [CI] stratified"] = _ci(summary, "median", "median_strat_low", "median_strat_high")
    view["IQM [CI] stratified"] = _ci(summary, "iqm", "iqm_low", "iqm_high")
    view["mean [CI] stratified"] = _ci(summary, "mean", "mean_low", "mean_high")
    view["seeds"], view["episodes"] = summary["n_seeds"], summary["n_episodes"]
    return view


def _methods(summary: pd.DataFrame) -> str:
    if summary.empty:
        return ""
    r = summary.iloc[0]
    return (f"Methods: pooled = {r['median_method']}; stratified = {r['median_strat_method']} "
            f"(likewise {r['iqm_method']}; {r['mean_method']}). See docs/statistics.md.")


def _blocks(root, records, runs, failed, summary, retention, mask_input, poi, claims, figs) -> list[Block]:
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
    if not retention.empty:
        view = retention[["env", "encoder", "condition", "trained"]].copy()
        view["retention of median [CI]"] = _ci(retention, "estimate", "low", "high", 3)
        view["seeds (partial, full)"] = [f"{p}, {f}" for p, f in zip(retention["n_seeds_partial"],
                                                                   retention["n_seeds_full"], strict=True)]
        b += [Block("p", f"Method: {retention['method'].iloc[0]}. trained = matched: agents trained under "
                         "the partial condition; full: agents trained under full observability."),
              Block("table", view)]
    b += _mask_input_blocks(mask_input)
    b.append(Block("h2", "Probability of improvement under partial observability"))
    if poi.empty:
        b.append(Block("p", "Needs at least two encoders evaluated under a partial condition."))
    else:
        view = poi[["env", "condition", "best", "other"]].copy()
        view["P(best > other) [CI]"] = _ci(poi, "estimate", "low", "high", 2)
        view["seeds (best, other)"] = poi["seeds"]
        b += [Block("p", f"best = highest pooled median. Method: {poi['method'].iloc[0]}."),
              Block("table", view)]
    b.append(Block("h2", "The paper's claims on these data"))
    b += [Block(*s) for s in claim_sections(claims)]
    b.append(Block("h2", "Figures"))
    captions = {
        "training_curves": "Training curves: median episodic return across seeds (line) and inter-quartile "
                           "range (band), smoothed; columns = training condition.",
        "eval_violins": "Evaluation returns (pooled episodes of all seeds), agents evaluated under the "
                        "condition they were trained in; black: pooled median with 95% bootstrap CI.",
        "eval_violins_trained_full": "Agents trained under full observability, evaluated under each "
                                     "condition; black: pooled median with 95% bootstrap CI.",
        "retention": "Retention of the median (partial / full), agents trained and evaluated under the "
                     "partial condition; error bars: stratified bootstrap over seeds, 95%.",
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


if __name__ == "__main__":
    main()
