"""Skeleton conditioning: missing and low-confidence joints (paper section 5.1).

The paper extrapolates a missing marker "from its previous trajectory". Here each joint keeps
its last few valid positions; while it is missing (NaN, or confidence below ``min_conf``) its
position is extrapolated with its last velocity, decaying to zero (a damped constant-velocity
model, so a short dropout continues the motion and a long one settles instead of flying off).
After ``max_extrapolate_s`` the joint holds its last estimate and the frame is flagged stale;
when every joint is missing the performer is lost. Nothing here ever returns NaN.

Pure: the caller passes frame times; no clock. Frame times that go back, or jump ahead by more
than ``MAX_TIME_GAP_S`` (one frame with an absurd capture time, issue 17 item 1), forget the
history (:meth:`JointConditioner.reset`) instead of extrapolating over a negative or enormous
age: the next frames are conditioned as for a new performer. A coordinate beyond
``MAX_COORD_M`` is no body either (a valid frame with a pose at the limits of float64 overflowed
the features downstream, issue 17): such a joint counts as missing, as a NaN one does.
"""

from __future__ import annotations

import math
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


#: A jump ahead in frame time longer than this forgets the history (as does any step back).
MAX_TIME_GAP_S = 10.0
#: A joint coordinate farther than this (metres, on any axis) is not a body: no depth sensor or
#: mocap volume reaches it (a Kinect about 8 m, a large optical stage about 20 m), and squared in
#: a feature it would overflow. Such a joint is treated as missing, like a non-finite one.
MAX_COORD_M = 100.0

# The reductions without ndarray.min/sum's Python wrappers (a few hundred ns a call at 15 joints).
_MIN = np.minimum.reduce
_MAX = np.maximum.reduce
_SUM = np.add.reduce


def in_range(p: FloatArray) -> bool:
    """Whether every coordinate of ``p`` is finite and within +-``MAX_COORD_M`` (NaN fails
    both comparisons, since maximum/minimum propagate it; so does an infinity)."""
    return float(_MAX(p, axis=None)) <= MAX_COORD_M and float(_MIN(p, axis=None)) >= -MAX_COORD_M


def joints_in_range(p: FloatArray) -> NDArray[np.bool_]:
    """Per joint of (15, 3) ``p``: all three coordinates finite and within +-``MAX_COORD_M``."""
    with np.errstate(invalid="ignore"):
        return np.all(np.abs(p) <= MAX_COORD_M, axis=1)


#: All-tracked frames whose velocity update is deferred and then applied at once (JointConditioner._settle).
_PENDING = 32
_POW2 = 2.0 ** np.arange(_PENDING)  # exact powers of two


def _row_norms(v: FloatArray) -> FloatArray:
    """Euclidean norm of each row of (n, 3) ``v``, as an (n, 1) column (both paths use it, so
    they agree to the bit)."""
    return np.sqrt(np.einsum("ij,ij->i", v, v))[:, None]


