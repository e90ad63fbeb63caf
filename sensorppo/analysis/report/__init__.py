"""The report over a tree of run directories: report.md, a self-contained report.html, figures/ and tables/.

One concern per module: :mod:`~sensorppo.analysis.report.build` reads the runs, computes the tables and
publishes the outputs (``write_report``); :mod:`~.claims` renders the claims table, the Scale line and the
verdict sections; :mod:`~.encoders`, :mod:`~.retention`, :mod:`~.paired` and :mod:`~.lengths` render their
sections; :mod:`~.missing` lists what was not evaluated and the command that would; :mod:`~.render` turns
the blocks into Markdown and HTML. ``python -m sensorppo.analysis.report DIR`` is the command line.
"""

from sensorppo.analysis.report.build import (
    EVAL_COLUMNS,
    FAILED_COLUMNS,
    NUMERIC_COLUMNS,
    REPORT_OUTPUTS,
    REPORT_RESAMPLES,
    RunRecord,
    check_has_runs,
    collect_runs,
    env_label,
    failed_table,
    main,
    read_run,
    runs_table,
    training_seconds,
    write_report,
)

__all__ = [
    "EVAL_COLUMNS", "FAILED_COLUMNS", "NUMERIC_COLUMNS", "REPORT_OUTPUTS", "REPORT_RESAMPLES", "RunRecord",
    "check_has_runs", "collect_runs", "env_label", "failed_table", "main", "read_run", "runs_table",
    "training_seconds", "write_report",
]
