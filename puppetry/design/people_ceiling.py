"""The labelled-people ceiling: how far the classifier's features go with many people's data.

A diagnostic, not a recipe. The design phase learns from one designer; on real people
(:mod:`puppetry.design.real_people`) its recall / false-trigger curve stays far under the
targets, and every zero-shot change measured moved along that curve. This module asks whether
the limit is the features or the data. It trains a plain per-frame RBF SVM on the *shipped
feature set* (the default recipe's :class:`~puppetry.classify.features.FeatureSettings`), but
from ``k`` other people's fully labelled sessions: their cycle actions as the cycles and every
other action (and their standing) as None. No augmentation, no gate, no rescue. Each user of
the data set is scored against the ``k`` people after them in the data set's order (wrapping),
so every person is scored once per ``k`` and is never in their own training set.

Protocol (fixed before any score was looked at; not tuned): the user sessions and their labels
are :func:`~puppetry.design.real_people.user_session`'s, scored as the real-people benchmark
scores them (``settle_s``, false triggers on the other actions); every person calibrated on
their own rest take into the body coordinates of the first training person; every
:data:`STRIDE` th labelled frame trained on; ``C`` = :data:`SVM_C`, ``gamma = "scale"``,
balanced class weights; the same none-bias dial as the classify service's
(:func:`~puppetry.classify.model.biased_intercepts`) swept over :data:`BIASES`.

Pure: no files, clocks or devices; the caller loads the data set.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from puppetry.classify.features import NONE, FeatureExtractor, FeatureSettings, body_scale
from puppetry.classify.model import biased_intercepts
from puppetry.classify.svm import SvmDecision
from puppetry.design.classifier import ClassifierConfig
from puppetry.design.evaluate import IGNORE, Evaluation, frame_labels, score_decisions
from puppetry.design.real_people import FPS, SETTLE_S, CycleSet, Dataset, UserSession, user_session

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Every STRIDE-th labelled frame of a training session is a training sample.
STRIDE = 4
#: The SVM's C (the design phase's grid is not used: no designer cross-validation here).
SVM_C = 10.0
#: The none-bias dial's values swept (the classify service's ``none_bias``).
BIASES: tuple[float, ...] = (-1.0, -0.5, -0.25, 0.0, 0.125, 0.25, 0.375, 0.5, 0.625, 0.75, 1.0, 1.5)


@dataclass
class CeilingPoint:
    """One bias of a ceiling curve, pooled over the users."""

    none_bias: float
    evaluation: Evaluation
    #: [none frames of other actions given a cycle, none frames of other actions]
    false_other: list[int]

    @property
    def accuracy(self) -> float:
        """Mean per-class accuracy (%) of the raw decision."""
        return self.evaluation.class_accuracy("raw")

    @property
    def false_trigger_pct(self) -> float:
        """% of the other actions' none frames given a cycle."""
        n, m = self.false_other
        return 100.0 * n / m if m else float("nan")


@dataclass
class CeilingCurve:
    """The operating curve of a classifier trained on ``people`` labelled people."""

    cycle_set: str
    people: int
    points: list[CeilingPoint] = field(default_factory=list)

    def best_within(self, max_false_trigger_pct: float) -> CeilingPoint | None:
        """The point with the best mean per-class accuracy whose false triggers are at most
        ``max_false_trigger_pct`` (None if no point is)."""
        ok = [p for p in self.points if p.false_trigger_pct <= max_false_trigger_pct]
        return max(ok, key=lambda p: p.accuracy) if ok else None

    def summary(self, max_false_trigger_pct: float = 3.0) -> dict[str, Any]:
        """JSON-ready figures: every point and the best within the false-trigger budget."""
        best = self.best_within(max_false_trigger_pct)
        return {
            "cycle_set": self.cycle_set,
            "training_people": self.people,
            "curve": [{"none_bias": p.none_bias, "class_accuracy_raw": round(p.accuracy, 2),
                       "per_class_raw": dict(zip(p.evaluation.labels,
                                                 [round(float(x), 2) for x in np.diag(p.evaluation.table_pct("raw"))])),
                       "false_trigger_other_pct": round(p.false_trigger_pct, 2)} for p in self.points],
            f"best_within_{max_false_trigger_pct:g}_pct": None if best is None else {
                "none_bias": best.none_bias, "class_accuracy_raw": round(best.accuracy, 2),
                "false_trigger_other_pct": round(best.false_trigger_pct, 2)},
        }


