"""``bench/run_all.py`` (``make bench``): combining results keeps the record of every run.

The benchmarks themselves are not run here (their figures live in ``bench/results``); this
checks the runner's bookkeeping on a temporary results directory.
"""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path
from types import ModuleType

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"


@pytest.fixture
def run_all(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> ModuleType:
    monkeypatch.syspath_prepend(str(BENCH))
    mod = importlib.import_module("run_all")
    monkeypatch.setattr(mod, "RESULTS_DIR", tmp_path)
    monkeypatch.setattr(mod.common, "RESULTS_DIR", tmp_path)
    monkeypatch.setattr(mod.common, "REPO_DIR", tmp_path)
    return mod


def _result(d: Path, name: str, value: float) -> None:
    doc = {"name": name, "machine": {"date": "2026-12-13T00:00:00+00:00"}, "figures": {"row": {"x_us": value}}}
    (d / f"{name}.json").write_text(json.dumps(doc))


def test_combining_without_running_keeps_the_previous_run_records(run_all: ModuleType, tmp_path: Path) -> None:
    _result(tmp_path, "codec", 1.5)
    old = [{"script": "bench_codec.py", "rc": 0, "elapsed_s": 4.2, "date": "d1"},
           {"script": "bench_bus.py", "rc": 0, "elapsed_s": 41.8, "date": "d1"}]
    (tmp_path / "summary.json").write_text(json.dumps({"runs": old}))
    assert run_all.main(["--no-run"]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [r["script"] for r in summary["runs"]] == ["bench_bus.py", "bench_codec.py"]
    assert summary["figures"]["codec"]["row"]["x_us"] == 1.5


def test_a_new_run_replaces_only_its_own_record(run_all: ModuleType) -> None:
    old = [{"script": "bench_bus.py", "rc": 1, "elapsed_s": 40.0}, {"script": "bench_codec.py", "rc": 0, "elapsed_s": 4.0}]
    new = [{"script": "bench_bus.py", "rc": 0, "elapsed_s": 41.0}]
    merged = run_all.merge_runs(old, new)
    assert merged == [new[0], old[1]]


def test_an_unreadable_summary_means_no_previous_runs(run_all: ModuleType, tmp_path: Path) -> None:
    (tmp_path / "summary.json").write_text("{not json")
    assert run_all.previous_runs() == []
    (tmp_path / "summary.json").write_text(json.dumps([1, 2]))
    assert run_all.previous_runs() == []


def teardown_module() -> None:
    sys.modules.pop("run_all", None)
    sys.modules.pop("common", None)
