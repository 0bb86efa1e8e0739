"""Masked blending of the direct and coupled poses (paper Eq. 7), smoothing and clamping.

    y = (1 - m w) y_D + m w y_M

per DOF, m the active cycle's mask and w the coupling weight. With no active cycle, y = y_D.
Then the pose is smoothed over a small window of previous outputs (the paper: "blend the
current pose with the previous poses in a small temporal window"), a weighted moving average
whose weights favour the newest pose, so noise does not pop and latency stays a frame or so;
and finally clamped to the DOF ranges, so nothing downstream ever sees an out-of-range value.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def clip_mask(mask: FloatArray | list[float]) -> FloatArray:
    """The mask clipped to 0..1 (a new array), as :func:`blend_eq7` applies it."""
    # maximum then minimum: what np.clip computes, without its Python wrapper
    return np.minimum(np.maximum(np.asarray(mask, dtype=np.float64), 0.0), 1.0)


def blend_eq7(
    y_direct: FloatArray, y_coupled: FloatArray | None, mask: FloatArray | None, weight: float, mask_clipped: bool = False
) -> FloatArray:
    """Eq. 7; ``y_coupled`` None (no active cycle) returns ``y_direct``.

    ``mask_clipped``: the mask is :func:`clip_mask`'s output already (clipping it again would
    give the same values), so it is used as it is.
    """
    if y_coupled is None or mask is None or weight <= 0.0:
        return np.asarray(y_direct, dtype=np.float64)
    mw = (np.asarray(mask, dtype=np.float64) if mask_clipped else clip_mask(mask)) * min(max(weight, 0.0), 1.0)
    return (1.0 - mw) * y_direct + mw * y_coupled


class Blender:
    """Eq. 7, windowed smoothing and range clamping, one frame at a time."""

    def __init__(self, lower: FloatArray, upper: FloatArray, weights: tuple[float, ...] = (0.5, 0.3, 0.2)) -> None:
        if not weights or any(w < 0 for w in weights) or sum(weights) <= 0:
            raise ValueError("smoothing weights must be non-negative and not all zero")
        self.lower = np.asarray(lower, dtype=np.float64)
        self.upper = np.asarray(upper, dtype=np.float64)
        self.weights = np.asarray(weights, dtype=np.float64) / float(sum(weights))
        # Renormalised weights for each history length (shorter right after a reset).
        # (A leading zero weight, e.g. (0, 1), leaves the first frame unsmoothed.)
        self._wn = [np.zeros(0)] + [
            self.weights[:k] / self.weights[:k].sum() if self.weights[:k].sum() > 0 else np.full(k, 1.0 / k)
            for k in range(1, len(weights) + 1)
        ]
        # The history, newest first, in a doubled ring buffer: every pose is written at k and
        # k + n, so the window _ring[k : k + len] is a contiguous view (no per-frame stacking).
        self._n = len(weights)
        self._ring = np.zeros((2 * self._n, len(self.lower)))
        self.reset()

    def reset(self) -> None:
        """Forget the smoothing history (after a hold or a performer change)."""
        self._head = 0  # slot of the newest pose
        self._len = 0

    def step(
        self,
        y_direct: FloatArray,
        y_coupled: FloatArray | None = None,
        mask: FloatArray | None = None,
        weight: float = 0.0,
        mask_clipped: bool = False,
    ) -> FloatArray:
        """The creature pose for one frame (``mask_clipped``: see :func:`blend_eq7`)."""
        lo, hi = self.lower, self.upper
        y = np.minimum(np.maximum(blend_eq7(y_direct, y_coupled, mask, weight, mask_clipped), lo), hi)
        n = self._n
        k = self._head = (self._head - 1) % n
        ring = self._ring
        ring[k] = y
        ring[k + n] = y
        if self._len < n:
            self._len += 1
        out = self._wn[self._len].dot(ring[k : k + self._len])
        np.maximum(out, lo, out=out)
        np.minimum(out, hi, out=out)
        return out
