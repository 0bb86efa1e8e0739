"""No import circle in the runtime, the registry and the supervisor (issue 15 item 5).

The node contract (:mod:`services.runtime.node`) imports nothing of the runtime above it; the
runner, the entry point, the warm standby and the supervisor build on it in one direction. A
circle (``registry`` -> ``node`` -> ``standby`` -> ``node``, as before the split) makes the
import order matter and hides which module is the base. Every import counts here, also one
inside a function or under ``TYPE_CHECKING``: a lazy import only hides a circle.
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: The modules that must not import each other in a circle (prefixes end with a dot).
CHECKED = ("services.runtime", "services.runtime.", "services.registry", "services.supervisor",
           "services.supervisor.")


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def import_graph(root: Path = REPO, package: str = "services") -> dict[str, set[str]]:
    """Module -> the modules of ``package`` it imports (``from a.b import c`` counts as
    ``a.b.c`` when that is a module, else ``a.b``)."""
    files = {_module_name(p, root): p for p in sorted((root / package).rglob("*.py"))}
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                deps.update(a.name for a in node.names if a.name in files)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                subs = {f"{node.module}.{a.name}" for a in node.names} & files.keys()
                if subs:
                    deps.update(subs)
                if node.module in files and len(subs) < len(node.names):
                    deps.add(node.module)
        deps.discard(name)
        graph[name] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for root, deps in graph.items():
        if root in index:
            continue
        work = [(root, iter(sorted(deps)))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in graph:
                    continue
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        found.append(sorted(comp))
    return found


def _checked(name: str) -> bool:
    return any(name == c or (c.endswith(".") and name.startswith(c)) for c in CHECKED)


def test_no_import_cycle_among_runtime_registry_and_supervisor() -> None:
    graph = import_graph()
    sub = {m: {d for d in deps if _checked(d)} for m, deps in graph.items() if _checked(m)}
    assert "services.runtime.node" in sub and "services.registry" in sub
    found = cycles(sub)
    assert not found, "import circles:\n" + "\n".join(" <-> ".join(c) for c in found)


def test_the_node_contract_imports_nothing_of_the_runtime_above_it() -> None:
    assert not {d for d in import_graph()["services.runtime.node"] if _checked(d)}


def test_the_check_sees_a_circle_also_through_lazy_imports(tmp_path: Path) -> None:
    pkg = tmp_path / "services"
    (pkg / "runtime").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "runtime" / "__init__.py").write_text("")
    (pkg / "registry.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                                     "    from services.runtime.node import Node\n")
    (pkg / "runtime" / "node.py").write_text("def f():\n    from services import registry\n")
    (pkg / "runtime" / "bus.py").write_text("import services.runtime.node\n")
    graph = import_graph(tmp_path)
    assert graph["services.runtime.node"] == {"services.registry"}
    assert graph["services.runtime.bus"] == {"services.runtime.node"}
    assert cycles(graph) == [["services.registry", "services.runtime.node"]]
