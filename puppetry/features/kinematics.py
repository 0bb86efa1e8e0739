"""Body frame and filtered derivatives shared by the feature pool and the classifier.

Decisions (the paper leaves these open; see ``../shared/notes/paper-equations.md``):

- **Root** is the torso joint (NiTE's TORSO, between the shoulders and the hips).
- **Root coordinates** are positions relative to the root, rotated by the inverse of the
  performer's heading (yaw about y), so a performer standing at another angle to the sensor
  gives the same root-coordinate features. Heading comes from the hip and shoulder lines
  (performer's right, projected on the floor plane); heading 0 = facing the sensor (-z).
- **Velocity and acceleration** are not raw finite differences: at 30 Hz, sensor jitter of a
  centimetre makes a finite-difference acceleration mostly noise. They are the first and second
  derivative, at the newest frame, of a least-squares quadratic fitted over the last ``window``
  frames: a causal FIR filter, so the batch evaluator (design) and the per-frame evaluator
  (runtime, a ring buffer of past frames) give identical numbers.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from puppetry.human import INDEX

FloatArray = NDArray[np.float64]

ROOT = INDEX["torso"]
_LS, _RS = INDEX["left_shoulder"], INDEX["right_shoulder"]
_LH, _RH = INDEX["left_hip"], INDEX["right_hip"]

#: Default derivative window (frames at 30 Hz: 7 frames = 0.23 s).
DEFAULT_WINDOW = 7


def heading(positions: FloatArray) -> FloatArray:
    """Yaw (radians, about +y) of the performer per frame; 0 when facing the sensor.

    ``positions`` is (..., 15, 3). The performer's right vector is the mean of the left->right
    hip and shoulder vectors, projected on the floor; facing the sensor it is +x.
    """
    p = np.asarray(positions, dtype=np.float64)
    right = (p[..., _RH, :] - p[..., _LH, :]) + (p[..., _RS, :] - p[..., _LS, :])
    # rotation about +y by yaw maps +x to (cos, 0, -sin)
    return np.arctan2(-right[..., 2], right[..., 0])


def yaw_matrix(yaw: FloatArray) -> FloatArray:
    """Rotation matrices (..., 3, 3) about +y by ``yaw``."""
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.zeros(np.shape(yaw) + (3, 3))
    m[..., 0, 0] = c
    m[..., 0, 2] = s
    m[..., 1, 1] = 1.0
    m[..., 2, 0] = -s
    m[..., 2, 2] = c
    return m


def to_root(positions: FloatArray, yaw: FloatArray | None = None) -> FloatArray:
    """Root-coordinate positions (..., 15, 3): minus the torso, heading undone.

    ``yaw`` overrides the per-frame heading (e.g. a heading smoothed over time or fixed at
    the performer's rest pose).
    """
    p = np.asarray(positions, dtype=np.float64)
    rel = p - p[..., ROOT : ROOT + 1, :]
    y = heading(p) if yaw is None else np.asarray(yaw, dtype=np.float64)
    inv = yaw_matrix(-y)  # (..., 3, 3)
    return np.einsum("...ij,...kj->...ki", inv, rel)


def derivative_weights(window: int = DEFAULT_WINDOW) -> tuple[FloatArray, FloatArray]:
    """Causal FIR weights (oldest first) giving d/dk and d2/dk2 at the newest of ``window`` frames.

    Multiply by fps (and fps squared) for per-second units. From the least-squares quadratic
    through samples at k = -(window-1) .. 0, evaluated at k = 0.
    """
    if window < 3:
        raise ValueError("derivative window must be at least 3 frames")
    k = np.arange(-(window - 1), 1, dtype=np.float64)
    vander = np.stack([np.ones_like(k), k, k * k], axis=1)  # (W, 3)
    pinv = np.linalg.pinv(vander)  # (3, W): coefficients c0, c1, c2
    return pinv[1], 2.0 * pinv[2]


def derivatives(
    x: FloatArray, fps: float, window: int = DEFAULT_WINDOW
) -> tuple[FloatArray, FloatArray]:
    """Velocity and acceleration of a signal (T, ...) along axis 0, causal, per second.

    The first ``window - 1`` frames use the available history padded with the first frame
    (a performer at rest before the take), exactly as the runtime ring buffer starts.
    """
    x = np.asarray(x, dtype=np.float64)
    wv, wa = derivative_weights(window)
    pad = np.concatenate([np.repeat(x[:1], window - 1, axis=0), x], axis=0)
    t = x.shape[0]
    vel = np.zeros_like(x)
    acc = np.zeros_like(x)
    for i in range(window):
        seg = pad[i : i + t]
        vel += wv[i] * seg
        acc += wa[i] * seg
    return vel * fps, acc * fps * fps