class JointConditioner:
    """Fills missing joints frame by frame; see the module docstring."""

    def __init__(self, config: ConditionerConfig | None = None) -> None:
        self.config = config or ConditionerConfig()
        self._prev_t: float | None = None  # the previous frame's time
        self._t_start: float | None = None  # the first frame's time since the reset
        self.time_resets = 0  # frame-time discontinuities that forgot the history
        self.reset()

    def _clock(self, t_s: float) -> None:
        """Forget the history when the frame time goes back or jumps far ahead."""
        prev = self._prev_t
        self._prev_t = t_s
        if prev is not None and (t_s < prev or t_s - prev > MAX_TIME_GAP_S):
            self.reset()
            self._prev_t = t_s
            self.time_resets += 1
        if self._t_start is None:
            self._t_start = t_s

    def reset(self) -> None:
        """Forget all history (new performer)."""
        self._prev_t = None
        self._t_start = None
        self._last = np.full((NUM_JOINTS, 3), np.nan)
        self._vel = np.zeros((NUM_JOINTS, 3))
        self._last_t = np.full(NUM_JOINTS, np.nan)  # time of the last valid observation
        # When every joint was last observed at the same time (the common case: all tracked),
        # that time, and ``_last_t`` is not kept up to date (see :meth:`_times`); else None.
        self._t_all: float | None = None
        self._seen_all = False  # every joint observed at least once since the reset
        # All-tracked frames whose velocity update is deferred (see _settle): row 0 is the
        # settled last position, rows 1.._n_pend the deferred frames, with their times.
        self._pend = np.zeros((_PENDING + 1, NUM_JOINTS, 3))
        self._pend_t = np.zeros(_PENDING + 1)
        self._n_pend = 0
        self.extrapolated = 0
        self.stale_frames = 0

    def _times(self) -> FloatArray:
        """``_last_t`` brought up to date (the all-tracked path only records one time)."""
        if self._t_all is not None:
            self._last_t.fill(self._t_all)
        return self._last_t

    def ages(self, t_s: float) -> FloatArray:
        """Per joint, seconds since its last observation as of the frame just conditioned at
        ``t_s`` (0: observed in it; a joint never observed since the reset: the time since the
        history began). What capture puts on the wire as ``Skeleton.age_s``."""
        if self._t_all is not None and self._t_all == t_s:  # every joint observed now
            return np.zeros(NUM_JOINTS)
        last = self._times()
        start = self._t_start if self._t_start is not None else t_s
        return np.maximum(0.0, t_s - np.where(np.isfinite(last), last, start))

    def _step_all_valid(self, t_s: float, p: FloatArray) -> None:
        """The common case (every joint tracked now and at the previous observation, all at the
        same time ``_t_all``): the output is the frame itself; its velocity update is deferred
        (:meth:`_settle`)."""
        n = self._n_pend
        if n == _PENDING:
            self._settle()
            n = 0
        if n == 0:  # the settled state starts the run of deferred frames
            self._pend[0] = self._last
            self._pend_t[0] = self._t_all
        n += 1
        self._pend[n] = p  # a copy: the caller may change p
        self._pend_t[n] = t_s
        self._n_pend = n
        self._t_all = t_s

    def _settle(self) -> None:
        """Apply the deferred velocity updates of the all-tracked frames, bit for bit as the
        general path would have frame by frame.

        Per frame and joint that update is ``vel_k = 0.5 vel_(k-1) + 0.5 v_k``. Halving is exact,
        so it rounds as ``fl(vel_(k-1) + v_k) / 2``, and with ``W_k = 2^k vel_k`` (exact scaling)
        it becomes ``W_k = fl(W_(k-1) + 2^(k-1) v_k)``: a plain running sum, which numpy's
        reduction over the outer axis performs row after row in that order. (Exact while no
        value is subnormal, i.e. below 1e-308 m/s: below that the per-frame halving would round
        too; such a velocity moves nothing.) The velocities v_k themselves (gap, clamp) are the
        general path's formulas applied to all deferred frames at once.
        """
        n = self._n_pend
        if n == 0:
            return
        cfg = self.config
        pend = self._pend[: n + 1]
        gap = np.maximum(np.diff(self._pend_t[: n + 1]), 1e-3)
        v = pend[1:] - pend[:-1]
        v /= gap[:, None, None]
        sq = np.einsum("kij,kij->ki", v, v)  # _row_norms of each frame, before the square root
        cap = cfg.max_speed_mps
        # min(1, cap / max(|v|, 1e-9)) is exactly 1.0 for every joint at or below the cap
        # (sqrt(fl(cap * cap)) == cap, sqrt is monotone), so the clamp only runs above it.
        if float(sq.max()) > cap * cap:
            v *= np.minimum(1.0, cap / np.maximum(np.sqrt(sq)[..., None], 1e-9))
        v *= _POW2[:n, None, None]
        w = np.add.reduce(np.concatenate([self._vel[None], v]), axis=0)
        self._vel = w * (0.5**n)
        self._last[...] = pend[n]
        self._n_pend = 0

    def step_positions(self, t_s: float, positions: FloatArray | list[float], conf: FloatArray | list[float]) -> tuple[FloatArray, int]:
        """:meth:`step` without the conditioned confidences: (positions (15, 3), flags).

        What the mapping and classify cores use: with ``conf`` a list (a frame's field), the
        all-tracked test runs on it directly and no confidence array is made.
        """
        self._clock(t_s)
        if self._t_all is not None and type(conf) is list and len(conf) == NUM_JOINTS:
            # A finite sum means every confidence is finite; then min() is the true minimum.
            total = sum(conf)
            if math.isfinite(total) and min(conf) >= self.config.min_conf:
                p = np.array(positions, dtype=np.float64).reshape(NUM_JOINTS, 3)  # returned
                if in_range(p):
                    self._step_all_valid(t_s, p)
                    return p, SKEL_TRACKED
        p, _, flags = self.step(t_s, positions, conf)
        return p, flags

    def step(self, t_s: float, positions: FloatArray | list[float], conf: FloatArray | list[float]) -> tuple[FloatArray, FloatArray, int]:
        """Condition one frame: returns (positions (15,3) without NaN, conf (15,), flags)."""
        self._clock(t_s)
        cfg = self.config
        p = np.array(positions, dtype=np.float64).reshape(NUM_JOINTS, 3)  # a copy: returned
        c = np.array(conf, dtype=np.float64).reshape(NUM_JOINTS)
        # All tracked: the minimum is NaN (and the test False) if any confidence is NaN, and a
        # finite sum means every confidence is finite (Inf or NaN anywhere makes it Inf or NaN).
        if (
            self._t_all is not None
            and _MIN(c) >= cfg.min_conf
            and math.isfinite(float(_SUM(c)))
            and in_range(p)
        ):
            self._step_all_valid(t_s, p)
            return p, c, SKEL_TRACKED
        self._settle()
        self._times()
        if not np.isfinite(c).all():
            c = np.nan_to_num(c, nan=0.0)
        valid = (c >= cfg.min_conf) & joints_in_range(p)
        if self._seen_all:
            return self._step_seen(t_s, p, c, valid)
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
        # Every joint observed now: the next frame may take the all-tracked path.
        self._t_all = t_s if valid.all() else None
        self._seen_all = bool(np.isfinite(self._last_t).all())
        return out, out_conf, flags

    def _step_seen(self, t_s: float, p: FloatArray, c: FloatArray, valid: NDArray[np.bool_]) -> tuple[FloatArray, FloatArray, int]:
        """:meth:`step`'s general path once every joint has been observed (a dropout, or the
        frame after one): the same arithmetic on every joint at once, kept where it applies
        (a missing joint's velocity and last position stay as they were), instead of per-mask
        gathers and scatters."""
        cfg = self.config
        last_t, last, vel = self._last_t, self._last, self._vel
        valid3 = valid[:, None]
        # Valid joints: velocity from the last observation (missing ones get 0 here, discarded).
        gap = np.maximum(t_s - last_t, 1e-3)
        v = np.where(valid3, p, last)
        v -= last
        v /= gap[:, None]
        speed = _row_norms(v)
        v *= np.minimum(1.0, cfg.max_speed_mps / np.maximum(speed, 1e-9))
        np.copyto(vel, 0.5 * vel + 0.5 * v, where=valid3)  # light smoothing against jitter
        np.copyto(last, p, where=valid3)
        np.copyto(last_t, t_s, where=valid)
        # Missing joints: damped constant velocity from their last observation,
        # displacement = v * tau * (1 - exp(-age / tau)).
        age = t_s - last_t
        tau = cfg.velocity_decay_s
        horizon = np.minimum(age, cfg.max_extrapolate_s)
        disp = vel * (tau * (1.0 - np.exp(-horizon / tau)))[:, None]
        out = np.where(valid3, p, last + disp)
        out_conf = np.where(valid, c, 0.0)
        ages = age[~valid].tolist()
        flags = 0
        if any(a <= cfg.max_extrapolate_s for a in ages):
            flags |= SKEL_EXTRAPOLATED
            self.extrapolated += 1
        if any(a > cfg.max_extrapolate_s for a in ages):
            flags |= SKEL_STALE
            self.stale_frames += 1
        flags |= SKEL_TRACKED if len(ages) < NUM_JOINTS else SKEL_LOST
        self._t_all = t_s if not ages else None
        return out, out_conf, flags


