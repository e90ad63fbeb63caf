"""Modules that moved, still importable under their former names.

``import sensorppo.analysis.report_claims`` (say) gives the module that now lives at
``sensorppo.analysis.report.claims`` — the same module object, so its names, and anything patched on it,
are shared. The table is fixed here: no record or file chooses what is imported. New code imports the new
names (tests/test_import_graph.py checks the package does); docs/architecture.md lists the moves.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
from types import ModuleType

MOVED: dict[str, str] = {
    # the fitter became a subpackage of the failure model
    "sensorppo.failure.fit_cli": "sensorppo.failure.fit.cli",
    "sensorppo.failure.fit_data": "sensorppo.failure.fit.data",
    "sensorppo.failure.fit_em": "sensorppo.failure.fit.em",
    "sensorppo.failure.fit_plot": "sensorppo.failure.fit.plot",
    "sensorppo.failure.fit_report": "sensorppo.failure.fit.report",
    # the report became a subpackage of the analysis (``sensorppo.analysis.report`` is its package)
    "sensorppo.analysis.report_claims": "sensorppo.analysis.report.claims",
    "sensorppo.analysis.report_encoders": "sensorppo.analysis.report.encoders",
    "sensorppo.analysis.report_lengths": "sensorppo.analysis.report.lengths",
    "sensorppo.analysis.report_missing": "sensorppo.analysis.report.missing",
    "sensorppo.analysis.report_paired": "sensorppo.analysis.report.paired",
    "sensorppo.analysis.report_render": "sensorppo.analysis.report.render",
    "sensorppo.analysis.report_retention": "sensorppo.analysis.report.retention",
}
"""Former module name -> where it lives now."""


class _Alias(importlib.abc.Loader):
    """Loads a former name as the module at its new name (imported, or taken from ``sys.modules``)."""

    def __init__(self, target: str):
        self.target = target

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        module = importlib.import_module(self.target)
        self._own_spec = module.__spec__
        return module

    def exec_module(self, module: ModuleType) -> None:
        # Nothing to run: the module was executed under its new name. The import system has just set
        # ``__spec__`` to the alias's spec; the module keeps its own (reload, pickling and -m use it).
        module.__spec__ = self._own_spec


class MovedModuleFinder(importlib.abc.MetaPathFinder):
    """Finds the names in :data:`MOVED` (and nothing else)."""

    def find_spec(self, fullname: str, path=None, target=None) -> importlib.machinery.ModuleSpec | None:
        new = MOVED.get(fullname)
        if new is None:
            return None
        return importlib.machinery.ModuleSpec(fullname, _Alias(new))


def install() -> None:
    """Put the finder on ``sys.meta_path`` once (the package's ``__init__`` calls this)."""
    if not any(isinstance(finder, MovedModuleFinder) for finder in sys.meta_path):
        sys.meta_path.append(MovedModuleFinder())
