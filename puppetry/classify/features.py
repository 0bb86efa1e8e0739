"""Runtime features of the motion classifier (paper section 4.2.2), shared by training and the
live path: per frame, causal, identical in batch and online.

**Classes.** One class per cycle take, indexed 0..K-1 in the order of ``cycle_takes``, plus
**None = -1** (the performer mimics no registered cycle). :attr:`puppetry.classify.model.MotionClassifier.classes`
names the cycle classes; :data:`NONE` (-1) is the None decision everywhere (``predict``,
``step``, the queues of :mod:`puppetry.classify.queues`); its label is :data:`NONE_LABEL`.


**Features** (:class:`FeatureExtractor`), per frame, causal, identical in batch and online:

1. Missing joints (NaN) hold their last observed position (the paper extrapolates; holding is
   the bounded version of that). A joint not yet observed since :meth:`~FeatureExtractor.reset`
   takes the torso's position; a frame without any observation so far is all zeros.
2. Root coordinates: minus the torso, heading undone (:func:`puppetry.features.kinematics.to_root`).
3. ``recipe="robust"`` only: times ``reference_scale / performer_scale``, where a scale is the
   sum of the 14 median bone lengths of a rest take (pose independent, so robust to how still
   the performer stands), so a child's mimic lands where the designer's would; then minus the
   performer's own rest pose (the median scaled root coordinates of their rest take). Before a
   performer is calibrated (:meth:`MotionClassifier.calibrate`) the designer's values are used.
4. Velocity and acceleration of (3) from the causal least-squares quadratic over the last
   ``derivative_window`` frames (:func:`puppetry.features.kinematics.derivatives`); the robust
   recipe uses a longer window (15 frames = 0.5 s at 30 Hz): at 3.5 m a Kinect's jitter is
   2-4 cm and a 7-frame acceleration is then mostly noise.
5. ``recipe="robust"`` only: a summary of the last ``summary_s`` (0.8) seconds of (3):
   per-dimension mean and standard deviation. The std is what tells a cycle (periodic motion:
   large std) from a static pose that happens to lie on the cycle's path (std near 0).
   The robust recipe adds **axis shares** (``axis_share``): per joint, its window std per
   axis over the norm of the three (plus a 3 cm floor), which way the joint moves whatever
   its amplitude; a wave and a knock move the same hand at the same place, side to side and
   forward. It also adds **pair correlations** (``pair_corr``): per mirror pair of joints
   (shoulders, elbows, hands, hips, knees, feet) and axis, the window correlation of the left
   and the right joint, tempo and amplitude invariant: how the limbs move together (a jog's
   feet in antiphase, a clap's hands towards each other). (``log_std`` / ``velocity_std`` add
   log-std and velocity-std blocks; off by default: neither helped on the synthetic naive
   users.)

So the paper recipe gives the paper's 135 dimensions (45 position + 45 velocity + 45
acceleration) and the robust recipe 288 (+45 window mean +45 window std +45 axis shares +18
pair correlations).

**Standardization.** ``StandardScaler`` statistics of the training samples (stored). The
robust recipe floors each dimension's scale (``scale^2 + floor^2``): by the std that dimension
shows for a still pose under ``noise_floor_m`` (5 cm) of AR(1) jitter, run through the same
feature pipeline, and, for position-like blocks (pos, mean, std), by ``pose_floor_m`` (8 cm),
how far a performer's joints sit or move differently from the designer's. Without the floors a
dimension nearly constant in the designer's data (a still joint's window std) becomes a hair
trigger: any real performer lies "many standard deviations" away and falls into None.


Training (the recipes, None data, augmentation, hyper-parameters) is
:mod:`puppetry.design.classifier`; the trained model is :mod:`puppetry.classify.model`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray

from puppetry.features.kinematics import derivative_weights, derivatives, to_root
from puppetry.human import INDEX, NUM_JOINTS, PARENT_INDEX

FloatArray = NDArray[np.float64]

#: The None decision (no registered cycle).
NONE = -1
#: Label of the None class in label files and tables.
NONE_LABEL = "none"

_ROOT = INDEX["torso"]
#: Floors inside the log of window std features (metres, metres per second).
_LOG_FLOOR_POS = 0.01
_LOG_FLOOR_VEL = 0.1
#: Floor (metres) of the axis-share denominator: a still joint's shares are about 0.
_SHARE_FLOOR = 0.03
#: Mirror pairs (left, right) of the pair-correlation features.
_PAIRS: tuple[tuple[int, int], ...] = tuple(
    (INDEX[f"left_{j}"], INDEX[f"right_{j}"])
    for j in ("shoulder", "elbow", "hand", "hip", "knee", "foot")
)
_PAIR_L = np.array([3 * lj + a for lj, _ in _PAIRS for a in range(3)])
_PAIR_R = np.array([3 * rj + a for _, rj in _PAIRS for a in range(3)])
#: Both sides in one index (left columns first), so one gather takes both.
_PAIR_LR = np.concatenate([_PAIR_L, _PAIR_R])
#: Features of the ``pair_corr`` block (mirror pairs x axes).
PAIR_FEATURES = 3 * len(_PAIRS)
#: Floor (metres) of the pair correlation's denominator: still limbs give about 0.
_PAIR_FLOOR = 0.02
def pair_products(deviations: FloatArray) -> FloatArray:
    """Per frame, the products of the mirror pairs' deviations (m, 18) of ``deviations`` (m, 45)
    from the window's mean; their mean over the window is the pairs' covariance."""
    both = deviations[..., _PAIR_LR]
    n = _PAIR_L.size
    return both[..., :n] * both[..., n:]  # type: ignore[no-any-return]


def pair_ratio(cov: FloatArray, std: FloatArray) -> FloatArray:
    """The ``pair_corr`` block (18,) from the pairs' covariance (18,) and the window's std (45,)."""
    both = std[..., _PAIR_LR]
    n = _PAIR_L.size
    return cov / (both[..., :n] * both[..., n:] + _PAIR_FLOOR**2)  # type: ignore[no-any-return]


def pair_correlations(deviations: FloatArray, std: FloatArray) -> FloatArray:
    """The ``pair_corr`` block (18,) of one window: ``deviations`` (m, 45) from the window's
    mean, ``std`` (45,) the window's std (see :attr:`FeatureSettings.pair_corr`)."""
    return pair_ratio(np.mean(pair_products(deviations), axis=0), std)