class PositionGuard:
    """Downstream of capture (mapping, classify): a frame's positions as given, guarded.

    Capture conditions every frame once and says so on the wire (``Skeleton.age_s``); the
    consumers then take the positions as they are, with no conditioner of their own (issue 15
    item 1). Two cases still need care, and neither may let a NaN reach the math:

    - a frame *without* ``age_s`` (a recording made before it existed, replayed straight onto
      the bus): a joint with confidence below ``min_conf`` is missing, as it always was, and
      holds its last usable position (``legacy_held`` counts them); a joint never seen yet keeps
      the frame's own (finite) value;
    - a non-finite coordinate (a frame changed after validation, a hostile in-process caller):
      the joint holds its last usable position (reason ``"nan-joint-held"``); with none yet, the
      frame is refused (``"nan-joint"``);
    - a finite coordinate beyond ``MAX_COORD_M`` (a valid frame from a hostile publisher, or a
      source sending millimetres): the same, with reasons ``"far-joint-held"`` and
      ``"far-joint"``.

    :meth:`step` returns the (15, 3) positions, or None for a refused frame, and the reason (or
    ``""``), which the service counts with ``Node.refuse``. Pure; no clock.
    """

    def __init__(self, min_conf: float = ConditionerConfig.min_conf) -> None:
        self.min_conf = min_conf
        self.legacy_held = 0  # joints held because a frame without age_s marked them missing
        self.nan_held = 0  # non-finite joints held at their last usable position
        self.far_held = 0  # joints beyond MAX_COORD_M held at their last usable position
        self.refused = 0  # frames refused: a non-finite or far joint with nothing to hold
        self.reset()

    def reset(self) -> None:
        """Forget the last usable positions (new performer)."""
        self._last = np.full((NUM_JOINTS, 3), np.nan)

    def step(self, pos: list[float], conf: list[float], age_s: list[float]) -> tuple[FloatArray | None, str]:
        """The positions to use for one frame's ``pos``/``conf``/``age_s`` (class docstring)."""
        p = np.array(pos, dtype=np.float64).reshape(NUM_JOINTS, 3)  # a copy: returned
        if in_range(p) and (age_s or min(conf) >= self.min_conf):  # the common case: use as given
            self._last = p
            return p, ""
        ok = joints_in_range(p)
        # Which kind of bad a joint is, for the reason: NaN/Inf before far (the worse news).
        nan = ~np.isfinite(p).all(axis=1)
        kind = "nan-joint" if nan.any() else "far-joint"
        reason = "" if ok.all() else f"{kind}-held"
        use = ok.copy()
        if not age_s:
            use &= np.asarray(conf, dtype=np.float64) >= self.min_conf
        have = np.isfinite(self._last).all(axis=1)
        hold = ~use & have
        if np.any(~ok & ~have):
            self.refused += 1
            return None, kind
        if np.any(hold):
            p[hold] = self._last[hold]
            n_nan = int(np.count_nonzero(nan))
            self.nan_held += n_nan
            self.far_held += int(np.count_nonzero(~ok)) - n_nan
            self.legacy_held += int(np.count_nonzero(hold & ok))
        self._last = p.copy()
        return p, reason
