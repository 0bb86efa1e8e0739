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
from puppetry.classify.template import TemplateGate
from puppetry.human import JOINTS, NUM_JOINTS

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

ARRAYS_FORMAT = "creature-puppetry/motion-classifier"
ARRAYS_VERSION = 1


def std_block_index(settings: FeatureSettings) -> NDArray[np.int64] | None:
    """Indices (15, 3) of the window position-std features, or None without that block."""
    names = {n: i for i, n in enumerate(settings.names())}
    try:
        return np.array([[names[f"std:{j}:{a}"] for a in "xyz"] for j in JOINTS], dtype=np.int64)
    except KeyError:
        return None


#: Largest |none_bias| accepted: pair decisions are O(1), so this is already "always a cycle".
MAX_NONE_BIAS = 5.0


def biased_intercepts(intercept: FloatArray, classes: Any, bias: float) -> FloatArray:
    """libsvm's pair intercepts with every (None, cycle) pair shifted by ``bias`` towards the
    cycle. The pairs run (0,1), (0,2), ..., (1,2), ... over the sorted classes, so None (-1)
    is class 0 and its pairs come first; a positive pair decision votes for the first class."""
    out = np.asarray(intercept, dtype=np.float64).copy()
    labels = np.asarray(classes)
    if bias == 0.0 or labels.size < 2 or int(labels[0]) != NONE:
        return out
    out[: labels.size - 1] -= bias
    return out


