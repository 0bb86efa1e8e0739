"""The import boundaries of the tree (issue 15 item 7), so a later change cannot undo them.

Layers, lowest first: ``protocol`` < ``puppetry`` < ``hw`` < ``services`` < ``tools``. A module
may import its own layer and the ones below, never one above, with one exception: the ``puppet``
command line (``services/cli/``) fronts the offline tools as it fronts the services, so it may
import ``tools`` inside a command's function (never at module level, so importing the CLI or a
service pulls in no tool). The pure layers (``protocol``,
``puppetry``) import no sockets, devices or event loops; ``puppetry`` reads no clock, save the
design phase's timings and progress (``puppetry/design/``) and the capture date a performer
file records (``puppetry/performer.py``).
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LAYERS = {"protocol": 0, "puppetry": 1, "hw": 2, "services": 3, "tools": 4}
#: Modules that open sockets, talk to devices or run event loops.
IO_MODULES = {"zmq", "socket", "serial", "dynamixel_sdk", "aiohttp", "asyncio", "cv2", "openni",
              "mediapipe", "selectors", "subprocess", "multiprocessing"}
CLOCK_MODULES = {"time", "datetime"}
#: puppetry modules allowed to read the clock, and why (see the module docstring).
CLOCK_ALLOWED = ("puppetry/design/", "puppetry/performer.py")
#: (importing module's path prefix, higher layer it may import in a function body).
UPWARD_ALLOWED = (("services/cli/", "tools"),)


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(), filename=str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module))
    return out


def _top_level_lines(path: Path) -> set[int]:
    """Lines of the imports a module runs when it is imported (outside any function)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    lines: set[int] = set()

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                continue
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                lines.add(child.lineno)
            visit(child)

    visit(tree)
    return lines


def _modules(pkg: str) -> list[Path]:
    return sorted((REPO / pkg).rglob("*.py")) if (REPO / pkg).is_dir() else []


def test_no_layer_imports_a_higher_one() -> None:
    bad = []
    for pkg, level in LAYERS.items():
        for path in _modules(pkg):
            rel = path.relative_to(REPO).as_posix()
            top_level = _top_level_lines(path)
            for line, mod in _imports(path):
                top = mod.split(".")[0]
                allowed = line not in top_level and any(
                    rel.startswith(prefix) and top == up for prefix, up in UPWARD_ALLOWED
                )
                if top in LAYERS and LAYERS[top] > level and not allowed:
                    bad.append(f"{path.relative_to(REPO)}:{line} imports {mod} ({top} is above {pkg})")
    assert not bad, "imports against the layers:\n" + "\n".join(bad)


def test_pure_layers_import_no_sockets_devices_or_clocks() -> None:
    bad = []
    for pkg in ("protocol", "puppetry"):
        for path in _modules(pkg):
            rel = path.relative_to(REPO).as_posix()
            for line, mod in _imports(path):
                top = mod.split(".")[0]
                if top in IO_MODULES:
                    bad.append(f"{rel}:{line} imports {mod} (I/O in a pure layer)")
                if pkg == "puppetry" and top in CLOCK_MODULES and not rel.startswith(CLOCK_ALLOWED):
                    bad.append(f"{rel}:{line} imports {mod} (a clock in the pure algorithm: take now_ns)")
    assert not bad, "\n".join(bad)


def test_the_check_sees_a_violation(tmp_path: Path) -> None:
    """The walker finds imports in functions and from-imports (what the rules rely on)."""
    p = tmp_path / "m.py"
    p.write_text("def f():\n    import zmq\n    from services.runtime import node\n")
    assert [m for _, m in _imports(p)] == ["zmq", "services.runtime"]
    assert _top_level_lines(p) == set()
    p.write_text("import zmq\ntry:\n    import tools\nexcept ImportError:\n    pass\n")
    assert _top_level_lines(p) == {1, 3}
