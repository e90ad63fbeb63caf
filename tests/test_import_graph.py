"""The package's import graph (read with ``ast``, nothing imported): no cycles, and no import up the floors.

Every import counts, also those inside functions (a lazy import is still a dependency), except those under
``if TYPE_CHECKING:`` (annotations only). ``from pkg import name`` depends on ``pkg.name`` when that is a
module, else on ``pkg``. docs/architecture.md draws the floors.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "sensorppo"

# Lower floors never import higher ones (by module-name prefix). A module of a floor may import its own
# floor and those below.
FLOORS: tuple[tuple[str, ...], ...] = (
    ("sensorppo._moved", "sensorppo.util", "sensorppo.typecheck", "sensorppo.seeds", "sensorppo.signals",
     "sensorppo.torch_support", "sensorppo.devices"),
    ("sensorppo.rundir.layout", "sensorppo.rundir.lock", "sensorppo.rundir.records", "sensorppo.rundir.safe_pickle",
     "sensorppo.rundir.logs"),
    ("sensorppo.nn", "sensorppo.encoders", "sensorppo.ppo", "sensorppo.failure"),
    ("sensorppo.envs",),
)
UPPER = ("sensorppo.config", "sensorppo.train", "sensorppo.checkpoint", "sensorppo.agent", "sensorppo.analysis",
         "sensorppo.grid", "sensorppo.cli", "sensorppo.bound", "sensorppo.deploy", "sensorppo.policy")
"""Modules above every floor listed: none of the floors may import them."""


def module_name(path: Path, package: Path = PACKAGE) -> str:
    parts = list(path.relative_to(package.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(tree: ast.AST):
    """Import nodes, skipping ``if TYPE_CHECKING:`` blocks (annotations only) and ``if __name__ ==
    "__main__":`` blocks (a module run as a script is a command: the top floor)."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, ast.If) and "__name__" in ast.unparse(node.test) and "__main__" in ast.unparse(node.test):
            continue
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            yield from (n for branch in node.orelse for n in _imports(ast.Module([branch], [])))
            continue
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        yield from _imports(node)


def import_graph(package: Path = PACKAGE) -> dict[str, set[str]]:
    """Module -> the package modules it imports."""
    modules = {module_name(p, package): p for p in package.rglob("*.py")}
    edges: dict[str, set[str]] = {m: set() for m in modules}
    for name, path in modules.items():
        here = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        for node in _imports(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                base = node.module or ""
                if node.level:
                    up = here.split(".")[: len(here.split(".")) - node.level + 1]
                    base = ".".join(up + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            for target in targets:
                while target and target not in modules:
                    target = target.rsplit(".", 1)[0] if "." in target else ""
                if target and target != name:
                    edges[name].add(target)
    return edges


def with_package_inits(edges: dict[str, set[str]]) -> dict[str, set[str]]:
    """``edges`` plus what importing runs: ``import a.b.c`` from outside ``a.b`` first runs ``a.b``'s
    ``__init__`` (and ``a``'s), so the importer depends on those packages too. A cycle only through a
    package's ``__init__`` (x imports pkg.sub, pkg/__init__ imports y, y imports x) shows up here."""
    out = {m: set(targets) for m, targets in edges.items()}
    for m, targets in edges.items():
        inside = {".".join(m.split(".")[:i]) for i in range(1, m.count(".") + 2)}  # m and its packages
        for t in targets:
            parts = t.split(".")
            out[m].update(p for p in (".".join(parts[:i]) for i in range(1, len(parts)))
                          if p in edges and p not in inside)
    return out


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan's algorithm, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for root in sorted(edges):
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(edges[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def _floor(module: str) -> int | None:
    for level, prefixes in enumerate(FLOORS):
        if any(module == p or module.startswith(p + ".") for p in prefixes):
            return level
    return None


def upward_imports(edges: dict[str, set[str]]) -> list[str]:
    """``a -> b`` for every import from a floor to a higher floor or to a module above every floor."""
    out = []
    for a, targets in edges.items():
        fa = _floor(a)
        if fa is None:
            continue
        for b in targets:
            fb = _floor(b)
            above = any(b == u or b.startswith(u + ".") for u in UPPER)
            if above or (fb is not None and fb > fa):
                out.append(f"{a} -> {b}")
    return sorted(out)


def test_the_package_has_no_import_cycle():
    assert cycles(import_graph()) == []


def test_no_cycle_runs_through_a_package_init():
    assert cycles(with_package_inits(import_graph())) == []


def test_the_check_sees_a_cycle_through_a_package_init(tmp_path):
    pkg = tmp_path / "sensorppo"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "x.py").write_text("from sensorppo.sub.y import f\n")
    (pkg / "sub" / "__init__.py").write_text("from sensorppo.sub import y\nfrom sensorppo import z\n")
    (pkg / "sub" / "y.py").write_text("def f():\n    pass\n")
    (pkg / "z.py").write_text("import sensorppo.x\n")
    edges = import_graph(pkg)
    assert cycles(edges) == []  # no module imports one that imports it back ...
    assert cycles(with_package_inits(edges)) == [["sensorppo.sub", "sensorppo.x", "sensorppo.z"]]  # ... but runs


def test_no_import_runs_up_the_floors():
    assert upward_imports(import_graph()) == []


def test_the_checks_see_a_cycle_and_an_upward_import(tmp_path):
    pkg = tmp_path / "sensorppo"
    (pkg / "util").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "util" / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from sensorppo import b\n")
    (pkg / "b.py").write_text("def f():\n    from sensorppo.a import x\n")  # a lazy import still counts
    (pkg / "c.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from sensorppo import a\n")
    (pkg / "util" / "low.py").write_text("import sensorppo.config\n")
    (pkg / "config.py").write_text("")
    edges = import_graph(pkg)
    assert cycles(edges) == [["sensorppo.a", "sensorppo.b"]]
    assert "sensorppo.a" not in edges["sensorppo.c"]
    assert upward_imports(edges) == ["sensorppo.util.low -> sensorppo.config"]