def window_amplitude(features: FloatArray, std_idx: NDArray[np.int64]) -> FloatArray:
    """Per joint, the window's motion amplitude (..., 15) of feature rows (..., D): the norm of
    its position std over the summary window (``std_idx`` from :func:`std_block_index`)."""
    s = np.asarray(features)[..., std_idx]
    return np.sqrt(np.einsum("...jk,...jk->...j", s, s))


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
    #: Motion gate (:meth:`gate`): per class, the joints whose motion makes the cycle (K, 15)
    #: and the least summed motion amplitude (metres, designer size) a frame needs to be given
    #: that class (K,). None: no gate (the paper recipe, and profiles made before it).
    gate_joints: NDArray[np.bool_] | None = None
    gate_min: FloatArray | None = None
    #: Template gate (:mod:`puppetry.classify.template`), applied after the motion gate: a
    #: cycle decision whose recent window of the class's joints looks like none of the
    #: designer's windows of that cycle becomes None (and, with its rescue, a None decision
    #: whose window is very like one becomes that cycle). None: no gate (profiles made before it).
    template_gate: TemplateGate | None = None

    def __post_init__(self) -> None:
        self.features = FeatureExtractor(self.settings, self.reference_scale, self.reference_rest)
        self._std_idx = std_block_index(self.settings)
        if self.gate_joints is not None or self.gate_min is not None:
            if self.gate_joints is None or self.gate_min is None or self._std_idx is None:
                raise ValueError("a motion gate needs gate_joints, gate_min and the window std features")
            self.gate_joints = np.asarray(self.gate_joints, dtype=bool).reshape(self.num_classes, NUM_JOINTS)
            self.gate_min = np.asarray(self.gate_min, dtype=np.float64).reshape(self.num_classes)
            if not np.all(np.isfinite(self.gate_min)) or np.any(self.gate_min < 0):
                raise ValueError("gate_min must be finite and >= 0")
        tg = self.template_gate
        if tg is not None:
            if tg.num_classes != self.num_classes:
                raise ValueError(f"template gate has {tg.num_classes} classes, the classifier {self.num_classes}")
            if tg.window > self.features.history_frames:
                raise ValueError(f"template gate window {tg.window} exceeds the feature history "
                                 f"({self.features.history_frames} frames)")

    @property
    def num_classes(self) -> int:
        """Cycle classes (None not counted)."""
        return len(self.classes)

    def label(self, decision: int) -> str:
        """Class name of a decision (``"none"`` for -1)."""
        return NONE_LABEL if decision == NONE else self.classes[decision]

    @property
    def none_bias(self) -> float:
        """How far the SVM's None pairs are shifted towards the cycles (the recipe's
        ``none_bias``; 0 for profiles made before it)."""
        value = self.info.get("none_bias", self.info.get("config", {}).get("none_bias"))
        return float(value) if value is not None else 0.0

    def set_none_bias(self, bias: float) -> None:
        """Move the operating point between cycle recall and false triggers without refitting:
        the None pairs end up shifted by ``bias`` instead of :attr:`none_bias` (a show's dial;
        more bias, more cycles and more false triggers)."""
        bias = float(bias)
        if not np.isfinite(bias) or abs(bias) > MAX_NONE_BIAS:
            raise ValueError(f"none_bias must be finite and within +-{MAX_NONE_BIAS:g}, got {bias!r}")
        self.svm.intercept = biased_intercepts(self.svm.intercept, self.svm.classes, bias - self.none_bias)
        self.info["none_bias"] = bias

    def calibrate(self, rest_positions: FloatArray) -> None:
        """Rest-pose tuning for a new performer (body scale and rest pose, no retraining; the
        template gate's rescue also measures their rest jitter)."""
        self.features.calibrate(rest_positions)
        if self.template_gate is not None and self.template_gate.rescues:
            self.template_gate.calibrate(self.features.body_coordinates(rest_positions))

    def reset(self) -> None:
        self.features.reset()

    def step(self, positions: FloatArray) -> int:
        """Decision for one new frame (15, 3)."""
        x = self.features.step(positions)
        decision = self.gate_one(x, int(self.svm.predict(x)), self.features.frames_seen)
        return self.template_one(decision)

    def template_one(self, decision: int, window: FloatArray | None = None) -> int:
        """The template gate on one decision (the live path): ``window`` the last frames of
        body coordinates, newest last (default: the extractor's own history)."""
        tg = self.template_gate
        if tg is None or (decision < 0 and not tg.rescues):
            return decision
        return tg.step(self.features.recent_body(tg.window) if window is None else window, decision)

    def decide(self, features: FloatArray, seen: int | None = None,
               body: FloatArray | None = None) -> IntArray:
        """Decisions (T,) for feature rows (T, D); ``seen``: as :meth:`gate`; ``body``: the
        rows' body coordinates (T, 15, 3) (:meth:`FeatureExtractor.body_coordinates`), which
        the template gate needs (a ValueError without them when the classifier has one). The
        gate's windows before row 0 repeat row 0, as the extractor's history after a reset."""
        x = np.atleast_2d(features)
        dec = self.gate(x, np.asarray(self.svm.predict(x), dtype=np.int64), seen)
        if self.template_gate is None:
            return dec
        if body is None:
            raise ValueError("this classifier has a template gate: decide() needs the body coordinates")
        b = np.asarray(body, dtype=np.float64).reshape(-1, NUM_JOINTS, 3)
        if b.shape[0] != dec.shape[0]:
            raise ValueError(f"body coordinates have {b.shape[0]} frames, the features {dec.shape[0]}")
        return self.template_gate.apply(b, dec)

    def motion_amplitude(self, features: FloatArray) -> FloatArray:
        """Per joint, the window's motion amplitude (T, 15) (or (15,) for one row): the norm of
        its position std over the summary window, in metres at the designer's size."""
        assert self._std_idx is not None, "no window std features"
        return window_amplitude(features, self._std_idx)

    def gate(self, features: FloatArray, decisions: IntArray, seen: int | None = None) -> IntArray:
        """The motion gate on decisions (T,) of feature rows (T, D): a cycle decision becomes
        None where the cycle's own joints barely move (summed amplitude under ``gate_min``):
        someone standing and fidgeting is not waving, however the SVM's pose features read.

        ``seen``: frames the extractor had seen since its reset before row 0 (None: every row
        has a full window). Rows whose summary window is not yet full are not gated: the padded
        window understates the motion (a take scored from its first frame would lose its onset).
        """
        if self.gate_joints is None or self.gate_min is None:
            return decisions
        dec = np.asarray(decisions, dtype=np.int64).copy()
        cyc = dec >= 0
        if seen is not None:
            cyc[: max(0, self.settings.summary_frames - 1 - seen)] = False
        if not cyc.any():
            return dec
        amp = self.motion_amplitude(np.asarray(features)[cyc])
        c = dec[cyc]
        moved = np.einsum("tj,tj->t", amp, self.gate_joints[c].astype(np.float64))
        dec[np.flatnonzero(cyc)[moved < self.gate_min[c]]] = NONE
        return dec

    def gate_one(self, x: FloatArray, decision: int, frames: int | None = None) -> int:
        """:meth:`gate` for one feature vector (D,) and its decision (the live path);
        ``frames``: frames seen since the reset, this one included (None: a full window)."""
        if decision < 0 or self.gate_joints is None or self.gate_min is None:
            return decision
        if frames is not None and frames < self.settings.summary_frames:
            return decision
        amp = self.motion_amplitude(x)
        moved = float(np.sum(amp[self.gate_joints[decision]]))
        return NONE if moved < float(self.gate_min[decision]) else decision

    def predict(self, positions: FloatArray) -> IntArray:
        """Decisions (T,) for a whole take (T, 15, 3), as online from a reset."""
        body = self.features.body_coordinates(positions)
        return self.decide(self.features.features_of_body(body), seen=0, body=body)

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
            **({"axis_share": 1} if s.axis_share else {}),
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
            **({} if self.gate_joints is None or self.gate_min is None else {
                "gate_joints": np.asarray(self.gate_joints, dtype=np.int64),
                "gate_min": np.asarray(self.gate_min, dtype=np.float64),
            }),
            **({} if self.template_gate is None else self.template_gate.to_arrays()),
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
            axis_share=bool(int(np.asarray(d.get("axis_share", 0)))),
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
            # Added after version 1 shipped (optional): older arrays have no gate.
            gate_joints=(None if "gate_joints" not in d
                         else np.asarray(d["gate_joints"], dtype=np.int64).astype(bool)),
            gate_min=None if "gate_min" not in d else np.asarray(d["gate_min"], dtype=np.float64),
            # Added after version 1 shipped (optional, like the motion gate): none in older arrays.
            template_gate=TemplateGate.from_arrays(d),
        )
