"""Jitter filters for live skeletons: the One Euro filter (Casiez, Roussel, Vogel, CHI 2012).

A first-order low-pass whose cutoff rises with speed: at rest the cutoff is ``min_cutoff`` (Hz)
and jitter is smoothed away; when the signal moves at speed ``s`` (units per second) the cutoff
is ``min_cutoff + beta * s``, so fast motion passes with little lag. The speed is itself
low-passed at ``d_cutoff``.

:class:`OneEuroFilter` filters an array of points at once (shape ``(n, d)``; a scalar or a
vector is one point). The speed of a point is the norm of its velocity over the last axis, so a
3D joint is filtered the same way whatever direction it moves in. Points that arrive NaN are
passed through as NaN and their state is kept; a point whose last finite sample is older than
``reset_s`` starts afresh (no smoothing across a long gap). Pure: time is passed in, in seconds.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def smoothing_factor(cutoff_hz: FloatArray | float, dt_s: FloatArray | float) -> FloatArray:
    """The exponential smoothing factor of a first-order low-pass at ``cutoff_hz`` for step ``dt_s``."""
    tau = 1.0 / (2.0 * math.pi * np.asarray(cutoff_hz, dtype=np.float64))
    return np.asarray(1.0 / (1.0 + tau / dt_s), dtype=np.float64)


class OneEuroFilter:
    """The One Euro filter over ``(n, d)`` points (see the module docstring).

    Args:
        min_cutoff: cutoff in Hz at zero speed (lower: smoother at rest, more lag).
        beta: how fast the cutoff rises with speed, Hz per (unit/s) (higher: less lag when moving).
        d_cutoff: cutoff in Hz of the speed estimate.
        reset_s: a point unseen this long restarts from its next sample.
    """

    def __init__(self, min_cutoff: float = 1.0, beta: float = 0.0, d_cutoff: float = 1.0, reset_s: float = 0.5) -> None:
        if min_cutoff <= 0 or d_cutoff <= 0:
            raise ValueError(f"One Euro cutoffs must be positive, got min_cutoff={min_cutoff}, d_cutoff={d_cutoff}")
        if beta < 0:
            raise ValueError(f"One Euro beta must be >= 0, got {beta}")
        self.min_cutoff = float(min_cutoff)
        self.beta = float(beta)
        self.d_cutoff = float(d_cutoff)
        self.reset_s = float(reset_s)
        self._x: FloatArray | None = None  # filtered value per point
        self._dx: FloatArray | None = None  # filtered velocity per point
        self._t: FloatArray | None = None  # time of each point's last finite sample (NaN = never)
        self._shape: tuple[int, ...] = ()

    def reset(self) -> None:
        """Forget everything: the next sample is passed through unchanged."""
        self._x = self._dx = self._t = None

    def __call__(self, t_s: float, x: ArrayLike) -> FloatArray:
        """Filter the sample ``x`` taken at ``t_s`` (seconds); returns an array of x's shape."""
        a = np.asarray(x, dtype=np.float64)
        shape = a.shape
        pts = a.reshape(1, -1) if a.ndim < 2 else a.reshape(-1, a.shape[-1])
        if self._x is None or self._shape != shape:
            self._shape = shape
            self._x = np.full(pts.shape, np.nan)
            self._dx = np.zeros(pts.shape)
            self._t = np.full(pts.shape[0], np.nan)
        assert self._dx is not None and self._t is not None
        finite = np.all(np.isfinite(pts), axis=1)
        out = np.full(pts.shape, np.nan)
        dt = t_s - self._t  # NaN where never seen
        fresh = finite & (~np.isfinite(dt) | (dt > self.reset_s))
        same = finite & ~fresh & (dt <= 0)  # a repeated or out-of-order time: hold
        run = finite & ~fresh & ~same
        if np.any(fresh):
            self._x[fresh] = pts[fresh]
            self._dx[fresh] = 0.0
            self._t[fresh] = t_s
        if np.any(same):
            out[same] = self._x[same]
        if np.any(run):
            d = dt[run][:, None]
            xp = self._x[run]
            dx = (pts[run] - xp) / d
            a_d = smoothing_factor(self.d_cutoff, d)
            edx = a_d * dx + (1.0 - a_d) * self._dx[run]
            speed = np.linalg.norm(edx, axis=1, keepdims=True)
            cutoff = self.min_cutoff + self.beta * speed
            a_x = smoothing_factor(cutoff, d)
            self._x[run] = a_x * pts[run] + (1.0 - a_x) * xp
            self._dx[run] = edx
            self._t[run] = t_s
        out[fresh | run] = self._x[fresh | run]
        return out.reshape(shape)
