"""The real-people benchmark's operating curves as a picture (tools/viz/real_people.py) and the
script that redraws them from a result file (bench/plot_real_people.py)."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest

from bench import plot_real_people
from tools.viz.real_people import curves_of, own_point, plot_ceiling, plot_operating_curves

SHIPPED = Path(__file__).resolve().parents[1] / "bench" / "results" / "real_people.json"
CEILING = SHIPPED.with_name("real_people_ceiling.json")


def _sweep(acc0: float) -> list[dict[str, float]]:
    return [{"none_bias": b, "class_accuracy_raw": acc0 + 10 * b, "false_trigger_other_pct": 5 + 5 * b}
            for b in (-0.5, 0.0, 0.3, 1.0)]


def _doc() -> dict[str, object]:
    return {"params": {"recipe": "robust", "overrides": {}},
            "sets": {"a": {"pooled": {"none_bias_sweep": _sweep(70)},
                           "enrolment": {"enrolled": {"none_bias_sweep": _sweep(80)}}},
                     "b": {"pooled": {"none_bias_sweep": _sweep(60)}},
                     "no-sweep": {"pooled": {}}}}


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def test_curves_per_set_and_kind() -> None:
    curves = curves_of(_doc())
    assert list(curves) == ["a", "b"]  # a set without a sweep is left out
    assert list(curves["a"]) == ["zero-shot", "enrolled"]
    assert list(curves["b"]) == ["zero-shot"]


def test_one_panel_per_set(tmp_path: Path) -> None:
    w2, h2 = _png_size(plot_operating_curves(_doc(), tmp_path / "two.png"))
    one = {"sets": {"a": _doc()["sets"]["a"]}}  # type: ignore[index]
    w1, h1 = _png_size(plot_operating_curves(one, tmp_path / "one.png"))
    assert h1 == h2 and w2 == pytest.approx(2 * w1, rel=0.02)


def test_a_result_without_a_sweep_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no none_bias sweep"):
        plot_operating_curves({"sets": {"x": {"pooled": {}}}}, tmp_path / "x.png")
    bad = tmp_path / "old.json"
    bad.write_text(json.dumps({"sets": {}}))
    assert plot_real_people.main([str(bad)]) == 1
    assert not bad.with_suffix(".png").exists()
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    assert plot_real_people.main([str(broken)]) == 1


def test_replot_of_the_shipped_result(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "curves.png"
    assert plot_real_people.main([str(SHIPPED), "-o", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    width, _ = _png_size(out)
    assert width > 1000  # three sets side by side


def test_each_curve_rings_the_point_of_its_own_figures() -> None:
    """The ringed point is the sweep row with the classifier's own figures: zero-shot and
    enrolled classifiers may sit at different biases (enrolled_none_bias)."""
    doc = _doc()
    sets = doc["sets"]  # type: ignore[index]
    sets["a"]["pooled"].update(class_accuracy_raw=73.0, false_trigger_other_pct=6.5)  # the 0.3 row
    sets["a"]["enrolment"]["enrolled"].update(class_accuracy_raw=80.0, false_trigger_other_pct=5.0)  # 0
    curves = curves_of(doc)
    assert own_point(curves["a"]["zero-shot"]) == 0.3
    assert own_point(curves["a"]["enrolled"]) == 0.0
    assert own_point(curves["b"]["zero-shot"]) is None  # no own figures reported: nothing ringed
    shipped = curves_of(json.loads(SHIPPED.read_text()))
    for name, kinds in shipped.items():
        assert own_point(kinds["zero-shot"]) == 0.3, name
        assert own_point(kinds["enrolled"]) == 0.0, name


def test_the_ceiling_figure_has_one_panel_per_set_with_curves(tmp_path: Path) -> None:
    doc = json.loads(CEILING.read_text())
    w3, h3 = _png_size(plot_ceiling(doc, tmp_path / "all.png", json.loads(SHIPPED.read_text())))
    one = {"sets": {"utd-arms": doc["sets"]["utd-arms"], "empty": {"curves": []}}}
    w1, h1 = _png_size(plot_ceiling(one, tmp_path / "one.png"))  # a set without curves is left out
    assert h1 == h3 and w3 == pytest.approx(3 * w1, rel=0.02)
    with pytest.raises(ValueError, match="no ceiling curve"):
        plot_ceiling({"sets": {"empty": {"curves": []}}}, tmp_path / "none.png")
