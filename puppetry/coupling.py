"""Runtime motion classification and coupling (paper section 5), one frame at a time.

Per frame: the classifier's features (causal, from its own ring buffer), the SVM decision from
the profile's explicit arrays, the per-class queues (the paper's rule, or the faster leaky
rule), and, with an active cycle, the nearest frame of that cycle's human clip (Euclidean in
the classifier's standardized feature space, the paper's 135-D features or the robust set) and
the paired creature frame y_M. Rest-pose tuning: the classifier is calibrated to the new
performer's rest pose (body size and rest pose; no retraining).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from puppetry.classify.queues import CycleQueues, QueueState
from puppetry.classify.svm import SvmDecision
from puppetry.design.classifier import FeatureExtractor, MotionClassifier
from puppetry.human import INDEX, NUM_JOINTS
from puppetry.profile import Profile, ProfileError

FloatArray = NDArray[np.float64]
log = logging.getLogger("puppetry.coupling")

#: How closely the fast per-frame paths must reproduce the design-phase reference code in the
#: self-check (features are O(1..100); rounding differences are ~1e-13).
_SELF_CHECK_TOL = 1e-9
_ROOT = INDEX["torso"]
_LS, _RS = INDEX["left_shoulder"], INDEX["right_shoulder"]
_LH, _RH = INDEX["left_hip"], INDEX["right_hip"]


class FastFeatureStep:
    """:meth:`FeatureExtractor.step`, one frame at a time, without its per-frame copies.

    The design-phase extractor rolls its history buffers (a copy of the whole window per frame)
    and sums the derivative filters in a Python loop; at runtime that is most of a frame's cost.
    This keeps the history in a doubled ring buffer (the window is a contiguous view, nothing is
    copied) and applies the filters as one matrix product. Same values up to summation order;
    the body-coordinate step (scale and rest from calibration) is the extractor's own.

    Only settings it reproduces are accepted (:meth:`supports`); :class:`Coupler` also checks it
    against the extractor at start-up and falls back to the extractor if they ever disagree.
    """

    def __init__(self, fe: FeatureExtractor) -> None:
        s = fe.settings
        self.fe = fe
        self.fps = float(s.fps)
        self.hist = int(fe._hist)
        self.w = int(s.derivative_window)
        self.sf = int(s.summary_frames)
        self.velocity_std = bool(getattr(s, "velocity_std", False))
        self.wv = np.asarray(fe._wv, dtype=np.float64) * self.fps
        self.wa = np.asarray(fe._wa, dtype=np.float64) * (self.fps * self.fps)
        self.reset()

    @staticmethod
    def supports(fe: FeatureExtractor) -> bool:
        """True for the settings this class reproduces (window pair correlations are not)."""
        s = fe.settings
        return not getattr(s, "pair_corr", False) and all(
            hasattr(fe, a) for a in ("_hist", "_wv", "_wa", "_body", "_summary")
        )

    def reset(self) -> None:
        """Forget the history, as :meth:`FeatureExtractor.reset`."""
        d = 3 * NUM_JOINTS
        self._last = np.full((NUM_JOINTS, 3), np.nan)
        self._buf = np.zeros((2 * self.hist, d))  # every frame stored at k and k + hist
        self._head = 0  # slot of the oldest frame; the window is _buf[_head : _head + hist]
        nv = max(self.sf, 1)
        self._vbuf = np.zeros((2 * nv, d))
        self._vhead = 0
        self._n = 0

    def step(self, positions: FloatArray) -> FloatArray:
        """Features (D,) of the newest frame (15, 3) (NaN = joint missing)."""
        p = np.asarray(positions, dtype=np.float64).reshape(NUM_JOINTS, 3)
        ok = np.isfinite(p).all(axis=1)
        if ok.all():
            self._last = p.copy()
            filled = self._last
        else:
            self._last[ok] = p[ok]
            filled = self._last.copy()
            seen = np.asarray(np.isfinite(filled).all(axis=1))
            filled[~seen] = filled[_ROOT] if seen[_ROOT] else 0.0
        x = self.fe._body(self._to_root(filled)).reshape(-1)
        h = self.hist
        if self._n == 0:
            self._buf[:] = x
        else:
            k = self._head
            self._buf[k] = x
            self._buf[k + h] = x
            self._head = (k + 1) % h
        self._n += 1
        win = self._buf[self._head : self._head + h]
        recent = win[h - self.w :]
        v = self.wv @ recent
        parts = [x, v, self.wa @ recent]
        if self.sf:
            sw = win[h - self.sf :]
            nv = self.sf
            if self._n == 1:
                self._vbuf[:] = v
            else:
                k = self._vhead
                self._vbuf[k] = v
                self._vbuf[k + nv] = v
                self._vhead = (k + 1) % nv
            mean = sw.mean(axis=0)
            d = sw - mean
            std = np.sqrt(np.einsum("td,td->d", d, d) / nv)
            if self.velocity_std:
                vw = self._vbuf[self._vhead : self._vhead + nv]
                vstd = vw.std(axis=0)
            else:
                vstd = std  # not part of the features: skip computing it
            parts += self.fe._summary(mean, std, vstd)
        return np.concatenate(parts)

    @staticmethod
    def _to_root(p: FloatArray) -> FloatArray:
        """:func:`~puppetry.features.kinematics.to_root` for one frame, as one 3x3 product."""
        right = (p[_RH] - p[_LH]) + (p[_RS] - p[_LS])
        yaw = math.atan2(-right[2], right[0])
        c, s = math.cos(-yaw), math.sin(-yaw)
        inv_t = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])  # yaw_matrix(-yaw).T
        return (p - p[_ROOT]) @ inv_t


class FastSvm:
    """:meth:`SvmDecision.predict` for one feature vector, with its constants folded in.

    Standardization is folded into the support vectors' kernel terms and the one-vs-one vote is
    a bincount; the same arithmetic as the reference, a few times less overhead per frame.
    """

    def __init__(self, svm: SvmDecision) -> None:
        self.classes = np.asarray(svm.classes)
        n_cls = len(self.classes)
        self.mean = np.zeros(svm.num_features) if svm.mean is None else np.asarray(svm.mean)
        self.inv_scale = 1.0 / (np.ones(svm.num_features) if svm.scale is None else np.asarray(svm.scale))
        self.sv = np.ascontiguousarray(svm.support_vectors)
        self.sv_sq = np.einsum("sd,sd->s", self.sv, self.sv)
        self.gamma = float(svm.gamma)
        # Pair coefficient rows (zero outside the pair's two classes), as SvmDecision does.
        start = np.concatenate([[0], np.cumsum(svm.n_support)])
        pairs = [(i, j) for i in range(n_cls) for j in range(i + 1, n_cls)]
        coef = np.zeros((len(pairs), self.sv.shape[0]))
        for q, (i, j) in enumerate(pairs):
            si, sj = slice(start[i], start[i + 1]), slice(start[j], start[j + 1])
            coef[q, si] = svm.dual_coef[j - 1, si]
            coef[q, sj] = svm.dual_coef[i, sj]
        self.coef = coef
        self.intercept = np.asarray(svm.intercept, dtype=np.float64)
        self.first = np.array([i for i, _ in pairs], dtype=np.int64)
        self.second = np.array([j for _, j in pairs], dtype=np.int64)
        self.n_cls = n_cls

    def predict(self, x: FloatArray) -> int:
        """The class label of one feature vector (D,)."""
        z = (x - self.mean) * self.inv_scale
        d2 = (z @ z + self.sv_sq) - 2.0 * (self.sv @ z)
        np.maximum(d2, 0.0, out=d2)
        dec = self.coef @ np.exp(-self.gamma * d2) + self.intercept
        votes = np.bincount(np.where(dec > 0.0, self.first, self.second), minlength=self.n_cls)
        return int(self.classes[int(np.argmax(votes))])  # first maximum, as libsvm


def _self_check(clf: MotionClassifier, fast_f: FastFeatureStep, fast_svm: FastSvm, rest: FloatArray) -> str:
    """Empty if the fast paths reproduce the classifier on a synthetic moving take, else why not.

    The take: the rest pose with every joint swinging at its own phase (so velocities, windows
    and decisions vary) and a joint missing now and then (the hold-last path).
    """
    fe = clf.features
    t = np.arange(fast_f.hist * 3)
    phase = np.linspace(0.0, 2.0 * np.pi, NUM_JOINTS * 3).reshape(NUM_JOINTS, 3)
    take = rest[None] + 0.15 * np.sin(0.35 * t[:, None, None] + phase[None])
    take[5::9, 7] = np.nan
    saved = (fe._last.copy(), fe._buf.copy(), fe._vbuf.copy(), fe._n)
    fe.reset()
    fast_f.reset()
    try:
        for i, frame in enumerate(take):
            a, b = fe.step(frame), fast_f.step(frame)
            if a.shape != b.shape or not np.allclose(a, b, rtol=0.0, atol=_SELF_CHECK_TOL):
                return f"features differ at frame {i} (max {np.max(np.abs(a - b)):.3g})"
            if int(clf.svm.predict(a)) != fast_svm.predict(a):
                return f"SVM decisions differ at frame {i}"
    finally:
        fe._last, fe._buf, fe._vbuf, fe._n = saved
        fast_f.reset()
    return ""


@dataclass
class QueueSettings:
    """The queue rule and its timing, in seconds so any sensor rate behaves the same."""

    rule: str = "paper"
    length_s: float = 2.0
    threshold_s: float = 1.0
    ramp_s: float = 0.5


@dataclass
class CouplingResult:
    """One frame's classification and coupling."""

    decision: int  # SVM class this frame, -1 = None
    state: QueueState
    frame_index: int  # matched frame of the active cycle's clip, -1 without one
    y_coupled: FloatArray | None  # creature frame y_M, None without an active cycle
    mask: FloatArray | None


