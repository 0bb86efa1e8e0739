"""The none_bias sweep's pure parts: parsing a sweep and choosing the point to run."""

from __future__ import annotations

import pytest

from puppetry.design.operating_point import OperatingPoint, choose, parse_biases


def _point(bias: float, acc: float, recall: float, ft: float) -> OperatingPoint:
    return OperatingPoint(none_bias=bias, class_accuracy=acc, recall={"a": recall, "b": recall},
                          false_trigger_pct=ft, rule="fast", rule_class_accuracy=acc, onset_s=0.3,
                          offset_s=0.3)


def test_parse_biases_ranges_include_the_stop_and_lists_are_sorted() -> None:
    assert parse_biases("0:1:0.1") == pytest.approx([i / 10 for i in range(11)])
    assert parse_biases("-0.5:0.5:0.25") == [-0.5, -0.25, 0.0, 0.25, 0.5]
    assert parse_biases(" 0.6, 0, 0.3,0.3 ") == [0.0, 0.3, 0.6]
    for bad in ("", "0:1", "0:1:0.1:2", "nan,0", "0:inf:1", "1:2:-1"):
        with pytest.raises(ValueError, match="none_bias sweep"):
            parse_biases(bad)


def test_choose_best_accuracy_or_best_recall_within_the_false_trigger_bound() -> None:
    pts = [_point(0.0, 80.0, 70.0, 2.0), _point(0.3, 85.0, 80.0, 5.0), _point(0.6, 85.0, 88.0, 9.0),
           _point(1.0, 82.0, 92.0, 20.0)]
    # Unbounded: the best class accuracy; the tie between 0.3 and 0.6 goes to fewer false triggers.
    best = choose(pts)
    assert best is not None and best.none_bias == 0.3
    within = choose(pts, 10.0)
    assert within is not None and within.none_bias == 0.6
    strict = choose(pts, 2.0)
    assert strict is not None and strict.none_bias == 0.0
    assert choose(pts, 1.0) is None
    assert within.cycle_recall == 88.0 and within.to_dict()["cycle_recall"] == 88.0
