"""Modules that moved keep their former import paths (sensorppo/_moved.py), and the package uses the new ones."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

from sensorppo._moved import MOVED, MovedModuleFinder

PACKAGE = Path(__file__).resolve().parents[1] / "sensorppo"


@pytest.mark.parametrize("old", sorted(MOVED))
def test_a_former_name_gives_the_module_itself(old):
    module = importlib.import_module(old)
    assert module is importlib.import_module(MOVED[old])
    assert module.__name__ == MOVED[old] and module.__spec__.name == MOVED[old]  # its own spec, not the alias's
    assert sys.modules[old] is module
    parent, _, leaf = old.rpartition(".")
    assert getattr(importlib.import_module(parent), leaf) is module  # ``from parent import leaf`` works too


def test_a_former_name_works_in_a_fresh_interpreter_and_a_patch_is_shared():
    code = ("import sensorppo.analysis.report_render as old, sensorppo.analysis.report.render as new; "
            "old.MARK = 1; assert new.MARK == 1; "
            "from sensorppo.failure.fit_em import m_step; from sensorppo.failure.fit.em import m_step as m; "
            "assert m_step is m")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_finder_knows_only_the_table():
    finder = MovedModuleFinder()
    assert finder.find_spec("sensorppo.analysis.report_nothing") is None
    assert finder.find_spec("os") is None
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module("sensorppo.failure.fit_nothing")


def test_the_former_files_are_gone_and_no_module_imports_a_former_name():
    assert not [old for old in MOVED if (PACKAGE.parent / (old.replace(".", "/") + ".py")).exists()]
    found = []
    for path in PACKAGE.rglob("*.py"):
        if path.name == "_moved.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                names = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
            found += [f"{path.relative_to(PACKAGE.parent)}: {n}" for n in names if n in MOVED]
    assert found == []
