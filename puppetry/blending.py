"""Masked blending of the direct and coupled poses (paper Eq. 7), smoothing and clamping.

    y = (1 - m w) y_D + m w y_M

per DOF, m the active cycle's mask and w the coupling weight. With no active cycle, y = y_D.
Then the pose is smoothed over a small window of previous outputs (the paper: "blend the
current pose with the previous poses in a small temporal window"), a weighted moving average
whose weights favour the newest pose, so noise does not pop and latency stays a frame or so;
and finally clamped to the DOF ranges, so nothing downstream ever sees an out-of-range value.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def blend_eq7(y_direct: FloatArray, y_coupled: FloatArray | None, mask: FloatArray | None, weight: float) -> FloatArray:
    """Eq. 7; ``y_coupled`` None (no active cycle) returns ``y_direct``."""
    if y_coupled is None or mask is None or weight <= 0.0:
        return np.asarray(y_direct, dtype=np.float64)
    mw = np.clip(np.asarray(mask, dtype=np.float64), 0.0, 1.0) * min(max(weight, 0.0), 1.0)
    return (1.0 - mw) * y_direct + mw * y_coupled


class Blender:
    """Eq. 7, windowed smoothing and range clamping, one frame at a time."""

    def __init__(self, lower: FloatArray, upper: FloatArray, weights: tuple[float, ...] = (0.5, 0.3, 0.2)) -> None:
        if not weights or any(w < 0 for w in weights) or sum(weights) <= 0:
            raise ValueError("smoothing weights must be non-negative and not all zero")
        self.lower = np.asarray(lower, dtype=np.float64)
        self.upper = np.asarray(upper, dtype=np.float64)
        self.weights = np.asarray(weights, dtype=np.float64) / float(sum(weights))
        self._history: deque[FloatArray] = deque(maxlen=len(weights))
        # Renormalised weights for each history length (shorter right after a reset).
        # (A leading zero weight, e.g. (0, 1), leaves the first frame unsmoothed.)
        self._wn = [np.zeros(0)] + [
            self.weights[:k] / self.weights[:k].sum() if self.weights[:k].sum() > 0 else np.full(k, 1.0 / k)
            for k in range(1, len(weights) + 1)
        ]

    def reset(self) -> None:
        """Forget the smoothing history (after a hold or a performer change)."""
        self._history.clear()

    def step(self, y_direct: FloatArray, y_coupled: FloatArray | None = None, mask: FloatArray | None = None, weight: float = 0.0) -> FloatArray:
        """The creature pose for one frame."""
        y = np.clip(blend_eq7(y_direct, y_coupled, mask, weight), self.lower, self.upper)
        self._history.appendleft(y)
        out = self._wn[len(self._history)] @ np.array(self._history)
        return np.clip(out, self.lower, self.upper)
