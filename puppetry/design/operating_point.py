"""The classifier's operating point: cycle recall against false triggers as ``none_bias`` moves.

Every classifier trained from one designer's takes trades one for the other on a new performer:
a higher ``none_bias`` (the classify service's dial, :meth:`MotionClassifier.set_none_bias`)
recognises more of their cycles and fires on more of their other motion. Which point a show
wants depends on the show (a stray trigger on stage against a late one), and where the curve
lies depends on the performer, so it is measured on a labelled rehearsal recording of them:
:func:`sweep` scores one :class:`OperatingPoint` per bias, :func:`choose` picks one.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from puppetry.classify.model import MAX_NONE_BIAS, MotionClassifier
from puppetry.design.evaluate import Evaluation, Segment, evaluate

IntArray = NDArray[np.int64]
#: Most biases one sweep scores (each is a full pass over the recording).
MAX_POINTS = 201


@dataclass(frozen=True)
class OperatingPoint:
    """The scores of one ``none_bias`` on one labelled recording (raw decision unless named)."""

    none_bias: float
    #: Mean per-class accuracy (%) of the raw decision, None included (the paper's figure).
    class_accuracy: float
    #: Per cycle class, % of its frames given that class.
    recall: dict[str, float]
    #: % of the None frames given a cycle.
    false_trigger_pct: float
    #: The queue rule's mean per-class accuracy (%) and mean onset / offset latency (s).
    rule: str
    rule_class_accuracy: float
    onset_s: float
    offset_s: float

    @property
    def cycle_recall(self) -> float:
        """Mean of :attr:`recall` over the cycles that have frames (%)."""
        v = [x for x in self.recall.values() if math.isfinite(x)]
        return float(np.mean(v)) if v else math.nan

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (non-finite figures as None)."""
        def clean(v: Any) -> Any:
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items()}
            if isinstance(v, float):
                return round(v, 4) if math.isfinite(v) else None
            return v

        return clean({**asdict(self), "cycle_recall": self.cycle_recall})  # type: ignore[no-any-return]


def parse_biases(spec: str) -> list[float]:
    """Biases from ``"START:STOP:STEP"`` (STOP included) or ``"B1,B2,..."``; a ValueError says
    what is wrong (not numbers, a step that never arrives, out of range, too many)."""
    text = spec.strip()
    usage = (f"none_bias sweep {spec!r}: give START:STOP:STEP (e.g. 0:1:0.1) or a comma-separated "
             "list (e.g. 0,0.3,0.6)")

    def num(part: str) -> float:
        try:
            return float(part)
        except ValueError:
            raise ValueError(usage) from None

    if ":" in text:
        parts = [num(p) for p in text.split(":")]
        if len(parts) != 3:
            raise ValueError(usage)
        start, stop, step = parts
        if not all(math.isfinite(p) for p in parts) or step <= 0 or stop < start:
            raise ValueError(f"none_bias sweep {spec!r}: need START <= STOP and a STEP > 0")
        n = math.floor((stop - start) / step + 1e-9) + 1
        if n > MAX_POINTS:
            raise ValueError(f"none_bias sweep {spec!r}: {n} points, at most {MAX_POINTS}")
        values = [round(start + i * step, 10) for i in range(n)]
    else:
        values = [num(p) for p in text.split(",") if p.strip()]
    if not values:
        raise ValueError(f"none_bias sweep {spec!r}: no values")
    if len(values) > MAX_POINTS:
        raise ValueError(f"none_bias sweep {spec!r}: {len(values)} points, at most {MAX_POINTS}")
    bad = [v for v in values if not math.isfinite(v) or abs(v) > MAX_NONE_BIAS]
    if bad:
        raise ValueError(f"none_bias sweep {spec!r}: {bad[0]!r} is outside +-{MAX_NONE_BIAS:g}")
    return sorted(set(values))


def operating_point(ev: Evaluation, none_bias: float, rule: str) -> OperatingPoint:
    """The :class:`OperatingPoint` of one evaluation (``rule`` one of its queue rules)."""
    pct = ev.table_pct("raw")
    diag = np.diag(pct)
    k = len(ev.classes)
    on, off = ev.mean_latency(rule)
    none_ok = float(diag[k])
    return OperatingPoint(
        none_bias=float(none_bias),
        class_accuracy=ev.class_accuracy("raw"),
        recall={c: float(diag[i]) for i, c in enumerate(ev.classes)},
        false_trigger_pct=100.0 - none_ok if math.isfinite(none_ok) else math.nan,
        rule=rule,
        rule_class_accuracy=ev.class_accuracy(rule),
        onset_s=on,
        offset_s=off,
    )


def at_biases(
    classifier: MotionClassifier, biases: Sequence[float], decide: Callable[[MotionClassifier], IntArray],
) -> Iterator[tuple[float, IntArray]]:
    """``(bias, decide(classifier))`` at each bias in turn (the classify service's dial, no
    refit); afterwards, even if the caller stops early, the classifier is at its own bias."""
    own = classifier.none_bias
    try:
        for b in biases:
            classifier.set_none_bias(float(b))
            yield float(b), decide(classifier)
    finally:
        classifier.set_none_bias(own)


def sweep(
    classifier: MotionClassifier,
    positions: NDArray[np.float64],
    segments: Sequence[Segment],
    biases: Sequence[float],
    rule: str = "fast",
    settle_s: float = 0.0,
    decisions: Callable[[MotionClassifier], IntArray] | None = None,
) -> list[OperatingPoint]:
    """One :class:`OperatingPoint` per bias, in order; the classifier is left at its own bias.

    ``decisions(classifier)`` makes a pass's decisions (default: :meth:`MotionClassifier.predict`
    of the calibrated classifier, with the features computed once for every bias).
    """
    fps = float(classifier.settings.fps)
    if decisions is None:
        body = classifier.features.body_coordinates(positions)
        feats = classifier.features.features_of_body(body)

        def decisions(clf: MotionClassifier) -> IntArray:
            return clf.decide(feats, seen=0, body=body)

    return [operating_point(evaluate(classifier, positions, segments, fps=fps, rules=(rule,),
                                     settle_s=settle_s, decisions=dec), b, rule)
            for b, dec in at_biases(classifier, biases, decisions)]


def choose(points: Sequence[OperatingPoint], max_false_pct: float | None = None) -> OperatingPoint | None:
    """The point a show would take: without a bound, the best mean per-class accuracy; with
    ``max_false_pct``, the best cycle recall among the points whose false triggers stay at or
    under it (None when none does). Ties go to fewer false triggers, then the lower bias."""
    if max_false_pct is None:
        pool = [p for p in points if math.isfinite(p.class_accuracy)]
        key = (lambda p: (-p.class_accuracy, p.false_trigger_pct, p.none_bias))
    else:
        pool = [p for p in points if math.isfinite(p.false_trigger_pct) and p.false_trigger_pct <= max_false_pct
                and math.isfinite(p.cycle_recall)]
        key = (lambda p: (-p.cycle_recall, p.false_trigger_pct, p.none_bias))
    return min(pool, key=key) if pool else None
