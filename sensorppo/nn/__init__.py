"""Ensemble layers and per-seed dropout; importing them checks the installed torch first."""

from sensorppo.torch_support import check_torch

check_torch()