def _extractor(settings: FeatureSettings, reference_rest: FloatArray) -> FeatureExtractor:
    """An extractor in the body coordinates of the person whose rest take this is."""
    scale = body_scale(reference_rest)
    probe = FeatureExtractor(settings, scale)
    return FeatureExtractor(settings, scale, probe.rest_pose(reference_rest, scale))


def _labelled(ext: FeatureExtractor, s: UserSession, classes: Sequence[str]) -> tuple[FloatArray, IntArray]:
    """A session's features through its person's own calibration, and its per-frame labels."""
    own = ext.clone()
    own.calibrate(s.rest)
    return own.transform(s.positions), frame_labels(s.segments, s.positions.shape[0], FPS, classes)


def fit_labelled(x: Sequence[FloatArray], y: Sequence[IntArray], stride: int = STRIDE,
                 c: float = SVM_C) -> SvmDecision:
    """A plain RBF SVM (standardized, balanced classes) on labelled frames (ignore frames out)."""
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    xs = [xi[np.flatnonzero(yi != IGNORE)[::stride]] for xi, yi in zip(x, y)]
    ys = [yi[np.flatnonzero(yi != IGNORE)[::stride]] for yi in y]
    xa, ya = np.concatenate(xs), np.concatenate(ys)
    if np.unique(ya).size < 2:
        raise ValueError("fit_labelled: the training frames hold fewer than two classes")
    scaler = StandardScaler().fit(xa)
    svc = SVC(C=c, gamma="scale", class_weight="balanced").fit(scaler.transform(xa), ya)
    return SvmDecision.from_sklearn(svc, np.asarray(scaler.mean_), np.asarray(scaler.scale_))


def votes_at_bias(svm: SvmDecision, dec: FloatArray, bias: float) -> IntArray:
    """The labels the one-vs-one vote gives pair decisions ``dec`` (T, pairs) at ``bias``."""
    shifted = dec - svm.intercept + biased_intercepts(svm.intercept, svm.classes, bias)
    return np.asarray(svm.classes)[svm.vote_index(shifted)].astype(np.int64)


def ceiling_curve(
    ds: Dataset,
    cset: CycleSet,
    people: int,
    config: ClassifierConfig | None = None,
    biases: Sequence[float] = BIASES,
    stride: int = STRIDE,
    c: float = SVM_C,
    progress: Callable[[str], None] | None = None,
) -> CeilingCurve:
    """Every person of ``ds`` scored against a plain SVM trained on the ``people`` persons after
    them (module docstring), at every bias; ``config`` gives the feature set (default: the
    shipped recipe's)."""
    persons = ds.people
    if not 1 <= people < len(persons):
        raise ValueError(f"ceiling_curve: training people must be 1..{len(persons) - 1} "
                         f"({ds.name} has {len(persons)} people), got {people}")
    cfg = config if config is not None else ClassifierConfig()
    settings = FeatureSettings.from_config(cfg, FPS)
    classes = list(dict.fromkeys(cset.cycles.values()))
    sessions = {p: user_session(ds, cset, p) for p in persons}
    pooled: dict[float, tuple[Evaluation | None, list[int]]] = {float(b): (None, [0, 0]) for b in biases}
    for i, user in enumerate(persons):
        train = [persons[(i + 1 + j) % len(persons)] for j in range(people)]
        ext = _extractor(settings, sessions[train[0]].rest)
        data = [_labelled(ext, sessions[p], classes) for p in train]
        svm = fit_labelled([d[0] for d in data], [d[1] for d in data], stride, c)
        s = sessions[user]
        x, true = _labelled(ext, s, classes)
        dec = np.atleast_2d(svm.decision_function(x))
        other = np.array([a not in cset.cycles for a in s.actions]) & (true == NONE)
        for b, (ev0, ft) in pooled.items():
            d = votes_at_bias(svm, dec, b)
            ev = score_decisions(classes, d, s.segments, FPS, rules=(), settle_s=SETTLE_S)
            pooled[b] = (ev if ev0 is None else ev0.merged(ev),
                         [ft[0] + int(np.sum(d[other] != NONE)), ft[1] + int(other.sum())])
        if progress is not None:
            progress(f"{cset.name}: {people} people -> {user}")
    curve = CeilingCurve(cset.name, people)
    for b, (ev0, ft) in pooled.items():
        assert ev0 is not None  # every data set has at least two people (checked above)
        curve.points.append(CeilingPoint(b, ev0, ft))
    return curve
