"""The analysis tail: evaluation of trained runs, statistics, figures, the report and its claim checks.

Modules: :mod:`~sensorppo.analysis.evaluate` (deterministic evaluation, ``eval.csv``),
:mod:`~sensorppo.analysis.conditions` (named conditions, ``+unannounced``, availability sweeps, the
fault-mode matrix), :mod:`~sensorppo.analysis.traces` (one recorded episode per condition, its video),
:mod:`~sensorppo.analysis.stats` (bootstrap intervals and tests), :mod:`~sensorppo.analysis.names`
(display names, orders and colours, without matplotlib), :mod:`~sensorppo.analysis.figures` and
:mod:`~sensorppo.analysis.figures_robustness`, :mod:`~sensorppo.analysis.report` with
:mod:`~sensorppo.analysis.robustness` (its robustness sections) and :mod:`~sensorppo.analysis.claims`.
Nothing is imported here, so importing one of them (``evaluate`` in a grid job, ``names`` or ``claims``
for tables) never pulls in matplotlib.
"""
