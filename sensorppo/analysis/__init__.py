"""The analysis tail: evaluation of trained runs, statistics, figures, the report and its claim checks.

Modules: :mod:`~sensorppo.analysis.evaluate` (deterministic evaluation, ``eval.csv``),
:mod:`~sensorppo.analysis.stats` (bootstrap intervals and tests), :mod:`~sensorppo.analysis.names`
(display names, orders and colours, without matplotlib), :mod:`~sensorppo.analysis.figures`,
:mod:`~sensorppo.analysis.report` and :mod:`~sensorppo.analysis.claims`. Nothing is imported here, so
importing one of them (``evaluate`` in a grid job, ``names`` or ``claims`` for tables) never pulls in
matplotlib.
"""
