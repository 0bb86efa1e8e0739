"""Automatic rest-pose calibration of a new performer (paper section 5.1, online).

The paper's rest-pose tuning needs the new performer's rest pose: they stand still for about a
second. :class:`AutoCalibration` finds that second in the live stream itself, so a show needs no
separate ``puppet rest capture``: it watches the (conditioned) skeleton frames and, the first
time a window of ``window_s`` seconds has the torso and every limb still, hands those frames
back; the classifier is calibrated on them (:meth:`puppetry.classify.model.MotionClassifier.calibrate`)
and the mapping re-solves its offsets from their median pose
(:func:`puppetry.performer.rest_pose_from_frames`, as for a stored performer file).

**Still** means, over the window (frames at the stream's rate, NaN = joint not observed):

- the torso's position has a standard deviation (norm over x, y, z) below ``torso_m``;
- every joint's position *relative to the torso* has one below ``limb_m``;
- every joint is observed in at least ``min_observed`` of the window's frames.

The defaults (1 s, 5 cm, 10 cm) pass a performer standing at rest under Kinect-like jitter
(the synthetic "full" noise: 3-4 cm torso, 6-8 cm at the feet and hands), and no walk, arm
swing or trunk swing (12-30 cm at the moving limb); a very small motion can look still, which
is why only the *first* still second after a performer appears counts: a session starts at rest.

**Once per performer.** After calibrating, the detector stops (no cost per frame) until
:meth:`AutoCalibration.reset`: the performer was lost or another one appeared (the ``lost`` and
``performer`` arguments of :meth:`AutoCalibration.step` do this themselves). The previous
calibration stays in use until the new still second is found (a short tracking loss of the
same person then costs nothing); :attr:`AutoCalibration.calibrating` says a new one is pending.

The live services (mapping, classify) and ``puppet design evaluate`` without ``--rest`` all use
this, with the same settings, so they calibrate on the same frames.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from puppetry.classify.model import MotionClassifier
from puppetry.human import INDEX, NUM_JOINTS
from puppetry.performer import rest_pose_from_frames

FloatArray = NDArray[np.float64]
_TORSO = INDEX["torso"]


@dataclass(frozen=True)
class StillnessSettings:
    """What counts as standing still (see the module docstring)."""

    window_s: float = 1.0
    torso_m: float = 0.05
    limb_m: float = 0.10
    min_observed: float = 0.5


def window_motion(frames: FloatArray) -> tuple[float, float, int]:
    """(torso std, largest joint-relative-to-torso std, that joint) of frames (T, 15, 3), metres,
    NaN-aware; NaN where a joint is never observed."""
    p = np.asarray(frames, dtype=np.float64).reshape(-1, NUM_JOINTS, 3)
    rel = p - p[:, _TORSO : _TORSO + 1]
    if np.isfinite(p).all():
        torso = float(np.linalg.norm(p[:, _TORSO].std(axis=0)))
        limbs = np.linalg.norm(rel.std(axis=0), axis=-1)
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a never-observed joint: NaN
            torso = float(np.linalg.norm(np.nanstd(p[:, _TORSO], axis=0)))
            limbs = np.linalg.norm(np.nanstd(rel, axis=0), axis=-1)
    limbs[_TORSO] = 0.0
    j = int(np.nanargmax(limbs)) if np.isfinite(limbs).any() else 0
    return torso, float(limbs[j]), j


class AutoCalibration:
    """Online detector of a performer's first still second (see the module docstring).

    Feed every frame to :meth:`step`; it returns the window's frames (T, 15, 3), NaN where a
    joint was not observed, on the frame that completes the first still window, else None.
    """

    def __init__(self, fps: float, settings: StillnessSettings | None = None) -> None:
        self.settings = s = settings or StillnessSettings()
        self.fps = float(fps)
        self.frames = max(2, round(s.window_s * self.fps))
        self._buf = np.full((self.frames, NUM_JOINTS, 3), np.nan)
        self._min_seen = max(1, int(np.ceil(s.min_observed * self.frames)))
        #: Calibrations made so far (a new performer, or the same one after a loss, adds one).
        self.count = 0
        #: Seconds from the first frame after the last reset to the frame that calibrated.
        self.found_after_s: float | None = None
        self._performer: int | None = None
        self.reset()

    def reset(self) -> None:
        """Look for a new still window (the performer was lost or changed)."""
        self.calibrating = True
        self._n = 0  # frames seen since the reset
        self._buf[...] = np.nan

    def step(
        self,
        positions: FloatArray,
        conf: FloatArray | list[float] | None = None,
        min_conf: float = 0.3,
        lost: bool = False,
        performer: int = 0,
    ) -> FloatArray | None:
        """One frame (15, 3); joints with ``conf`` below ``min_conf`` (or NaN) count as not
        observed. ``lost`` (the tracker lost the performer) or a new ``performer`` id resets
        first. Returns the still window's frames when it is found, else None."""
        if self._performer is not None and performer != self._performer:
            self.reset()
        self._performer = performer
        if lost:
            self.reset()
            return None
        if not self.calibrating:
            return None
        p = np.array(positions, dtype=np.float64).reshape(NUM_JOINTS, 3)
        if conf is not None:
            c = np.asarray(conf, dtype=np.float64).reshape(NUM_JOINTS)
            p[~(c >= min_conf)] = np.nan
        self._buf[self._n % self.frames] = p
        self._n += 1
        if self._n < self.frames:
            return None
        k = self._n % self.frames
        window = np.concatenate([self._buf[k:], self._buf[:k]])  # oldest first
        seen = np.isfinite(window).all(axis=2).sum(axis=0)
        if int(seen.min()) < self._min_seen:
            return None
        torso, limb, _ = window_motion(window)
        s = self.settings
        if not (torso < s.torso_m and limb < s.limb_m):
            return None
        self.calibrating = False
        self.count += 1
        self.found_after_s = self._n / self.fps
        return window


def rest_pose_of(window: FloatArray) -> FloatArray:
    """The rest pose (15, 3) of a still window, as ``puppet rest capture`` makes it (the median
    of each joint's observed frames)."""
    w = np.asarray(window, dtype=np.float64)
    conf: FloatArray = np.asarray(np.isfinite(w).all(axis=2), dtype=np.float64)
    return rest_pose_from_frames(w, conf, min_frames=1)


def auto_calibrated_decisions(
    classifier: MotionClassifier, positions: FloatArray, settings: StillnessSettings | None = None
) -> tuple[NDArray[np.int64], AutoCalibration]:
    """Decisions (T,) for a take (T, 15, 3) (NaN = joint missing) as the live classify service
    makes them: uncalibrated until the performer's first still second, then calibrated on it
    (feature history restarted there). Returns them with the detector (``found_after_s``)."""
    p = np.asarray(positions, dtype=np.float64)
    auto = AutoCalibration(classifier.settings.fps, settings)
    classifier.reset()
    out = np.empty(len(p), dtype=np.int64)
    for i, frame in enumerate(p):
        window = auto.step(frame)
        if window is not None:
            classifier.calibrate(window)
            classifier.reset()
        out[i] = classifier.step(frame)
    return out, auto