_BONES: tuple[tuple[int, int], ...] = tuple((p, c) for c, p in enumerate(PARENT_INDEX) if p >= 0)


@dataclass(frozen=True)
class FeatureSettings:
    """What the feature extractor computes (stored with the model)."""

    fps: float
    derivative_window: int = 7
    summary_frames: int = 0
    normalise_scale: bool = False
    subtract_rest: bool = False
    #: Window std features as log(std + floor) (floors: 1 cm, 0.1 m/s), so a performer's
    #: amplitude and tempo become shifts rather than scalings.
    log_std: bool = False
    #: Add the window std of the velocity (with the position std it encodes the tempo).
    velocity_std: bool = False
    #: Add, per mirror pair of joints (shoulders, elbows, hands, hips, knees, feet) and axis,
    #: the window covariance of the left and right joint over (sd_l sd_r + 2 cm^2): about +1
    #: in phase, -1 in antiphase (gaits), 0 when either side is still. Tempo and amplitude
    #: invariant.
    pair_corr: bool = False
    #: Add, per joint and axis, the share of the joint's window motion along that axis:
    #: ``std_axis / (|std| + floor)`` (floor :data:`_SHARE_FLOOR`). Amplitude invariant; tells
    #: a side-to-side wave from a forward knock of the same hand at the same place.
    axis_share: bool = False

    @classmethod
    def from_config(cls, config: Any, fps: float) -> FeatureSettings:
        """From a training recipe (:class:`puppetry.design.classifier.ClassifierConfig`, its
        fields resolved) at ``fps``."""
        summary = round(float(config.summary_s or 0.0) * fps)
        return cls(
            fps=float(fps),
            derivative_window=int(config.derivative_window),  # type: ignore[arg-type]
            # A 1-frame "window" has std 0 everywhere: no summary then.
            summary_frames=summary if summary >= 2 else 0,
            normalise_scale=bool(config.normalise_scale),
            subtract_rest=bool(config.subtract_rest),
            log_std=bool(config.log_std),
            velocity_std=bool(config.velocity_std),
            pair_corr=bool(config.pair_corr) and summary >= 2,
            axis_share=bool(getattr(config, "axis_share", False)) and summary >= 2,
        )

    def kinds(self) -> list[str]:
        """The feature blocks (45 dims each) in order."""
        out = ["pos", "vel", "acc"]
        if self.summary_frames:
            out += ["mean", "lstd" if self.log_std else "std"]
            if self.velocity_std:
                out.append("lvstd" if self.log_std else "vstd")
            if self.axis_share:
                out.append("share")
        return out

    @property
    def dim(self) -> int:
        """Feature dimension: 135 (paper), plus 45 per summary block, plus 18 pair features."""
        return 3 * NUM_JOINTS * len(self.kinds()) + (3 * len(_PAIRS) if self.pair_corr else 0)

    def names(self) -> list[str]:
        """Name of every feature dimension, e.g. ``"vel:left_hand:y"``, ``"corr:left_knee:y"``."""
        from puppetry.human import JOINTS

        out = [f"{k}:{j}:{a}" for k in self.kinds() for j in JOINTS for a in "xyz"]
        if self.pair_corr:
            out += [f"corr:{JOINTS[lj]}:{a}" for lj, _ in _PAIRS for a in "xyz"]
        return out


