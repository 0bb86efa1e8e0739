"""A profile's classifier scored on a labelled recording: what ``puppet design evaluate`` runs.

Reads the profile and the recordings, calibrates the performer the way the live classify
service does (or on a given rest take), and scores with :func:`puppetry.design.evaluate.evaluate`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from puppetry.classify.calibration import auto_calibrated_decisions
from puppetry.classify.model import MotionClassifier
from puppetry.design.evaluate import Evaluation, evaluate, load_labels
from puppetry.design.fit import DesignError, load_take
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
    profile = load_profile(profile_path)
    clf = MotionClassifier.from_arrays(profile.classifier)
    if none_bias is not None:
        clf.set_none_bias(none_bias)
    fps = float(clf.settings.fps)
    # The classifier runs at one rate: a recording at another is resampled (labels are in
    # seconds, so they still apply).
    pos = recording_positions(str(performance), fps)
    decisions = None
    if rest is None and rest_s is None:
        decisions, auto = auto_calibrated_decisions(clf, pos)
        if auto.found_after_s is None:
            how = "auto: never still for a second, not calibrated"
        else:
            t1 = auto.found_after_s
            how = f"auto: still from {t1 - auto.frames / fps:.2f} to {t1:.2f} s"
    else:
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
    segs = load_labels(labels)
    ev = evaluate(clf, pos, segs, fps=fps, rules=rules, settle_s=settle_s, decisions=decisions)
    ev.meta.update({"profile": str(profile_path), "performance": str(performance),
                    "labels": str(labels), "rest": how})
    return ev
