"""A profile's classifier scored on a labelled recording: what ``puppet design evaluate`` runs.

Reads the profile and the recordings, calibrates the performer the way the live classify
service does (or on a given rest take), and scores with :func:`puppetry.design.evaluate.evaluate`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from puppetry.classify.calibration import auto_calibrated_decisions
from puppetry.classify.model import MotionClassifier
from puppetry.design.evaluate import Evaluation, Segment, evaluate, load_labels
from puppetry.design.fit import DesignError, load_take
from puppetry.design.operating_point import OperatingPoint, sweep
from puppetry.profile import load_profile

FloatArray = NDArray[np.float64]
TOPIC = "capture.skeleton"


def recording_positions(path: str, fps: float, topic: str = TOPIC) -> FloatArray:
    """(T, 15, 3) positions of a recording at ``fps`` (resampled if need be), NaN where a
    joint is missing."""
    perf = load_take(path, topic)
    if abs(perf.fps - fps) > 1e-3 * fps:
        perf = perf.resample(fps)
    return np.where(perf.valid[..., None], perf.positions, np.nan)


@dataclass
class _Prepared:
    """A profile's classifier with a recording, calibrated (or to be auto-calibrated)."""

    clf: MotionClassifier
    positions: FloatArray
    segments: list[Segment]
    fps: float
    #: Without a rest take or rest_s: calibrate as the live classify service does.
    auto: bool
    how: str

    def decisions(self, clf: MotionClassifier) -> NDArray[np.int64] | None:
        """The auto-calibrated decisions (None when calibrated already: the caller predicts)."""
        return self.auto_decisions(clf) if self.auto else None

    def auto_decisions(self, clf: MotionClassifier) -> NDArray[np.int64]:
        """Decisions as the live service makes them, auto-calibrating (and noting how)."""
        dec, auto = auto_calibrated_decisions(clf, self.positions)
        if auto.found_after_s is None:
            self.how = "auto: never still for a second, not calibrated"
        else:
            t1 = auto.found_after_s
            self.how = f"auto: still from {t1 - auto.frames / self.fps:.2f} to {t1:.2f} s"
        return dec


def _prepare(profile_path: str | Path, performance: str | Path, labels: str | Path,
             rest: str | Path | None, rest_s: float | None) -> _Prepared:
    profile = load_profile(profile_path)
    clf = MotionClassifier.from_arrays(profile.classifier)
    fps = float(clf.settings.fps)
    # The classifier runs at one rate: a recording at another is resampled (labels are in
    # seconds, so they still apply).
    pos = recording_positions(str(performance), fps)
    auto = rest is None and rest_s is None
    how = "auto"
    if not auto:
        if rest is not None:
            rest_pos = recording_positions(str(rest), fps)
            how = str(rest)
        else:
            assert rest_s is not None
            rest_pos = pos[: max(2, round(rest_s * fps))]
            how = f"first {rest_s:g} s"
        try:
            clf.calibrate(rest_pos)
        except ValueError as exc:
            raise DesignError(f"rest-pose calibration failed: {exc}") from None
    return _Prepared(clf, pos, load_labels(labels), fps, auto, how)


def evaluate_profile(
    profile_path: str | Path,
    performance: str | Path,
    labels: str | Path,
    rest: str | Path | None = None,
    rules: tuple[str, ...] = ("paper",),
    rest_s: float | None = None,
    settle_s: float = 0.0,
    none_bias: float | None = None,
) -> Evaluation:
    """Evaluate a profile's classifier on a labelled recording (an :class:`Evaluation`).

    The performer is calibrated (rest-pose tuning, paper section 5) on ``rest`` if given, else on
    the performance's first ``rest_s`` seconds if given, else as the live classify service does
    it: uncalibrated until the first second they stand still, then calibrated on that second
    (:func:`puppetry.classify.calibration.auto_calibrated_decisions`). ``none_bias`` replaces
    the profile's operating point, as the classify service's ``none_bias`` does.
    """
    prep = _prepare(profile_path, performance, labels, rest, rest_s)
    if none_bias is not None:
        prep.clf.set_none_bias(none_bias)
    ev = evaluate(prep.clf, prep.positions, prep.segments, fps=prep.fps, rules=rules,
                  settle_s=settle_s, decisions=prep.decisions(prep.clf))
    ev.meta.update({"profile": str(profile_path), "performance": str(performance),
                    "labels": str(labels), "rest": prep.how})
    return ev


def sweep_profile(
    profile_path: str | Path,
    performance: str | Path,
    labels: str | Path,
    biases: Sequence[float],
    rest: str | Path | None = None,
    rule: str = "fast",
    rest_s: float | None = None,
    settle_s: float = 0.0,
) -> tuple[list[OperatingPoint], dict[str, Any]]:
    """:func:`puppetry.design.operating_point.sweep` of a profile's classifier on a labelled
    recording, calibrated as :func:`evaluate_profile` does. Returns the points and what was
    scored (``profile_none_bias``: the profile's own operating point, always among the points
    so the sweep shows where the profile runs now)."""
    prep = _prepare(profile_path, performance, labels, rest, rest_s)
    own = prep.clf.none_bias
    if all(abs(b - own) > 1e-9 for b in biases):
        biases = sorted([*biases, own])
    points = sweep(prep.clf, prep.positions, prep.segments, biases, rule=rule, settle_s=settle_s,
                   decisions=prep.auto_decisions if prep.auto else None)
    meta = {"profile": str(profile_path), "performance": str(performance), "labels": str(labels),
            "rest": prep.how, "frames": int(prep.positions.shape[0]), "fps": prep.fps,
            "profile_none_bias": prep.clf.none_bias}
    return points, meta
