"""The servo service's pure step: poses in, goal ticks out, with the safety state machine.

No bus, no clock: the node passes ``now_ns`` in and does the I/O. Tests drive it with a fake
clock. One :meth:`ServoCore.tick` per control cycle returns the goals to write.

States (``ServoCore.state``, also published in ``servo.state``):

- ``waiting``: no pose yet since start: hold where the servos were found.
- ``running``: fresh poses: follow them (interpolated, rate limited).
- ``hold``: no fresh pose for T1 (``hold_after_s``), or the newest pose carries ``POSE_HOLD``:
  keep the last pose's goal.
- ``resting``: no fresh pose for T2 (``rest_after_s``): ease to the rest ticks at
  ``rest_speed_tps``.
- ``estop``: an E-stop is engaged: torque off (the node switches it off; goals are not written) or
  hold (goals frozen where they were), per ``[safety] estop``.
- ``closing``: shutting down: ease to rest at ``rest_speed_tps``, then the node switches torque off.

Decisions:

- A pose is *fresh* when it was accepted and does not carry ``POSE_HOLD``. A ``POSE_HOLD`` pose
  holds at once but does not reset the T2 timer: a performer lost for longer than T2 lets the
  puppet rest, however long the blend keeps sending held poses.
- A pose is refused (and counted) when its ``dof_set`` or length differs from the rig's, when a
  value is not finite, when a value lies more than one DOF range beyond the DOF's limits (garbage,
  not a pose; values a little out of range are just clamped by the tick limits), or when it is
  older than the newest accepted one: ``seq`` not above the last one *and* ``t_ns`` not later.
  A smaller ``seq`` with a later ``t_ns`` is a restarted publisher and is accepted.
- One pose with an absurd time must not freeze the puppet (issue 17 item 1: one ``t_ns = 2**63``
  made every later pose stale). A publisher's clock cannot run ahead of this process's: the lag
  ``now - t_ns`` of a pose is never much below the smallest lag of the poses accepted so far, so
  one more than ``TIME_SLACK_NS`` below it is refused (``implausible``; a minimum, so a pose
  delivered late after a stall does not make the next ones look early). And a run of refusals (stale or
  implausible, at least ``RESYNC_MIN`` poses over ``RESYNC_NS``, none accepted in between)
  resynchronises: the current pose is accepted as from a new publisher (``resyncs``). Neither
  compares times of two machines' clocks, so a blend on another machine works the same.
- Interpolation: goals move linearly from the previous pose's ticks to the newest pose's ticks
  over the interval between the two poses, starting when the newest arrives. This adds one pose
  interval of latency (33 ms at 30 Hz) and turns 30 Hz steps into smooth 100 Hz motion; with
  ``interpolate = false`` the goal jumps to each pose (still rate limited) and the latency is
  one control cycle. The interval comes from ``src_t_ns`` (capture times) when both poses carry
  it, else from arrival times, clamped to 5..200 ms.
- E-stop hold freezes the goals where they are at once (velocity zeroed): stopping is the point,
  the servos' profile acceleration smooths the physical stop.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from hw.dynamixel.mapping import RateLimiter, ServoMap
from hw.dynamixel.puppet_file import Puppet
from protocol import frames as f

FloatArray = NDArray[np.float64]

_MIN_INTERVAL_NS = 5_000_000
_MAX_INTERVAL_NS = 200_000_000
#: How far below the smallest lag seen (local time - t_ns) a pose's lag may be.
TIME_SLACK_NS = 500_000_000
#: A run of refused poses this long (and at least RESYNC_MIN of them) resynchronises: well
#: inside the hold time T1, so one absurd pose does not even make the puppet hold.
RESYNC_NS = 100_000_000
RESYNC_MIN = 3


@dataclass
class PoseCounters:
    """Accepted and refused poses since start, by reason."""

    accepted: int = 0
    held: int = 0  # accepted with POSE_HOLD
    wrong_rig: int = 0
    non_finite: int = 0
    out_of_range: int = 0
    stale: int = 0  # older than the newest accepted pose
    implausible: int = 0  # t_ns ahead of the local clock's progress since the newest accepted
    restarts: int = 0  # publisher restarts detected (seq went back, time went on)
    resyncs: int = 0  # runs of refused poses that resynchronised (see the module docstring)

    @property
    def refused(self) -> int:
        return self.wrong_rig + self.non_finite + self.out_of_range + self.stale + self.implausible


@dataclass
class TickResult:
    """What one control cycle decided."""

    goals: list[int]  # one per servo, in puppet order, always within limits
    torque: bool  # False: torque must be off (E-stop torque_off); goals are not to be written
    state: str
    src_t_ns: int = 0  # capture time of the newest pose these goals follow
    pose_recv_ns: int = 0  # when that pose arrived (latency: pose received -> goal written)
    write: bool = True


@dataclass
class ServoCore:
    """Pose handling, interpolation, limits, watchdog and E-stop for one puppet."""

    puppet: Puppet
    dof_names: list[str]
    dof_set: str
    dof_lower: FloatArray
    dof_upper: FloatArray
    interpolate: bool = True
    counters: PoseCounters = field(default_factory=PoseCounters)

    def __post_init__(self) -> None:
        self.map = ServoMap(self.puppet, self.dof_names)
        self.dt = 1.0 / self.puppet.loop.rate_hz
        self.limiter = RateLimiter(self.map, self.dt)
        s = self.puppet.safety
        self.t1_ns = int(s.hold_after_s * 1e9)
        self.t2_ns = int(s.rest_after_s * 1e9)
        self.rest_cap = np.full(len(self.map), s.rest_speed_tps)
        span = self.dof_upper - self.dof_lower
        self._sane_lo = self.dof_lower - span
        self._sane_hi = self.dof_upper + span
        self.state = "waiting"
        self.started_ns: int | None = None
        self.last_fresh_ns: int | None = None
        self.last_seq = -1
        self.last_t_ns = -1
        self.min_lag_ns: int | None = None  # smallest now - t_ns of an accepted pose
        self._refusing_since: int | None = None
        self._refused_run = 0
        self.last_refusal = ""  # reason of the newest refusal (the node counts it)
        self.held = False
        self.prev_target = self.map.rest.copy()
        self.cur_target = self.map.rest.copy()
        self.cur_recv_ns = 0
        self.cur_src_ns = 0
        self.interval_ns = _MAX_INTERVAL_NS
        self.estop_engaged = False
        self.closing = False
        self.transitions: list[tuple[int, str]] = []  # (now_ns, new state), for logs and tests

    # -- inputs -----------------------------------------------------------------------------------

    def start(self, now_ns: int, present: FloatArray | None = None) -> None:
        """Begin at ``present`` ticks (the servos' positions; clamped) or at rest."""
        self.started_ns = now_ns
        p = self.map.rest if present is None else np.asarray(present, dtype=np.float64)
        self.limiter.reset(p)
        self.prev_target = self.limiter.pos.copy()
        self.cur_target = self.limiter.pos.copy()

    def resync(self, index: int, ticks: float) -> None:
        """A servo came back (reboot, E-stop release): continue from where it really is."""
        pos = self.limiter.pos.copy()
        pos[index] = ticks
        which = np.zeros(len(self.map), dtype=bool)
        which[index] = True
        self.limiter.reset(pos, which)

    def on_pose(self, pose: f.CreaturePose, now_ns: int) -> bool:
        """Take a pose; False (and counted) if refused."""
        c = self.counters
        if pose.dof_set != self.dof_set or len(pose.values) != len(self.dof_names):
            c.wrong_rig += 1
            self.last_refusal = "wrong_rig"
            return False
        values = np.asarray(pose.values, dtype=np.float64)
        if not np.all(np.isfinite(values)):
            c.non_finite += 1
            self.last_refusal = "non_finite"
            return False
        if np.any(values < self._sane_lo) or np.any(values > self._sane_hi):
            c.out_of_range += 1
            self.last_refusal = "out_of_range"
            return False
        reason = self._order(pose, now_ns)
        if reason:
            if self._refusing_since is None:
                self._refusing_since = now_ns
            self._refused_run += 1
            if self._refused_run < RESYNC_MIN or now_ns - self._refusing_since < RESYNC_NS:
                setattr(c, reason, getattr(c, reason) + 1)
                self.last_refusal = reason
                return False
            c.resyncs += 1  # a lasting run of refusals: follow the stream as it is now
            self.min_lag_ns = None  # perhaps another clock now: learnt again from this pose
        self._refusing_since = None
        self._refused_run = 0
        self.last_seq = pose.seq
        self.last_t_ns = pose.t_ns if pose.t_ns else self.last_t_ns
        if pose.t_ns:
            lag = now_ns - pose.t_ns
            self.min_lag_ns = lag if self.min_lag_ns is None else min(self.min_lag_ns, lag)
        c.accepted += 1
        if pose.flags & f.POSE_HOLD:
            c.held += 1
            self.held = True
            return True
        self.held = False
        target = self.map.targets(values)
        if self.last_fresh_ns is None:
            interval = _MAX_INTERVAL_NS
            self.prev_target = self.limiter.pos.copy()  # first pose: move from where we are
        else:
            if pose.src_t_ns and self.cur_src_ns and pose.src_t_ns > self.cur_src_ns:
                interval = pose.src_t_ns - self.cur_src_ns
            else:
                interval = now_ns - self.cur_recv_ns
            # Start the new segment from where the old one has got to, so goals stay continuous
            # when a pose arrives early or late.
            self.prev_target = self._interp(now_ns)
        self.interval_ns = int(min(max(interval, _MIN_INTERVAL_NS), _MAX_INTERVAL_NS))
        self.cur_target = target
        self.cur_recv_ns = now_ns
        self.cur_src_ns = pose.src_t_ns
        self.last_fresh_ns = now_ns
        return True

    def _order(self, pose: f.CreaturePose, now_ns: int) -> str:
        """"stale" or "implausible" if ``pose`` is out of order or impossible in time, else ""."""
        if pose.t_ns and self.min_lag_ns is not None and now_ns - pose.t_ns < self.min_lag_ns - TIME_SLACK_NS:
            return "implausible"
        if pose.seq <= self.last_seq:
            if pose.t_ns and self.last_t_ns >= 0 and pose.t_ns > self.last_t_ns:
                self.counters.restarts += 1
                return ""
            return "stale"
        if pose.t_ns and 0 <= pose.t_ns < self.last_t_ns:
            # seq moved on but the publisher's clock went back: an out-of-order mix of two
            # publishers, or garbage. Newest time wins.
            return "stale"
        return ""

    def engage_estop(self, engage: bool, now_ns: int) -> None:
        """E-stop on/off. After a torque-off E-stop the node resyncs the servos' positions
        (:meth:`resync`) before releasing."""
        if engage and not self.estop_engaged:
            # hold: frozen where they are; torque_off: the servos stop (goals are not written),
            # so a release never resumes the speed from before the E-stop.
            self.limiter.stop()
        was = self.estop_engaged
        self.estop_engaged = engage
        if engage and not was:
            self.state = "estop"  # reported at once, before the next cycle
            self.transitions.append((now_ns, "estop"))
        if was and not engage:
            # Start over like a fresh start where the servos are: wait (hold) for a fresh pose,
            # rest after T2. A pose from before the E-stop is never followed after it.
            self.last_fresh_ns = None
            self.started_ns = now_ns
            self.held = False
            self.cur_target = self.limiter.pos.copy()
            self.prev_target = self.limiter.pos.copy()

    def begin_close(self) -> None:
        self.closing = True

    # -- the cycle --------------------------------------------------------------------------------

    def _interp(self, now_ns: int) -> FloatArray:
        if not self.interpolate:
            return self.cur_target.copy()
        a = (now_ns - self.cur_recv_ns) / self.interval_ns
        a = min(max(a, 0.0), 1.0)
        return self.prev_target + (self.cur_target - self.prev_target) * a

    def _decide(self, now_ns: int) -> str:
        if self.estop_engaged:
            return "estop"
        if self.closing:
            return "closing"
        ref = self.last_fresh_ns if self.last_fresh_ns is not None else self.started_ns
        if ref is None:
            ref = now_ns
        age = now_ns - ref
        if age > self.t2_ns:
            return "resting"
        if self.last_fresh_ns is None:
            return "waiting"
        if age > self.t1_ns or self.held:
            return "hold"
        return "running"

    def tick(self, now_ns: int) -> TickResult:
        """One control cycle."""
        if self.started_ns is None:
            self.start(now_ns)
        state = self._decide(now_ns)
        if state != self.state:
            self.transitions.append((now_ns, state))
            self.state = state
        torque = True
        write = True
        if state == "estop":
            if self.puppet.safety.estop == "torque_off":
                torque = False
                write = False
            # hold: goals stay where the limiter stopped them
        elif state in ("closing", "resting"):
            self.limiter.step(self.map.rest, self.rest_cap)
        elif state == "waiting":
            self.limiter.step(self.cur_target)
        elif state == "hold":
            # Keep the goal: finish toward the last fresh pose's ticks (within the rate limits),
            # then stay there.
            self.limiter.step(self.cur_target)
        else:
            self.limiter.step(self._interp(now_ns))
        return TickResult(
            goals=self.limiter.goals(), torque=torque, state=state, src_t_ns=self.cur_src_ns,
            pose_recv_ns=self.cur_recv_ns, write=write,
        )

    def at_rest(self) -> bool:
        """Every servo is at its rest ticks and stopped (the shutdown can switch torque off)."""
        return bool(np.all(np.abs(self.limiter.pos - self.map.rest) < 0.5) and np.all(self.limiter.vel == 0.0))


__all__ = ["PoseCounters", "ServoCore", "TickResult"]