# -- body scale, filling ------------------------------------------------------------------------


def body_scale(positions: FloatArray) -> float:
    """Sum of the 14 median bone lengths (metres) over frames (T, 15, 3); NaN frames skipped."""
    p = np.asarray(positions, dtype=np.float64).reshape(-1, NUM_JOINTS, 3)
    total = 0.0
    for par, ch in _BONES:
        length = np.linalg.norm(p[:, ch] - p[:, par], axis=-1)
        finite = length[np.isfinite(length)]
        if finite.size == 0:
            raise ValueError("body_scale: a bone is never observed in the calibration frames")
        total += float(np.median(finite))
    return total


def fill_missing(positions: FloatArray) -> FloatArray:
    """Causal fill (T, 15, 3): hold each joint's last observation (see the module docstring)."""
    p = np.asarray(positions, dtype=np.float64)
    t = p.shape[0]
    ok = np.all(np.isfinite(p), axis=-1)  # (T, 15)
    idx = np.arange(t)[:, None]
    last = np.maximum.accumulate(np.where(ok, idx, -1), axis=0)  # (T, 15)
    out = np.take_along_axis(p, np.maximum(last, 0)[..., None], axis=0)
    seen = last >= 0
    torso = np.where(seen[:, _ROOT, None], out[:, _ROOT], 0.0)
    out = np.where(seen[..., None], out, torso[:, None, :])
    return out


def hold_last(last: FloatArray, frame: FloatArray) -> FloatArray:
    """One frame (15, 3) of :func:`fill_missing`, online: ``last`` (15, 3, NaN = never seen)
    takes the frame's observed joints in place; returns a filled copy (a joint never seen takes
    the torso's position, or zeros if the torso was never seen either)."""
    ok = np.all(np.isfinite(frame), axis=-1)
    last[ok] = frame[ok]
    filled = last.copy()
    seen = np.all(np.isfinite(filled), axis=-1)
    filled[~seen] = filled[_ROOT] if seen[_ROOT] else 0.0
    return filled


