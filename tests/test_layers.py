"""The import boundaries of the tree (issue 15 item 7), so a later change cannot undo them.

Layers, lowest first: ``protocol`` < ``puppetry`` < ``hw`` < ``services`` < ``tools``. A module
may import its own layer and the ones below, never one above. The pure layers (``protocol``,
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


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(), filename=str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module))
    return out


def _modules(pkg: str) -> list[Path]:
    return sorted((REPO / pkg).rglob("*.py")) if (REPO / pkg).is_dir() else []


def test_no_layer_imports_a_higher_one() -> None:
    bad = []
    for pkg, level in LAYERS.items():
        for path in _modules(pkg):
            for line, mod in _imports(path):
                top = mod.split(".")[0]
                if top in LAYERS and LAYERS[top] > level:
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
