"""What the docs tell a user to run exists: every launch file named in README.md and docs/ (and
every file in launch/) is there and loads."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

from services.supervisor.launch import load_launch

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md"))]
SHIPPED_TAKE = "launch/data/cmu131-walk.mcap"


def _named_launch_files() -> dict[str, list[str]]:
    named: dict[str, list[str]] = {}
    for doc in DOCS:
        for m in re.finditer(r"(?<![\w/.-])(launch/[\w.-]+\.toml)", doc.read_text()):
            named.setdefault(m.group(1), []).append(str(doc.relative_to(REPO)))
    return named


def _load(rel: str) -> None:
    """Load a launch file; a take that ``make demo`` generates under build/ is replaced by the
    shipped recording (build/ does not exist in a fresh clone)."""
    doc = tomllib.loads((REPO / rel).read_text())
    sets = []
    for name, svc in doc.get("services", {}).items():
        f = svc.get("config", {}).get("file")
        if svc.get("type") == "replay" and isinstance(f, str) and f.startswith("build/") and not (REPO / f).exists():
            sets.append((f"services.{name}.config.file", str(REPO / SHIPPED_TAKE)))
        # A capture service replaying a take (launch/demo.toml: source = "replay").
        p = svc.get("config", {}).get("replay", {}).get("path")
        if svc.get("type") == "capture" and isinstance(p, str) and p.startswith("build/") and not (REPO / p).exists():
            sets.append((f"services.{name}.config.replay.path", str(REPO / SHIPPED_TAKE)))
    load_launch(REPO / rel, sets)


def test_the_docs_name_launch_files() -> None:
    assert "launch/demo.toml" in _named_launch_files()


@pytest.mark.parametrize("rel", sorted(_named_launch_files()))
def test_every_launch_file_named_in_the_docs_exists_and_loads(rel: str) -> None:
    where = ", ".join(sorted(set(_named_launch_files()[rel])))
    assert (REPO / rel).is_file(), f"{rel} is named in {where} but does not exist"
    _load(rel)


@pytest.mark.parametrize("path", sorted(p.name for p in (REPO / "launch").glob("*.toml")))
def test_every_shipped_launch_file_loads(path: str) -> None:
    _load(f"launch/{path}")