class FeatureExtractor:
    """Causal per-frame features, online (:meth:`step`) and in batch (:meth:`transform`).

    ``transform(P)`` equals ``reset()`` followed by ``step`` on every frame of ``P`` (up to
    floating-point summation order), and does not touch the online state.

    Args:
        settings: what to compute.
        reference_scale: the designer's body scale (robust recipe's size normalisation).
        reference_rest: (15, 3) the designer's rest pose in (scaled) root coordinates.
    """

    def __init__(
        self,
        settings: FeatureSettings,
        reference_scale: float = 1.0,
        reference_rest: FloatArray | None = None,
    ) -> None:
        self.settings = settings
        self.reference_scale = float(reference_scale)
        self.reference_rest = (
            np.zeros((NUM_JOINTS, 3))
            if reference_rest is None
            else np.asarray(reference_rest, dtype=np.float64).reshape(NUM_JOINTS, 3)
        )
        self.performer_scale = self.reference_scale
        self.performer_rest = self.reference_rest.copy()
        wv, wa = derivative_weights(settings.derivative_window)
        self._wv, self._wa = wv, wa
        self._hist = max(settings.derivative_window, settings.summary_frames, 1)
        self.reset()

    # -- calibration ------------------------------------------------------------------------

    def _factor(self) -> float:
        if not self.settings.normalise_scale:
            return 1.0
        return self.reference_scale / self.performer_scale

    def rest_pose(self, rest_positions: FloatArray, scale: float) -> FloatArray:
        """Median scaled root coordinates (15, 3) of rest frames for a body of ``scale``."""
        p = np.asarray(rest_positions, dtype=np.float64)
        factor = self.reference_scale / scale if self.settings.normalise_scale else 1.0
        return np.median(to_root(fill_missing(p)) * factor, axis=0)  # type: ignore[no-any-return]

    def calibrate(self, rest_positions: FloatArray) -> None:
        """Measure a performer's body scale and rest pose from their rest take (T, 15, 3)."""
        scale = body_scale(rest_positions)
        self.performer_scale = scale
        self.performer_rest = self.rest_pose(rest_positions, scale)

    def uncalibrate(self) -> None:
        """Back to the designer's scale and rest pose."""
        self.performer_scale = self.reference_scale
        self.performer_rest = self.reference_rest.copy()

    # -- online -------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget the history (a new take): the next frame is treated as the first."""
        self._last = np.full((NUM_JOINTS, 3), np.nan)
        self._buf = np.zeros((self._hist, NUM_JOINTS, 3))
        self._vbuf = np.zeros((max(self.settings.summary_frames, 1), 3 * NUM_JOINTS))
        self._n = 0

    def _body(self, r: FloatArray) -> FloatArray:
        """Root coordinates (..., 15, 3) to the robust recipe's scaled, rest-relative ones."""
        out = r * self._factor()
        if self.settings.subtract_rest:
            out = out - self.performer_rest
        return out

    # -- what a faster online stepper needs (puppetry.coupling.FastFeatureStep) -----------------

    @property
    def history_frames(self) -> int:
        """Frames of body coordinates :meth:`step` keeps (derivative window or summary window)."""
        return self._hist

    @property
    def derivative_weights(self) -> tuple[FloatArray, FloatArray]:
        """Copies of the per-frame velocity and acceleration weights (oldest first), per frame
        (multiply by fps, fps squared for per-second units), as :meth:`step` applies them."""
        return self._wv.copy(), self._wa.copy()

    def recent_body(self, n: int) -> FloatArray:
        """The body coordinates (n, 15, 3) of the last ``n`` frames stepped, newest last (a
        view; before ``n`` frames the first frame stands in for the earlier ones, as after a
        reset); ``n`` at most :attr:`history_frames`."""
        if not 0 < n <= self._hist:
            raise ValueError(f"recent_body: n must be 1..{self._hist}, got {n}")
        return self._buf[self._hist - n :]

    def body(self, r: FloatArray) -> FloatArray:
        """Step 3 of the module docs: root coordinates (..., 15, 3) to body coordinates (scaled
        and rest-relative for the robust recipe), with the current calibration."""
        return self._body(r)

    def body_affine(self) -> tuple[float, FloatArray]:
        """(factor, offset) with ``body(r) == r * factor - offset`` under the current
        calibration (offset zeros without rest subtraction), for code that folds the factor
        into a rotation."""
        offset = self.performer_rest if self.settings.subtract_rest else np.zeros((NUM_JOINTS, 3))
        return self._factor(), offset.copy()

    def summary_blocks(self, mean: FloatArray, std: FloatArray, vstd: FloatArray) -> list[FloatArray]:
        """The summary feature blocks from the window's mean, std and velocity std (45,) each:
        the blocks after pos, vel, acc in :meth:`FeatureSettings.kinds` order (pair
        correlations, if enabled, not included)."""
        return self._summary(mean, std, vstd)

    def clone(self) -> FeatureExtractor:
        """A new extractor with the same settings and calibration and an empty history."""
        out = FeatureExtractor(self.settings, self.reference_scale, self.reference_rest)
        out.performer_scale = self.performer_scale
        out.performer_rest = self.performer_rest.copy()
        return out

    def step(self, positions: FloatArray) -> FloatArray:
        """Features (D,) of the newest frame (15, 3) (NaN = joint missing)."""
        p = np.asarray(positions, dtype=np.float64).reshape(NUM_JOINTS, 3)
        filled = hold_last(self._last, p)
        x = self._body(to_root(filled))
        if self._n == 0:
            self._buf[:] = x  # padded with the first frame, as kinematics.derivatives does
        else:
            self._buf = np.roll(self._buf, -1, axis=0)
            self._buf[-1] = x
        self._n += 1
        s = self.settings
        w = s.derivative_window
        recent = self._buf[self._hist - w :]
        vel = np.zeros_like(x)
        acc = np.zeros_like(x)
        for i in range(w):
            vel += self._wv[i] * recent[i]
            acc += self._wa[i] * recent[i]
        v = (vel * s.fps).reshape(-1)
        parts = [x.reshape(-1), v, (acc * s.fps * s.fps).reshape(-1)]
        if s.summary_frames:
            win = self._buf[self._hist - s.summary_frames :].reshape(s.summary_frames, -1)
            if self._n == 1:
                self._vbuf[:] = v
            else:
                self._vbuf = np.roll(self._vbuf, -1, axis=0)
                self._vbuf[-1] = v
            mean, std = win.mean(axis=0), win.std(axis=0)
            parts += self._summary(mean, std, self._vbuf.std(axis=0))
            if s.pair_corr:
                parts.append(pair_correlations(win - mean, std))
        return np.concatenate(parts)

    def _summary(self, mean: FloatArray, std: FloatArray, vstd: FloatArray) -> list[FloatArray]:
        s = self.settings
        share = None
        if s.axis_share:
            per_joint = std.reshape(*std.shape[:-1], NUM_JOINTS, 3)
            norm = np.sqrt(np.sum(per_joint * per_joint, axis=-1, keepdims=True))
            share = (per_joint / (norm + _SHARE_FLOOR)).reshape(std.shape)
        if s.log_std:
            std, vstd = np.log(std + _LOG_FLOOR_POS), np.log(vstd + _LOG_FLOOR_VEL)
        out = [mean, std, vstd] if s.velocity_std else [mean, std]
        if share is not None:
            out.append(share)
        return out

    # -- batch --------------------------------------------------------------------------------

    def body_coordinates(self, positions: FloatArray) -> FloatArray:
        """Filled, root, (scaled, rest-relative) coordinates (T, 15, 3): step 1-3 of the docs."""
        return self._body(to_root(fill_missing(positions)))

    def transform(self, positions: FloatArray) -> FloatArray:
        """Features (T, D) of a take (T, 15, 3), as :meth:`step` frame by frame after a reset."""
        x = self.body_coordinates(positions)
        return self.features_of_body(x)

    def features_of_body(self, x: FloatArray) -> FloatArray:
        """Features (T, D) from body coordinates (T, 15, 3) (see :meth:`body_coordinates`)."""
        s = self.settings
        t = x.shape[0]
        if t == 0:
            return np.zeros((0, s.dim))
        vel, acc = derivatives(x, s.fps, s.derivative_window)
        parts = [x.reshape(t, -1), vel.reshape(t, -1), acc.reshape(t, -1)]
        if s.summary_frames:
            m = s.summary_frames
            flat = x.reshape(t, -1)
            pad = np.concatenate([np.repeat(flat[:1], m - 1, axis=0), flat], axis=0)
            win = sliding_window_view(pad, m, axis=0)  # (T, 45, m)
            vflat = parts[1]
            vpad = np.concatenate([np.repeat(vflat[:1], m - 1, axis=0), vflat], axis=0)
            vwin = sliding_window_view(vpad, m, axis=0)
            mean, std = win.mean(axis=-1), win.std(axis=-1)
            parts += self._summary(mean, std, vwin.std(axis=-1))
            if s.pair_corr:
                d = win - mean[..., None]
                cov = np.mean(d[:, _PAIR_L] * d[:, _PAIR_R], axis=-1)
                parts.append(pair_ratio(cov, std))
        return np.concatenate(parts, axis=1)

    @property
    def frames_seen(self) -> int:
        """Frames stepped since the last reset."""
        return self._n

    @property
    def warmup(self) -> int:
        """Frames after a reset before every feature sees only real history."""
        return self._hist - 1