class Coupler:
    """Classifier + queues + nearest-frame coupling for one performer."""

    def __init__(self, profile: Profile, queues: QueueSettings | None = None, rest_pose: FloatArray | None = None) -> None:
        self.classifier = MotionClassifier.from_arrays(profile.classifier)
        if list(self.classifier.classes) != profile.cycle_names():
            raise ProfileError(
                f"profile's classifier classes {self.classifier.classes} do not match its "
                f"cycles {profile.cycle_names()}"
            )
        if rest_pose is not None:
            self.classifier.calibrate(rest_pose)
        # Fast per-frame paths, used only if they reproduce the classifier (checked once here).
        self._fast_features: FastFeatureStep | None = None
        self._fast_svm: FastSvm | None = None
        if FastFeatureStep.supports(self.classifier.features):
            ff, fs = FastFeatureStep(self.classifier.features), FastSvm(self.classifier.svm)
            why = _self_check(self.classifier, ff, fs, np.asarray(profile.rest_pose, dtype=np.float64))
            if why:
                log.warning("fast classifier path disagrees with the reference (%s): using the "
                            "reference (slower)", why)
            else:
                self._fast_features, self._fast_svm = ff, fs
        q = queues or QueueSettings()
        self.queues = CycleQueues(
            len(profile.cycles), profile.fps, q.length_s, q.threshold_s, q.ramp_s, rule=q.rule
        )
        svm = self.classifier.svm
        self._mean = np.zeros(1) if svm.mean is None else np.asarray(svm.mean)
        self._scale = np.ones(1) if svm.scale is None else np.asarray(svm.scale)
        # The cycles' human clips, standardized once so each frame costs one small matmul.
        self._clips = [(c.human_features - self._mean) / self._scale for c in profile.cycles]
        self._clip_sq = [np.einsum("md,md->m", h, h) for h in self._clips]
        self.cycles = profile.cycles

    def reset(self) -> None:
        """New performer or re-acquired after a loss: empty history and queues."""
        self.classifier.reset()
        if self._fast_features is not None:
            self._fast_features.reset()
        self.queues.reset()

    @property
    def fast(self) -> bool:
        """Whether the fast per-frame paths are in use (see :class:`FastFeatureStep`)."""
        return self._fast_features is not None

    def nearest_frame(self, cycle: int, features: FloatArray) -> int:
        """Index of the active cycle's human frame nearest to ``features`` (D,)."""
        z = (features - self._mean) / self._scale
        h = self._clips[cycle]
        d2 = self._clip_sq[cycle] - 2.0 * (h @ z)
        return int(np.argmin(d2))

    def step(self, positions: FloatArray) -> CouplingResult:
        if self._fast_features is not None and self._fast_svm is not None:
            x = self._fast_features.step(positions)
            decision = self._fast_svm.predict(x)
        else:
            x = self.classifier.features.step(positions)
            decision = int(self.classifier.svm.predict(x))
        state = self.queues.update(decision)
        if state.active < 0:
            return CouplingResult(decision, state, -1, None, None)
        k = self.nearest_frame(state.active, x)
        cyc = self.cycles[state.active]
        return CouplingResult(decision, state, k, cyc.creature_values[k], cyc.mask)
