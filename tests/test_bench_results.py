"""Benchmark result files are strict JSON: what a dashboard or jq reads."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from bench import common


def test_write_result_writes_non_finite_figures_as_null(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(common, "RESULTS_DIR", tmp_path)
    path = common.write_result("t", {"figures": {"row": {"a": 1.5, "b": math.nan, "c": math.inf}},
                                     "curve": [(0.3, -math.inf), {"x": [math.nan]}]})
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    doc = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))
    assert doc["figures"]["row"] == {"a": 1.5, "b": None, "c": None}
    assert doc["curve"] == [[0.3, None], {"x": [None]}]
