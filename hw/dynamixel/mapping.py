"""DOF values -> servo ticks, with hard limits and a per-step speed and acceleration limit.

Pure numpy: no clock, no device. The servo service calls :meth:`RateLimiter.step` once per
control cycle with the cycle's nominal period, so the guarantees below hold per written goal:

- every position lies in ``[min_ticks, max_ticks]`` of its servo;
- ``|pos[k] - pos[k-1]| <= max_speed_tps * dt``; with a lower ``speed_cap`` (the ease to rest)
  the speed decelerates to the cap at ``max_accel_tps2`` and then stays within it;
- ``|vel[k] - vel[k-1]| <= max_accel_tps2 * dt``, where ``vel[k]`` is the step really taken
  (``(pos[k] - pos[k-1]) / dt``), reversals and arrivals included; the exceptions are an E-stop
  hold and a :meth:`RateLimiter.reset` (a stop is then the point; the servo's own profile
  acceleration smooths it).

Decision: the limiter uses the nominal period ``1 / rate_hz``, never the measured time since the
last cycle. A late cycle then moves less than it could, never more: a stall in the process can
not turn into a jump of the puppet.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from hw.dynamixel.puppet_file import Puppet

FloatArray = NDArray[np.float64]


class ServoMap:
    """Per servo: which DOF it follows and how DOF units become ticks."""

    def __init__(self, puppet: Puppet, dof_names: list[str]) -> None:
        missing = [s.dof for s in puppet.servos if s.dof not in dof_names]
        if missing:
            raise ValueError(f"{puppet.path}: DOF(s) {missing} are not among the pose's DOFs")
        self.ids = [s.id for s in puppet.servos]
        self.dof_index = np.array([dof_names.index(s.dof) for s in puppet.servos], dtype=np.int64)
        self.gain = np.array([s.direction * s.scale for s in puppet.servos], dtype=np.float64)
        self.offset = np.array([s.offset_ticks for s in puppet.servos], dtype=np.float64)
        self.lo = np.array([s.min_ticks for s in puppet.servos], dtype=np.float64)
        self.hi = np.array([s.max_ticks for s in puppet.servos], dtype=np.float64)
        self.rest = np.array([s.rest_ticks for s in puppet.servos], dtype=np.float64)
        self.vmax = np.array([s.max_speed_tps for s in puppet.servos], dtype=np.float64)
        self.amax = np.array([s.max_accel_tps2 for s in puppet.servos], dtype=np.float64)

    def __len__(self) -> int:
        return len(self.ids)

    def targets(self, values: FloatArray) -> FloatArray:
        """Clamped target ticks for a pose ``values`` (all DOFs of the pose, finite)."""
        t = self.offset + self.gain * values[self.dof_index]
        return np.clip(t, self.lo, self.hi)

    def clamp(self, ticks: FloatArray) -> FloatArray:
        return np.clip(ticks, self.lo, self.hi)


def braking_speed(dist: FloatArray, dec: FloatArray) -> FloatArray:
    """The largest step (ticks) from which steps shrinking by ``dec`` a cycle stop exactly within
    ``dist`` ticks: the discrete v^2 = 2 a d law.

    Steps ``s, s - dec, s - 2 dec, ...`` (the positive ones) cover ``D(s) = (n+1) s - dec n (n+1) / 2``
    for ``s`` in ``(n dec, (n+1) dec]``; this inverts it. The continuous law with a half-step
    correction overestimates ``s`` between multiples of ``dec`` by up to ``dec / 8`` of stopping
    distance, so an arrival overshot and came back (an acceleration spike at the reversal).
    """
    d = np.maximum(np.asarray(dist, dtype=np.float64), 0.0)
    n = np.floor((np.sqrt(1.0 + 8.0 * d / dec) - 1.0) / 2.0)
    return (d + dec * n * (n + 1.0) / 2.0) / (n + 1.0)


class RateLimiter:
    """Second-order rate limiter: moves ``pos`` toward a target under speed and accel limits.

    The velocity follows a braking curve (:func:`braking_speed`, the discrete ``v = sqrt(2 a |e|)``)
    toward the target, so a servo arrives exactly, without overshoot, and the step changes by at
    most ``a dt^2`` per cycle, at arrivals and reversals too.
    """

    def __init__(self, smap: ServoMap, dt: float) -> None:
        if dt <= 0:
            raise ValueError("dt must be positive")
        self.m = smap
        self.dt = dt
        self.pos = smap.rest.copy()
        self.vel = np.zeros(len(smap))

    def reset(self, pos: FloatArray, which: NDArray[np.bool_] | None = None) -> None:
        """Start from ``pos`` (e.g. present positions), at rest; clamped into the limits."""
        p = self.m.clamp(np.asarray(pos, dtype=np.float64))
        if which is None:
            self.pos = p
            self.vel[:] = 0.0
        else:
            self.pos[which] = p[which]
            self.vel[which] = 0.0

    def stop(self) -> None:
        """Freeze where we are (E-stop hold)."""
        self.vel[:] = 0.0

    def step(self, target: FloatArray, speed_cap: FloatArray | None = None) -> FloatArray:
        """One control step toward ``target`` (clamped into limits); returns the new positions."""
        dt = self.dt
        vmax = self.m.vmax if speed_cap is None else np.minimum(self.m.vmax, speed_cap)
        a = self.m.amax
        tgt = self.m.clamp(target)
        err = tgt - self.pos
        v_brake = braking_speed(np.abs(err), a * dt * dt) / dt
        v_des = np.sign(err) * np.minimum(vmax, v_brake)
        v = np.clip(v_des, self.vel - a * dt, self.vel + a * dt)
        # The hard speed limit, not the cap: a lowered cap (ease to rest) is reached by
        # decelerating at ``a``, not by a velocity jump.
        v = np.clip(v, -self.m.vmax, self.m.vmax)
        new = self.pos + v * dt
        # Arrive exactly (no limit cycle around the target) when the jump onto the target is a
        # step the limits allow: its velocity within ``a dt`` of the current one (acceleration)
        # and at most ``a dt`` (so the next step can stop). The velocity kept is the one of that
        # jump, not zero: the servo really moved by it, and the next step (to a reversed goal,
        # say) must change it by at most ``a dt`` too. Zeroing it here let a reversal right after
        # an arrival change the step by up to 2 a dt^2 (issue 17, item 9).
        v_arrive = err / dt
        eps = 1e-9
        close = (np.abs(v_arrive - self.vel) <= a * dt + eps) & (np.abs(v_arrive) <= np.minimum(a * dt, vmax) + eps)
        new = np.where(close, tgt, new)
        v = np.where(close, v_arrive, v)
        clamped = self.m.clamp(new)
        # A hard limit stops a servo: the velocity kept is the motion that really happened.
        v = np.where(clamped != new, (clamped - self.pos) / dt, v)
        self.vel = v
        self.pos = clamped
        return self.pos.copy()

    def goals(self) -> list[int]:
        """The current positions as integer goal ticks (always within limits)."""
        g = np.clip(np.rint(self.pos), self.m.lo, self.m.hi)
        return [int(x) for x in g]
