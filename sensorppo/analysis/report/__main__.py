"""``python -m sensorppo.analysis.report DIR [--out DIR] [--n-resamples N] [--seed S]``."""

from sensorppo.analysis.report.build import main

main()
