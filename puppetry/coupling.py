"""Runtime motion classification and coupling (paper section 5), one frame at a time.

Per frame: the classifier's features (causal, from its own ring buffer), the SVM decision from
the profile's explicit arrays, the per-class queues (the paper's rule, or the faster leaky
rule), and, with an active cycle, the nearest frame of that cycle's human clip (Euclidean in
the classifier's standardized feature space, the paper's 135-D features or the robust set) and
the paired creature frame y_M. Rest-pose tuning: the classifier is calibrated to the new
performer's rest pose (body size and rest pose; no retraining).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from puppetry.classify.features import (
    PAIR_FEATURES,
    FeatureExtractor,
    hold_last,
    pair_products,
    pair_ratio,
)
from puppetry.classify.model import MotionClassifier
from puppetry.classify.queues import CycleQueues, QueueState
from puppetry.classify.svm import SvmDecision
from puppetry.human import INDEX, NUM_JOINTS
from puppetry.profile import Profile, ProfileError

FloatArray = NDArray[np.float64]
log = logging.getLogger("puppetry.coupling")

#: How closely the fast per-frame paths must reproduce the design-phase reference code in the
#: self-check (features are O(1..100); rounding differences are ~1e-13).
_SELF_CHECK_TOL = 1e-9
_ROOT = INDEX["torso"]
#: Flat offsets of the joints whose positions give the heading (kinematics.heading): left and
#: right hip, left and right shoulder.
_YAW_AT = tuple(3 * INDEX[j] for j in ("left_hip", "right_hip", "left_shoulder", "right_shoulder"))
#: FeatureSettings fields FastFeatureStep knows; a new field makes it step aside (supports()).
_KNOWN_SETTINGS = frozenset(
    {"fps", "derivative_window", "summary_frames", "normalise_scale", "subtract_rest", "log_std",
     "velocity_std", "pair_corr", "axis_share"}
)
# Unit roundoffs and the classic bound on a rounded sum of n products, |error| <= gamma_n sum|a b|
# (any summation order, with or without fused multiply-adds).
_U32 = 2.0**-24
_U64 = 2.0**-53
_SUM = np.add.reduce
# (The per-frame products use ndarray.dot / np.dot rather than @: at these sizes the matmul
# ufunc's dispatch costs a few hundred nanoseconds more per call; same BLAS underneath.)


def _gamma(n: int, u: float) -> float:
    return n * u / (1.0 - n * u)


#: Relative slack (of the sums of |terms|) for everything float64 rounds, ours and the float64
#: reference's alike: the final sums (S terms), exp, the standardization's division vs our
#: multiplication, and the reference's own exponent (D terms; relative to the kernel value at
#: most (D + 8) 2^-53 gamma (|z| + |s|)^2, and the screens only run while gamma |z|^2 < 600).
#: For the test profile (D = 225, |s| <= 25, S = 581) all of it stays below 4e-11; FastSvm
#: raises the slack for a profile whose sizes would need more.
_F64_SLACK = 1e-10


class FastFeatureStep:
    """:meth:`FeatureExtractor.step`, one frame at a time, in about fifteen numpy calls.

    The design-phase extractor rolls its history buffers (a copy of the whole window per frame)
    and sums the derivative filters in a Python loop; at runtime that is most of a frame's cost.
    This keeps the body coordinates in a doubled ring buffer (the window is a contiguous view,
    nothing is copied), gets position, velocity, acceleration and the window mean from one
    (4, W) x (W, 45) product, and writes every block into one preallocated row. Same values up
    to rounding (the
    body step's factor is folded into the heading rotation, sums run in another order); the
    body step's factor and offset are the extractor's own (:meth:`FeatureExtractor.body_affine`),
    read again whenever the extractor is calibrated anew.

    Only settings it reproduces are accepted (:meth:`supports`); :class:`Coupler` also checks it
    against the extractor at start-up and falls back to the extractor if they ever disagree.
    """

    def __init__(self, fe: FeatureExtractor) -> None:
        s = fe.settings
        self.fe = fe
        self.fps = float(s.fps)
        self.hist = int(fe.history_frames)
        self.w = int(s.derivative_window)
        self.sf = int(s.summary_frames)
        self.velocity_std = bool(s.velocity_std)
        # Plain summary (mean, std): written in place; log-std, velocity-std or axis shares go
        # through the extractor's own summary_blocks.
        self._plain = not (s.log_std or s.velocity_std or s.axis_share)
        self.pair_corr = bool(s.pair_corr)
        wv, wa = fe.derivative_weights
        h = self.hist
        # pos, vel, acc (and mean) = rows @ window. The pos row picks the newest frame: 1 x
        # plus exact zeros, so it is that frame's values exactly (they are finite: filled).
        rows = np.zeros((4 if self.sf else 3, h))
        rows[0, h - 1] = 1.0
        rows[1, h - self.w :] = wv * self.fps
        rows[2, h - self.w :] = wa * (self.fps * self.fps)
        if self.sf:
            rows[3, h - self.sf :] = 1.0 / self.sf
        self._lin = rows
        self._mean_row = np.full(max(self.sf, 1), 1.0 / max(self.sf, 1))
        self._blocks = len(s.kinds())
        self.dim = int(s.dim)
        self._flat = np.zeros(self.dim)  # what step_into returns
        # the 45-wide blocks, a view; the pair correlations (if any) follow them
        self._out = out = self._flat[: 3 * NUM_JOINTS * self._blocks].reshape(self._blocks, 3 * NUM_JOINTS)
        self._pairs_out = self._flat[3 * NUM_JOINTS * self._blocks :]
        self._out_lin = out[: len(rows)]
        d = 3 * NUM_JOINTS
        # Body coordinates in a doubled ring buffer: frame k is stored at k and k + hist, so the
        # window starting at any slot is a contiguous view (made once per slot here).
        self._buf = np.zeros((2 * h, d))
        self._buf3 = self._buf.reshape(2 * h, NUM_JOINTS, 3)
        self._rel = np.zeros((NUM_JOINTS, 3))
        self._rot = np.zeros((3, 3))
        self._wins = [self._buf[k : k + h] for k in range(h)]
        self._sums = [self._buf[k + h - self.sf : k + h] for k in range(h)] if self.sf else []
        nv = max(self.sf, 1)
        self._vbuf = np.zeros((2 * nv, d))
        self.reset()

    @staticmethod
    def supports(fe: FeatureExtractor) -> bool:
        """True for the settings this class reproduces."""
        s = fe.settings
        fields = {f.name for f in dataclasses.fields(s)}
        if s.pair_corr and not s.summary_frames:
            return False  # no window to correlate over (the extractor itself has no such block)
        pairs = PAIR_FEATURES if s.pair_corr else 0
        return fields <= _KNOWN_SETTINGS and s.dim == 3 * NUM_JOINTS * len(s.kinds()) + pairs

    def reset(self) -> None:
        """Forget the history, as :meth:`FeatureExtractor.reset`."""
        # (The buffers keep their storage: the first frame after a reset overwrites them whole.)
        self._read_calibration()
        self._last = np.full((NUM_JOINTS, 3), np.nan)
        self._head = 0  # slot of the oldest frame; the window is _buf[_head : _head + hist]
        self._vhead = 0
        self._n = 0

    def _read_calibration(self) -> None:
        """Take the extractor's body scale and rest (its factor and offset) as they are now."""
        fe = self.fe
        self._calibration = (fe.reference_scale, fe.performer_scale, fe.performer_rest)
        self._factor, self._offset = fe.body_affine()
        self._rot[1, 1] = self._factor

    @property
    def frames_seen(self) -> int:
        """Frames stepped since the last reset."""
        return self._n

    def recent_body(self, n: int) -> FloatArray:
        """Body coordinates (n, 45) of the last ``n`` frames, newest last (a view), as
        :meth:`FeatureExtractor.recent_body`."""
        if not 0 < n <= self.hist:
            raise ValueError(f"recent_body: n must be 1..{self.hist}, got {n}")
        return self._wins[self._head][self.hist - n :]

    def step(self, positions: FloatArray) -> FloatArray:
        """Features (D,) of the newest frame (15, 3) (NaN = joint missing), a new array."""
        return self.step_into(positions).copy()

    def step_into(self, positions: FloatArray) -> FloatArray:
        """As :meth:`step`, into this object's buffer (overwritten by the next step)."""
        p = np.asarray(positions, dtype=np.float64).reshape(NUM_JOINTS, 3)
        # A finite sum means every coordinate is finite: nothing to fill, p is the frame.
        if math.isfinite(float(_SUM(p, axis=None))):
            self._last[...] = p
            filled = p
        else:
            filled = hold_last(self._last, p)  # the extractor's fill
        # kinematics.to_root for one frame: heading from four joints in Python floats, then
        # one 3x3 product (the same products and sums as kinematics.heading and yaw_matrix).
        v = filled.ravel().tolist()
        lh, rh, ls, rs = _YAW_AT
        yaw = math.atan2(-((v[rh + 2] - v[lh + 2]) + (v[rs + 2] - v[ls + 2])), (v[rh] - v[lh]) + (v[rs] - v[ls]))
        # The body step (times the calibration's factor, minus its offset) folded in: the
        # factor scales yaw_matrix(-yaw).T, so one product does both. A new calibration of
        # the extractor (calibrate() replaces performer_rest) is picked up at once.
        fe, (ref_scale, scale, rest) = self.fe, self._calibration
        if fe.performer_rest is not rest or fe.performer_scale != scale or fe.reference_scale != ref_scale:
            self._read_calibration()
        f = self._factor
        c, s = math.cos(-yaw) * f, math.sin(-yaw) * f
        rot = self._rot
        rot[0, 0] = c
        rot[0, 2] = -s
        rot[2, 0] = s
        rot[2, 2] = c
        h = self.hist
        k = self._head
        x = self._buf3[k]
        np.subtract(filled, filled[_ROOT], out=self._rel)
        np.dot(self._rel, rot, out=x)
        x -= self._offset
        buf = self._buf
        if self._n == 0:
            buf[:] = buf[k]  # padded with the first frame, as the extractor does
        else:
            buf[k + h] = buf[k]
            self._head = (k + 1) % h
        self._n += 1
        out = self._out
        np.dot(self._lin, self._wins[self._head], out=self._out_lin)
        if self.sf:
            nv = self.sf
            d = self._sums[self._head] - out[3]
            # The pairs' covariance before d is squared in place (one product, no copy).
            cov = self._mean_row.dot(pair_products(d)) if self.pair_corr else None
            d *= d
            var = self._mean_row.dot(d)  # mean of the squared deviations (1/n each, one product)
            if self._plain:
                np.sqrt(var, out=out[4])
                if cov is not None:
                    self._pairs_out[:] = pair_ratio(cov, out[4])
            else:
                std = np.sqrt(var)
                if self.velocity_std:
                    vel = out[1]
                    if self._n == 1:
                        self._vbuf[:] = vel
                    else:
                        k = self._vhead
                        self._vbuf[k] = vel
                        self._vbuf[k + nv] = vel
                        self._vhead = (k + 1) % nv
                    vstd = self._vbuf[self._vhead : self._vhead + nv].std(axis=0)
                else:
                    vstd = std  # not part of the features: skip computing it
                for i, block in enumerate(self.fe.summary_blocks(out[3].copy(), std, vstd)):
                    out[3 + i] = block
                if cov is not None:
                    self._pairs_out[:] = pair_ratio(cov, std)
        return self._flat


class FastSvm:
    """:meth:`SvmDecision.predict` for one feature vector: a float32 screen with a proven
    error bound, the float64 arithmetic only when the bound cannot settle the vote.

    The kernel terms need the 581 x 225 (say) product of the support vectors with the
    standardized features, most of a frame's SVM cost. In float32 it takes half the time, and
    its rounding error is bounded (Higham's gamma_n over the D products, plus the rounding of
    both inputs to float32): with ``e_s = -gamma |z - s|^2 = -gamma |z|^2 - gamma |s|^2 +
    2 gamma z.s`` the exponent (its first term, common to all s, is factored out of the sums),
    the float32 path is off by at most ``delta_s = alpha |z| |s| + beta`` in ``e_s`` (alpha from
    the float32 product, beta every float64 rounding), so each kernel value by at most
    ``k_s (exp(delta_s) - 1)`` and pair decision q by at most

        bound_q = rho (alpha |z| sum_s |c_qs| |s| k_s + beta sum_s |c_qs| k_s) + slack_q

    (``rho = expm1(delta_max) / delta_max``, ``slack_q`` = :data:`_F64_SLACK` of
    ``sum_s |c_qs| k_s + |b_q|``, which covers the final float64 sums' rounding and the float64
    reference's own error from exact arithmetic). One extra
    product of stacked rows ``[c; |c| |s|; |c|]`` with the kernel vector gives the decisions and
    both sums. If every pair decision is farther from 0 than its bound, the signs, hence the
    votes, are those of exact arithmetic and of the float64 reference; otherwise (a frame near a
    decision boundary: a few percent of frames) the float64 path decides, the same arithmetic
    as before this screen. Either way the label is the reference's.
    """

    def __init__(self, svm: SvmDecision) -> None:
        self.classes = np.asarray(svm.classes)
        n_cls = len(self.classes)
        d = svm.num_features
        self.mean = np.zeros(d) if svm.mean is None else np.asarray(svm.mean, dtype=np.float64)
        scale = np.ones(d) if svm.scale is None else np.asarray(svm.scale, dtype=np.float64)
        if self.mean.shape != (d,) or scale.shape != (d,):
            raise ValueError(f"standardization must have {d} entries, got {self.mean.shape} and {scale.shape}")
        self.inv_scale = 1.0 / scale
        self.sv = np.ascontiguousarray(svm.support_vectors, dtype=np.float64)
        self.sv_sq = np.einsum("sd,sd->s", self.sv, self.sv)
        self.gamma = g = float(svm.gamma)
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
        # -- the float32 screen ----------------------------------------------------------------
        self.n_pairs = len(pairs)
        # 2 gamma s, rounded twice, stored (D, S): z @ it is a faster BLAS product than the
        # (S, D) layout's, and the bound holds for any summation order.
        self._sv32t = np.ascontiguousarray((self.sv * (2.0 * g)).astype(np.float32).T)
        self._neg_g_sq = -g * self.sv_sq
        sv_norm = np.sqrt(self.sv_sq)
        self._sv_norm_max = float(sv_norm.max()) if sv_norm.size else 0.0
        absc = np.abs(coef)
        self._stack = np.ascontiguousarray(np.vstack([coef, absc * sv_norm, absc]))
        # float32 product of D terms with both inputs (and 2 gamma s in float64) rounded first
        self._alpha = _gamma(d + 3, _U32) * 2.0 * g
        # every float64 rounding of the exponent (|s|^2, |z|^2, the sums): far below alpha
        self._beta = _gamma(d + 8, _U64) * 2.0 * g
        # The float64 slack, raised if this profile's sizes need it (see _F64_SLACK): three
        # times the worst-case float64 error relative to sum |c| k (the exponent's, with
        # gamma (|z| + |s|)^2 <= 2 gamma |z|^2 + 2 gamma |s|^2 and gamma |z|^2 < 600, plus the
        # final sums'), for the two paths together.
        exponent = (d + 8) * (1201.0 + 2.0 * g * self._sv_norm_max**2)
        self._slack = max(_F64_SLACK, 3.0 * 2.0 * _U64 * (exponent + self.sv.shape[0] + 8))
        self._icpt = self.intercept.tolist()
        self._icpt_abs = [abs(b) for b in self._icpt]
        self._pairs = [(q, i, j) for q, (i, j) in enumerate(pairs)]
        self._labels = [int(c) for c in self.classes.tolist()]
        self.exact_calls = 0  # frames the screen could not settle (for tests and benchmarks)
        self._z = np.zeros(d)
        self.zz = 0.0  # |z|^2 of the last standardized vector decided
        self.z32: NDArray[np.float32] | None = None  # its float32 copy (None: not made)

    def standardize(self, x: FloatArray) -> FloatArray:
        """``(x - mean) / scale`` (as a product with 1 / scale) into this object's buffer."""
        z = self._z
        np.subtract(x, self.mean, out=z)
        z *= self.inv_scale
        return z

    def predict(self, x: FloatArray) -> int:
        """The class label of one feature vector (D,)."""
        return self.predict_standardized(self.standardize(x))

    def predict_standardized(self, z: FloatArray) -> int:
        """The class label of one standardized feature vector (D,) (see the class docstring)."""
        self.zz = zz = float(z.dot(z))
        self.z32 = None
        zn = math.sqrt(zz)
        delta = self._alpha * zn * self._sv_norm_max + self._beta * (self._sv_norm_max + zn) ** 2
        common = self.gamma * zz
        # (Past about 700 the exp(common) factor below would overflow: the exact path then.)
        if delta < 1e-2 and common < 600.0:  # else the bound is too loose to settle anything
            # e_s = -gamma |z|^2 + (-gamma |s|^2 + 2 gamma z.s): the first term is the same for
            # every support vector, so it leaves the sum as a factor exp(-gamma |z|^2), taken
            # out here (one array operation less) and applied to the sums below.
            self.z32 = z32 = z.astype(np.float32)
            e = np.add(self._neg_g_sq, z32 @ self._sv32t)
            np.exp(e, out=e)
            f = math.exp(-common)
            r = [v * f for v in self._stack.dot(e).tolist()]
            n = self.n_pairs
            rho = (math.expm1(delta) / delta if delta > 0.0 else 1.0) * (1.0 + 1e-9)
            a, b = rho * self._alpha * zn, rho * self._beta
            votes = [0] * self.n_cls
            icpt, icpt_abs, slack = self._icpt, self._icpt_abs, self._slack
            for q, i, j in self._pairs:
                dec = r[q] + icpt[q]
                r3 = r[2 * n + q]
                bound = a * r[n + q] + b * r3 + slack * (r3 + icpt_abs[q]) + 1e-300
                if dec > bound:
                    votes[i] += 1
                elif dec < -bound:
                    votes[j] += 1
                else:
                    break  # too close to call (or NaN): the float64 path decides
            else:
                return self._labels[votes.index(max(votes))]  # first maximum, as libsvm
        return self.predict_exact(z, zz)

    def predict_exact(self, z: FloatArray, zz: float | None = None) -> int:
        """The float64 decision for a standardized vector ``z`` (what the screen defers to)."""
        self.exact_calls += 1
        if zz is None:
            zz = float(z @ z)
        d2 = (zz + self.sv_sq) - 2.0 * (self.sv @ z)
        np.maximum(d2, 0.0, out=d2)
        dec = self.coef @ np.exp(-self.gamma * d2) + self.intercept
        votes = np.bincount(np.where(dec > 0.0, self.first, self.second), minlength=self.n_cls)
        return int(self.classes[int(np.argmax(votes))])  # first maximum, as libsvm


class NearestFrame:
    """The frame of a cycle's human clip nearest to a standardized feature vector, screened in
    float32 like :class:`FastSvm`.

    ``d_m = |h_m|^2 - 2 h_m . z`` (``|z|^2`` left out: the same for every frame). The float32
    product is off by at most ``e32 = gamma_{D+2} 2 |h|_max |z|`` in every ``d_m``; float64
    rounding, ours or the reference's, by at most ``e64`` (:data:`_F64_SLACK` of
    ``|h|^2_max + 2 |h|_max |z|``). If exactly one frame lies within ``2 e32 + 4 e64`` of the
    smallest computed distance, it is the exact nearest frame, and the float64 reference's too
    (its distances are off by ``e64`` at most, so the order holds). Otherwise (near ties) the
    float64 reference :meth:`Coupler.nearest_frame` decides.
    """

    def __init__(self, clip: FloatArray, clip_sq: FloatArray) -> None:
        d = clip.shape[1]
        # -2 h: exact scaling, then rounded; stored (D, M): z.dot of it is the faster product
        self._h32t = np.ascontiguousarray((-2.0 * clip).astype(np.float32).T)
        self._sq = clip_sq
        hn = np.sqrt(np.einsum("md,md->m", clip, clip))
        self._hn_max = float(hn.max()) if hn.size else 0.0
        self._sq_max = float(np.abs(clip_sq).max()) if clip_sq.size else 0.0
        self._alpha = _gamma(d + 2, _U32) * 2.0

    def nearest(self, z: FloatArray, zn: float, z32: NDArray[np.float32] | None = None) -> int:
        """Index of the frame nearest to ``z`` (``zn`` = |z|, ``z32`` its float32 copy if made
        already), or -1 when the screen cannot tell (then call the float64 reference)."""
        d = self._sq + (z.astype(np.float32) if z32 is None else z32).dot(self._h32t)
        k = int(d.argmin())
        e32 = self._alpha * self._hn_max * zn
        e64 = _F64_SLACK * (self._sq_max + 2.0 * self._hn_max * zn)
        if int(np.count_nonzero(d <= float(d[k]) + 2.0 * e32 + 4.0 * e64)) == 1:
            return k
        return -1


def _self_check(clf: MotionClassifier, fast_f: FastFeatureStep, fast_svm: FastSvm, rest: FloatArray) -> str:
    """Empty if the fast paths reproduce the classifier on a synthetic moving take, else why not.

    The take: the rest pose with every joint swinging at its own phase (so velocities, windows
    and decisions vary) and a joint missing now and then (the hold-last path). The reference
    runs on a clone of the classifier's extractor (same calibration), so its state is untouched.
    """
    fe = clf.features.clone()
    t = np.arange(fast_f.hist * 3)
    phase = np.linspace(0.0, 2.0 * np.pi, NUM_JOINTS * 3).reshape(NUM_JOINTS, 3)
    take = rest[None] + 0.15 * np.sin(0.35 * t[:, None, None] + phase[None])
    take[5::9, 7] = np.nan
    fast_f.reset()
    try:
        for i, frame in enumerate(take):
            a, b = fe.step(frame), fast_f.step(frame)
            if a.shape != b.shape or not np.allclose(a, b, rtol=0.0, atol=_SELF_CHECK_TOL):
                return f"features differ at frame {i} (max {np.max(np.abs(a - b)):.3g})"
            ref = int(clf.svm.predict(a))
            if ref != fast_svm.predict(a) or ref != fast_svm.predict_exact(fast_svm.standardize(a)):
                return f"SVM decisions differ at frame {i}"
    finally:
        fast_f.reset()
        fast_svm.exact_calls = 0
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

    def __init__(self, profile: Profile, queues: QueueSettings | None = None, rest_pose: FloatArray | None = None,
                 none_bias: float | None = None) -> None:
        """``none_bias``: the operating point between cycle recall and false triggers, instead of
        the profile's (:meth:`MotionClassifier.set_none_bias`; None keeps the profile's)."""
        try:
            self.classifier = MotionClassifier.from_arrays(profile.classifier)
            svm = self.classifier.svm
            self._mean = np.zeros(1) if svm.mean is None else np.asarray(svm.mean)
            self._scale = np.ones(1) if svm.scale is None else np.asarray(svm.scale)
            # The cycles' human clips, standardized once so each frame costs one small matmul.
            self._clips = [(c.human_features - self._mean) / self._scale for c in profile.cycles]
            if any(h.ndim != 2 or h.shape[1] != svm.num_features for h in self._clips):
                raise ValueError(f"cycle clips must have {svm.num_features} feature columns")
        except (ValueError, TypeError, KeyError, IndexError) as exc:
            # load_profile checks the same (puppetry.profile._check_usable); a Profile built in
            # memory gets the same clear error instead of a raw one from deep inside numpy.
            raise ProfileError(
                f"profile's classifier cannot be used ({type(exc).__name__}: {exc}); re-run "
                "`puppet design fit` to make a new profile"
            ) from exc
        if list(self.classifier.classes) != profile.cycle_names():
            raise ProfileError(
                f"profile's classifier classes {self.classifier.classes} do not match its "
                f"cycles {profile.cycle_names()}"
            )
        if none_bias is not None:
            self.classifier.set_none_bias(none_bias)  # a bad value: its own ValueError
        if rest_pose is not None:
            # A stored performer's rest pose (15, 3) is a one-frame rest take.
            self.classifier.calibrate(np.asarray(rest_pose, dtype=np.float64).reshape(-1, NUM_JOINTS, 3))
        q = queues or QueueSettings()
        self.queues = CycleQueues(
            len(profile.cycles), profile.fps, q.length_s, q.threshold_s, q.ramp_s, rule=q.rule
        )
        self._clip_sq = [np.einsum("md,md->m", h, h) for h in self._clips]
        self.cycles = profile.cycles
        # Fast per-frame paths, used only if they reproduce the classifier (checked once here).
        self._fast_features: FastFeatureStep | None = None
        self._fast_svm: FastSvm | None = None
        self._nearest: list[NearestFrame] = []
        if FastFeatureStep.supports(self.classifier.features):
            try:
                ff, fs = FastFeatureStep(self.classifier.features), FastSvm(svm)
                why = _self_check(self.classifier, ff, fs, np.asarray(profile.rest_pose, dtype=np.float64))
                nearest = [NearestFrame(h, sq) for h, sq in zip(self._clips, self._clip_sq)]
            except (ValueError, FloatingPointError, IndexError) as exc:
                # A profile that loads but that the fast paths cannot take (their own checks
                # are stricter than the loader's): the reference code decides whether it runs.
                why = f"{type(exc).__name__}: {exc}"
            if why:
                log.warning("fast classifier path disagrees with the reference (%s): using the "
                            "reference (slower)", why)
            else:
                self._fast_features, self._fast_svm, self._nearest = ff, fs, nearest

    def reset(self) -> None:
        """New performer or re-acquired after a loss: empty history and queues."""
        self.classifier.reset()
        if self._fast_features is not None:
            self._fast_features.reset()
        self.queues.reset()

    def calibrate(self, rest_positions: FloatArray) -> None:
        """Rest-pose tuning for a new performer from their rest frames (T, 15, 3), mid-stream:
        the feature history starts over (it holds body coordinates of the old calibration);
        the queues carry on."""
        self.classifier.calibrate(np.asarray(rest_positions, dtype=np.float64).reshape(-1, NUM_JOINTS, 3))
        self.classifier.reset()
        if self._fast_features is not None:
            self._fast_features.reset()  # re-reads the extractor's calibration

    @property
    def fast(self) -> bool:
        """Whether the fast per-frame paths are in use (see :class:`FastFeatureStep`)."""
        return self._fast_features is not None

    def nearest_frame(self, cycle: int, features: FloatArray) -> int:
        """Index of the active cycle's human frame nearest to ``features`` (D,) (float64)."""
        z = (features - self._mean) / self._scale
        h = self._clips[cycle]
        d2 = self._clip_sq[cycle] - 2.0 * (h @ z)
        return int(np.argmin(d2))

    def step(self, positions: FloatArray) -> CouplingResult:
        """Classify one conditioned frame (15, 3) and couple it (see the module docstring)."""
        fast_svm = self._fast_svm
        if self._fast_features is not None and fast_svm is not None:
            x = self._fast_features.step_into(positions)
            z = fast_svm.standardize(x)
            decision = fast_svm.predict_standardized(z)
            seen = self._fast_features.frames_seen
        else:
            x = self.classifier.features.step(positions)
            decision = int(self.classifier.svm.predict(x))
            seen = self.classifier.features.frames_seen
        decision = self.classifier.gate_one(x, decision, seen)
        tg = self.classifier.template_gate
        if tg is not None and (decision >= 0 or tg.rescues):
            # The last frames of body coordinates: the fast stepper's ring buffer, or the
            # extractor's own history (the same values up to rounding).
            ff = self._fast_features
            window = ff.recent_body(tg.window) if ff is not None else self.classifier.features.recent_body(tg.window)
            decision = tg.step(window, decision)
        state = self.queues.update(decision)
        if state.active < 0:
            return CouplingResult(decision, state, -1, None, None)
        k = -1
        if fast_svm is not None:
            k = self._nearest[state.active].nearest(z, math.sqrt(fast_svm.zz), fast_svm.z32)
        if k < 0:
            k = self.nearest_frame(state.active, x)
        cyc = self.cycles[state.active]
        return CouplingResult(decision, state, k, cyc.creature_values[k], cyc.mask)
