"""A trained motion classifier: runtime features plus an RBF SVM, decisions -1 (None) or 0..K-1.

Stored as explicit arrays (:meth:`MotionClassifier.to_arrays`), no pickles; the decision is
:class:`puppetry.classify.svm.SvmDecision` (numpy only). Training is
:func:`puppetry.design.classifier.train_classifier`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from puppetry.classify.features import NONE, NONE_LABEL, FeatureExtractor, FeatureSettings
from puppetry.classify.svm import SvmDecision
from puppetry.human import NUM_JOINTS

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

ARRAYS_FORMAT = "creature-puppetry/motion-classifier"
ARRAYS_VERSION = 1


@dataclass
class MotionClassifier:
    """A trained motion classifier: features plus an RBF SVM, decisions -1 (None) or 0..K-1.

    Online use: :meth:`calibrate` with the new performer's rest take (paper section 5's rest
    pose tuning; needed by the robust recipe for body size), :meth:`reset`, then :meth:`step`
    per frame. Batch use: :meth:`predict`.
    """

    classes: list[str]
    settings: FeatureSettings
    recipe: str
    reference_scale: float
    reference_rest: FloatArray
    svm: SvmDecision
    info: dict[str, Any] = field(default_factory=dict)
    #: The fitted scikit-learn SVC when trained in this process (not stored by to_arrays; the
    #: runtime uses :attr:`svm`). Input to it is standardized with ``svm.mean``/``svm.scale``.
    sklearn_model: Any = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.features = FeatureExtractor(self.settings, self.reference_scale, self.reference_rest)

    @property
    def num_classes(self) -> int:
        """Cycle classes (None not counted)."""
        return len(self.classes)

    def label(self, decision: int) -> str:
        """Class name of a decision (``"none"`` for -1)."""
        return NONE_LABEL if decision == NONE else self.classes[decision]

    def calibrate(self, rest_positions: FloatArray) -> None:
        """Rest-pose tuning for a new performer (body scale and rest pose, no retraining)."""
        self.features.calibrate(rest_positions)

    def reset(self) -> None:
        self.features.reset()

    def step(self, positions: FloatArray) -> int:
        """Decision for one new frame (15, 3)."""
        return int(self.svm.predict(self.features.step(positions)))

    def decide(self, features: FloatArray) -> IntArray:
        """Decisions (T,) for feature rows (T, D)."""
        return np.asarray(self.svm.predict(np.atleast_2d(features)), dtype=np.int64)

    def predict(self, positions: FloatArray) -> IntArray:
        """Decisions (T,) for a whole take (T, 15, 3), as online from a reset."""
        return self.decide(self.features.transform(positions))

    # -- explicit arrays --------------------------------------------------------------------------

    def to_arrays(self) -> dict[str, Any]:
        """Everything needed to rebuild the classifier, as arrays, lists, strings and floats."""
        s = self.settings
        svm = self.svm
        assert svm.mean is not None and svm.scale is not None
        return {
            "format": ARRAYS_FORMAT,
            "version": ARRAYS_VERSION,
            "classes": list(self.classes),
            "recipe": self.recipe,
            "fps": float(s.fps),
            "derivative_window": int(s.derivative_window),
            "summary_frames": int(s.summary_frames),
            "normalise_scale": int(s.normalise_scale),
            "subtract_rest": int(s.subtract_rest),
            "log_std": int(s.log_std),
            "velocity_std": int(s.velocity_std),
            "pair_corr": int(s.pair_corr),
            "reference_scale": float(self.reference_scale),
            "reference_rest": np.asarray(self.reference_rest, dtype=np.float64),
            "scaler_mean": np.asarray(svm.mean, dtype=np.float64),
            "scaler_scale": np.asarray(svm.scale, dtype=np.float64),
            "support_vectors": svm.support_vectors,
            "dual_coef": svm.dual_coef,
            "intercept": svm.intercept,
            "n_support": svm.n_support,
            "gamma": float(svm.gamma),
            "svm_classes": np.asarray(svm.classes, dtype=np.int64),
            "info_json": json.dumps(self.info, sort_keys=True),
        }

    @classmethod
    def from_arrays(cls, d: Mapping[str, Any]) -> MotionClassifier:
        """Inverse of :meth:`to_arrays` (values may be numpy arrays or plain lists/scalars)."""
        if str(np.asarray(d["format"])) != ARRAYS_FORMAT:
            raise ValueError(f"not a motion classifier: format {d.get('format')!r}")
        if int(np.asarray(d["version"])) != ARRAYS_VERSION:
            raise ValueError(f"unsupported motion classifier version {d['version']!r}")
        settings = FeatureSettings(
            fps=float(np.asarray(d["fps"])),
            derivative_window=int(np.asarray(d["derivative_window"])),
            summary_frames=int(np.asarray(d["summary_frames"])),
            normalise_scale=bool(int(np.asarray(d["normalise_scale"]))),
            subtract_rest=bool(int(np.asarray(d["subtract_rest"]))),
            log_std=bool(int(np.asarray(d["log_std"]))),
            velocity_std=bool(int(np.asarray(d["velocity_std"]))),
            # Added after version 1 shipped: absent in older arrays, which had no such block.
            pair_corr=bool(int(np.asarray(d.get("pair_corr", 0)))),
        )
        svm = SvmDecision(
            support_vectors=np.asarray(d["support_vectors"], dtype=np.float64),
            dual_coef=np.asarray(d["dual_coef"], dtype=np.float64),
            intercept=np.asarray(d["intercept"], dtype=np.float64),
            n_support=np.asarray(d["n_support"], dtype=np.int64),
            gamma=float(np.asarray(d["gamma"])),
            classes=np.asarray(d["svm_classes"], dtype=np.int64),
            mean=np.asarray(d["scaler_mean"], dtype=np.float64),
            scale=np.asarray(d["scaler_scale"], dtype=np.float64),
        )
        if svm.num_features != settings.dim:
            raise ValueError(f"support vectors have {svm.num_features} dims, settings {settings.dim}")
        classes = [str(c) for c in np.asarray(d["classes"]).reshape(-1).tolist()]
        if sorted(svm.classes.tolist()) != list(range(-1, len(classes))):
            raise ValueError("SVM classes must be -1 (None) and 0..K-1")
        return cls(
            classes=classes,
            settings=settings,
            recipe=str(np.asarray(d["recipe"])),
            reference_scale=float(np.asarray(d["reference_scale"])),
            reference_rest=np.asarray(d["reference_rest"], dtype=np.float64).reshape(NUM_JOINTS, 3),
            svm=svm,
            info=json.loads(str(np.asarray(d.get("info_json", "{}")))),
        )
