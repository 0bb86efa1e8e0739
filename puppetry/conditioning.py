"""Skeleton conditioning: missing and low-confidence joints (paper section 5.1).

The paper extrapolates a missing marker "from its previous trajectory". Here each joint keeps
its last few valid positions; while it is missing (NaN, or confidence below ``min_conf``) its
position is extrapolated with its last velocity, decaying to zero (a damped constant-velocity
model, so a short dropout continues the motion and a long one settles instead of flying off).
After ``max_extrapolate_s`` the joint holds its last estimate and the frame is flagged stale;
when every joint is missing the performer is lost. Nothing here ever returns NaN.

Pure: the caller passes frame times; no clock.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from protocol.frames import SKEL_EXTRAPOLATED, SKEL_LOST, SKEL_STALE, SKEL_TRACKED
from puppetry.human import NUM_JOINTS, PARENT_INDEX

FloatArray = NDArray[np.float64]


@dataclass
class ConditionerConfig:
    """Settings of :class:`JointConditioner`."""

    min_conf: float = 0.3  # below this a joint counts as missing
    max_extrapolate_s: float = 0.5  # extrapolate this long, then hold and flag stale
    velocity_decay_s: float = 0.15  # time constant of the extrapolation velocity's decay
    max_speed_mps: float = 5.0  # extrapolation velocity is clamped to a plausible speed


def _row_norms(v: FloatArray) -> FloatArray:
    """Euclidean norm of each row of (n, 3) ``v``, as an (n, 1) column (both paths use it, so
    they agree to the bit)."""
    return np.sqrt(np.einsum("ij,ij->i", v, v))[:, None]


class JointConditioner:
    """Fills missing joints frame by frame; see the module docstring."""

    def __init__(self, config: ConditionerConfig | None = None) -> None:
        self.config = config or ConditionerConfig()
        self.reset()

    def reset(self) -> None:
        """Forget all history (new performer)."""
        self._last = np.full((NUM_JOINTS, 3), np.nan)
        self._vel = np.zeros((NUM_JOINTS, 3))
        self._last_t = np.full(NUM_JOINTS, np.nan)  # time of the last valid observation
        self._est = np.full((NUM_JOINTS, 3), np.nan)
        self.extrapolated = 0
        self.stale_frames = 0

    def _step_all_valid(self, t_s: float, p: FloatArray, c: FloatArray) -> tuple[FloatArray, FloatArray, int]:
        """The common case (every joint tracked and seen before) without masking: the same
        arithmetic as :meth:`step`'s general path, a few times faster."""
        cfg = self.config
        gap = np.maximum(t_s - self._last_t, 1e-3)
        v = (p - self._last) / gap[:, None]
        speed = _row_norms(v)
        v *= np.minimum(1.0, cfg.max_speed_mps / np.maximum(speed, 1e-9))
        self._vel = 0.5 * self._vel + 0.5 * v
        self._last = p.copy()  # never aliased: the general path updates them row by row
        self._last_t.fill(t_s)
        self._est = self._last.copy()
        return self._last.copy(), c.copy(), SKEL_TRACKED

    def step(self, t_s: float, positions: FloatArray, conf: FloatArray) -> tuple[FloatArray, FloatArray, int]:
        """Condition one frame: returns (positions (15,3) without NaN, conf (15,), flags)."""
        cfg = self.config
        p = np.asarray(positions, dtype=np.float64).reshape(NUM_JOINTS, 3)
        c = np.asarray(conf, dtype=np.float64).reshape(NUM_JOINTS)
        if not np.isfinite(c).all():
            c = np.nan_to_num(c, nan=0.0)
        valid = (c >= cfg.min_conf) & np.isfinite(p).all(axis=1)
        if valid.all() and np.isfinite(self._last_t).all():
            return self._step_all_valid(t_s, p, c)
        out = np.where(valid[:, None], p, 0.0)
        out_conf = np.where(valid, c, 0.0)
        flags = 0
        # Valid joints: update velocity from the last observation.
        have_last = np.isfinite(self._last_t)
        upd = valid & have_last
        if np.any(upd):
            gap = np.maximum(t_s - self._last_t[upd], 1e-3)
            v = (p[upd] - self._last[upd]) / gap[:, None]
            speed = _row_norms(v)
            v = v * np.minimum(1.0, cfg.max_speed_mps / np.maximum(speed, 1e-9))
            self._vel[upd] = 0.5 * self._vel[upd] + 0.5 * v  # light smoothing against jitter
        self._vel[valid & ~have_last] = 0.0
        self._last[valid] = p[valid]
        self._last_t[valid] = t_s
        self._est[valid] = p[valid]
        missing = ~valid
        if np.any(missing):
            known = missing & np.isfinite(self._last_t)
            if np.any(known):
                age = t_s - self._last_t[known]
                # Damped constant velocity: displacement = v * tau * (1 - exp(-age / tau)).
                tau = cfg.velocity_decay_s
                horizon = np.minimum(age, cfg.max_extrapolate_s)
                disp = self._vel[known] * (tau * (1.0 - np.exp(-horizon / tau)))[:, None]
                out[known] = self._last[known] + disp
                self._est[known] = out[known]
                if np.any(age <= cfg.max_extrapolate_s):
                    flags |= SKEL_EXTRAPOLATED
                    self.extrapolated += 1
                if np.any(age > cfg.max_extrapolate_s):
                    flags |= SKEL_STALE
            never = missing & ~np.isfinite(self._last_t)
            if np.any(never):
                # Never seen: borrow the nearest known ancestor's position (or the origin).
                for j in np.flatnonzero(never):
                    k = PARENT_INDEX[j]
                    while k >= 0 and not (valid[k] or np.isfinite(self._last_t[k])):
                        k = PARENT_INDEX[k]
                    out[j] = out[k] if k >= 0 else 0.0
                flags |= SKEL_STALE
        if not np.any(valid):
            flags |= SKEL_LOST
        else:
            flags |= SKEL_TRACKED
        if flags & SKEL_STALE:
            self.stale_frames += 1
        return out, out_conf, flags
