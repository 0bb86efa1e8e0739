"""The servo service: creature poses -> a Dynamixel puppet, with show-grade safety.

Wiring around :class:`services.servo.core.ServoCore` (the pure step) and a
:class:`hw.dynamixel.bus.ServoBus`:

- ``start``: open the port exclusively, ping every servo of the puppet file (model checked),
  configure it (torque off for the EEPROM: return delay 0, position mode, limits, velocity
  limit; profile velocity/acceleration), start from its present position, torque on, arm its
  bus watchdog (it stops by itself if this process dies or hangs).
- ``on_frame``: ``creature.pose`` into the core; ``sys.estop`` acts at once (torque off or hold).
- ``on_tick`` at ``[loop] rate_hz``: the core's goals in one sync write, ``servo.command`` with
  what was written; every ``telemetry_every``-th cycle a (fast) sync read, ``servo.state``.
  Hardware errors are logged (``sys.log``) with servo ID, DOF and cause, and the recovery policy
  applied: ``reboot`` (after ``reboot_delay_s``, at most ``max_reboots`` times, then off) or
  ``stay_off``. A servo that stops answering is excluded after 5 missed reads and pinged every
  2 s; when it answers again it is configured and re-enabled.
- ``close`` (SIGTERM, SIGINT, error): ease to rest at ``rest_speed_tps`` (at most
  ``close_timeout_s``), then torque off, whatever happens in between. A hurried stop (a second
  Ctrl-C: :attr:`Node.hurry`) cuts the ease short and goes straight to the safe state: torque
  off, or, with ``[safety] estop = "hold"``, hold where they are.

For demos and tests without hardware, ``fakebus = 12`` starts the fake servo bus emulator as a
child process and drives its pty.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Annotated, Any

import msgspec
import numpy as np

from hw.dynamixel.bus import (
    ADDR_GOAL_POSITION,
    ADDR_HW_ERROR,
    ADDR_PRESENT_POSITION,
    BusError,
    ServoBus,
    describe_hw_error,
)
from hw.dynamixel.puppet_file import Puppet, ServoSpec, load_puppet
from protocol import frames as f
from protocol.topics import with_namespace
from services.runtime.config import ConfigError
from services.runtime.node import Declaration, Node, Output
from services.servo.core import RESYNC_NS, ServoCore

log = logging.getLogger("services.servo")

#: Missed telemetry reads in a row before a servo counts as gone.
ABSENT_AFTER_MISSES = 5
#: How often a missing servo is pinged (each ping of a silent servo costs a packet timeout).
ABSENT_PING_S = 2.0
#: A rebooted servo that does not answer within this long counts as absent.
REBOOT_TIMEOUT_S = 3.0
#: The "no goal written ... re-arming the bus watchdog" warning: the first one in full, then one
#: summary per this many seconds (a loaded machine re-arms dozens of times a minute).
REARM_SUMMARY_S = 30.0


class _RearmLog:
    """Rate-limited warnings about re-arming the bus watchdog after the loop stalled."""

    ADVICE = ("the servo loop is starved of CPU or the bus is slow: give the stack a core (stop other "
              "load, or run it with a higher priority), raise [safety] bus_watchdog_ms in the puppet "
              "file (e.g. 250), or lower [loop] rate_hz")

    def __init__(self, period_s: float = REARM_SUMMARY_S) -> None:
        self.period_ns = int(period_s * 1e9)
        self.total = 0
        self.pending = 0  # re-arms since the last line
        self.longest_ms = 0.0
        self.window_start_ns = 0

    def note(self, now_ns: int, gap_ms: float, watchdog_ms: int) -> str | None:
        """One re-arm after ``gap_ms`` without a goal; returns the line to log, if any."""
        self.total += 1
        if self.total == 1:
            self.window_start_ns = now_ns
            return (f"no goal written for {gap_ms:.0f} ms (bus watchdog {watchdog_ms} ms): re-arming the "
                    f"watchdog; {self.ADVICE}. Repeats are summarised every {self.period_ns / 1e9:g} s")
        self.pending += 1
        self.longest_ms = max(self.longest_ms, gap_ms)
        if now_ns - self.window_start_ns >= self.period_ns:
            return self.summary(now_ns, watchdog_ms)
        return None

    def summary(self, now_ns: int, watchdog_ms: int) -> str | None:
        """The summary of the re-arms not yet logged (None if there are none)."""
        if not self.pending:
            return None
        line = (f"bus watchdog re-armed {self.pending} more times in the last "
                f"{(now_ns - self.window_start_ns) / 1e9:.0f} s ({self.total} in all; longest gap without a "
                f"goal {self.longest_ms:.0f} ms, watchdog {watchdog_ms} ms): {self.ADVICE}")
        self.pending = 0
        self.longest_ms = 0.0
        self.window_start_ns = now_ns
        return line


class ServoServiceConfig(msgspec.Struct, forbid_unknown_fields=True):
    """``[services.<name>.config]`` of a servo service."""

    puppet: str = "hw/dynamixel/puppets/mammoth.toml"
    port: str = ""  # overrides [bus] port
    baud: int = 0  # overrides [bus] baud
    creature: str = ""  # DOF names from a built-in creature (default: the puppet file's)
    profile: str = ""  # ... or from a puppet profile (its dof_set must match the poses)
    namespace: str = ""
    interpolate: bool = True
    rate_hz: float = 0.0  # overrides [loop] rate_hz
    telemetry_every: int = 0  # overrides [loop] telemetry_every
    latency_timer_ms: float = 0.0  # overrides [bus] latency_timer_ms
    #: Demo/test option: start the fake bus emulator with this many servos (IDs 1..N) as a child
    #: process and use its pty instead of ``port``.
    fakebus: int = 0
    fakebus_options: dict[str, Any] = {}
    #: 1..99: run the control loop's thread under SCHED_FIFO at this real-time priority, where
    #: permitted (root, CAP_SYS_NICE, or an ``rtprio`` limit in /etc/security/limits.conf;
    #: otherwise a warning, and the loop runs as before). On a loaded machine the normal
    #: scheduler, even at a high priority (``nice``), let the loop sleep 50-130 ms past a 10 ms
    #: deadline; a real-time thread wakes on time. The loop sleeps between ticks and while it
    #: waits for the servos (it never spins), and the kernel keeps 5 % of every second for the
    #: rest of the machine anyway. The fake bus, started after, runs at the same priority.
    realtime_priority: Annotated[int, msgspec.Meta(ge=0, le=99)] = 0


@dataclass
class _Servo:
    spec: ServoSpec
    index: int
    status: str = "ok"  # ok, absent, fault, rebooting, off, wrong_model
    misses: int = 0
    hw_error: int = 0
    reboots: int = 0
    reboot_at_ns: int | None = None
    reboot_sent_ns: int = 0
    next_ping_ns: int = 0
    position: int = -1
    load: int = 0
    temperature_c: int = -1
    voltage_dv: int = -1

    @property
    def name(self) -> str:
        return f"servo {self.spec.id} ({self.spec.dof})"


@dataclass
class _Latency:
    """Pose received -> goal bytes written, per pose (ms)."""

    samples: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=20000))
    last_pose_ns: int = 0


def _dof_info(cfg: ServoServiceConfig, puppet: Puppet) -> tuple[list[str], str, np.ndarray, np.ndarray]:
    if cfg.profile:
        from puppetry.profile import load_profile

        prof = load_profile(cfg.profile)
        if prof.creature != puppet.creature:
            raise ConfigError(f"profile {cfg.profile} is for {prof.creature!r}, puppet {puppet.path} for {puppet.creature!r}")
        return list(prof.dof_names), prof.dof_set, np.asarray(prof.dof_lower), np.asarray(prof.dof_upper)
    from puppetry.creatures import load_creature
    from puppetry.rig.dofs import dof_set_id

    name = cfg.creature or puppet.creature
    if name != puppet.creature:
        raise ConfigError(f"creature {name!r} differs from the puppet file's {puppet.creature!r} ({puppet.path})")
    c = load_creature(name)
    names = list(c.dof_names)
    return names, dof_set_id(name, names), np.asarray(c.lower()), np.asarray(c.upper())


class ServoNode(Node):
    """Drives one puppet from ``creature.pose``."""

    Config = ServoServiceConfig

    def __init__(self, name: str, config: ServoServiceConfig, launch_text: str = "") -> None:
        super().__init__(name, config, launch_text)
        self.puppet = self._load_puppet(config)
        names, dof_set, lo, hi = _dof_info(config, self.puppet)
        self.core = ServoCore(self.puppet, names, dof_set, lo, hi, interpolate=config.interpolate)
        ns = config.namespace
        self.t_pose = with_namespace(ns, "creature.pose")
        self.t_cmd = with_namespace(ns, "servo.command")
        self.t_state = with_namespace(ns, "servo.state")
        #: The rig's DOF-set id as it appears in any msgpack encoding of a pose for it (a
        #: string's UTF-8 bytes follow its header): a payload without them is not for this rig.
        self._dof_set_bytes = dof_set.encode()
        self.servos = [_Servo(s, i) for i, s in enumerate(self.puppet.servos)]
        self.bus: ServoBus | None = None
        self.port = config.port or self.puppet.bus.port
        self._stack = contextlib.ExitStack()
        self._cycle = 0
        self._cmd_seq = 0
        self._state_seq = 0
        self._last_write_ns = 0
        self._rearm_log = _RearmLog()
        self.latency = _Latency()
        self.fakebus_port: str | None = None

    @staticmethod
    def _load_puppet(config: ServoServiceConfig) -> Puppet:
        import dataclasses

        p = load_puppet(config.puppet)
        loop = p.loop
        if config.rate_hz:
            loop = dataclasses.replace(loop, rate_hz=config.rate_hz)
        if config.telemetry_every:
            loop = dataclasses.replace(loop, telemetry_every=config.telemetry_every)
        bus = p.bus
        if config.latency_timer_ms:
            bus = dataclasses.replace(bus, latency_timer_ms=config.latency_timer_ms)
        if config.baud:
            bus = dataclasses.replace(bus, baud=config.baud)
        return dataclasses.replace(p, loop=loop, bus=bus)

    @classmethod
    def declare(cls, config: Any) -> Declaration:
        ns = config.namespace
        rate = config.rate_hz or load_puppet(config.puppet).loop.rate_hz
        return Declaration(
            inputs={with_namespace(ns, "creature.pose"): "latest", "sys.estop": "all"},
            outputs=[with_namespace(ns, "servo.command"), with_namespace(ns, "servo.state")],
            tick_hz=rate,
            recv_hwm=100,
            # Input is read right before each tick, at most 32 messages and 2 ms of it, so a
            # flood neither delays a goal write nor makes the loop a busy reader the scheduler
            # stops waking on time (issue 17 item 10). Reading was the loop's main cost under a
            # flood (200 a tick: most of its CPU), and a tick needs only the newest pose and
            # any e-stop: ZeroMQ takes messages from each publisher's queue in turn, so 32
            # reach every publisher's newest few while the rogue's excess waits in its own
            # queue (bounded by recv_hwm; what overflows is dropped there, never read). What
            # is read is screened from its bytes (screen()), counted, and only what passes is
            # decoded. A pose or an e-stop waits at most one loop period.
            drain_max=32,
            drain_ms=2.0,
            pace_input=True,
            # Woken every loop period for well under a millisecond of work: ask for short CPU
            # slices, so a busy machine runs the loop when it wakes instead of after the
            # slice of whatever runs (issue 17 item 10).
            cpu_slice_us=300.0,
        )

    # -- bring-up ---------------------------------------------------------------------------------

    def _make_bus(self) -> ServoBus:
        from hw.dynamixel.sdk_bus import DynamixelBus

        b = self.puppet.bus
        # A late telemetry reply costs one loop period, not the sync-read fallback's three packet
        # timeouts (a gap the bus watchdog would not survive); a servo gone still gets it.
        return DynamixelBus(self.port, b.baud, latency_timer_ms=b.latency_timer_ms, retries=b.retries,
                            telemetry_defers_fallback=True)

    def _ok_ids(self) -> list[int]:
        return [s.spec.id for s in self.servos if s.status == "ok"]

    def _bring_up(self, s: _Servo, arm: bool = True) -> bool:
        """Configure one servo, start it where it is, torque on, watchdog armed (``arm``)."""
        assert self.bus is not None
        try:
            self.bus.configure(s.spec)
        except BusError as exc:
            # A failed transaction (noise) or a servo gone: try again with the absent ones. A
            # wrong model is never driven.
            s.status = "wrong_model" if "is model" in str(exc) else "absent"
            s.next_ping_ns = time.monotonic_ns() + int(ABSENT_PING_S * 1e9)
            log.error("%s: configuration failed: %s%s", s.name, exc,
                      "" if s.status == "wrong_model" else f"; retrying in {ABSENT_PING_S:g} s")
            return False
        self.bus.set_bus_watchdog([s.spec.id], 0)  # clears one that expired before
        pos = self.bus.read(s.spec.id, ADDR_PRESENT_POSITION)
        if pos is None:
            log.error("%s: cannot read its present position: %s", s.name, self.bus.stats.last_error)
            s.status = "absent"
            s.next_ping_ns = time.monotonic_ns() + int(ABSENT_PING_S * 1e9)
            return False
        if pos >= 1 << 31:
            pos -= 1 << 32
        goal = int(np.clip(pos, s.spec.min_ticks, s.spec.max_ticks))
        # The goal first, so torque on holds the servo where it is (or nudges it into its limits
        # under the profile velocity just written).
        if not self.bus.write(s.spec.id, ADDR_GOAL_POSITION, goal) or self.bus.set_torque([s.spec.id], True):
            log.error("%s: cannot enable torque: %s; retrying in %g s", s.name, self.bus.stats.last_error,
                      ABSENT_PING_S)
            s.status = "absent"
            s.next_ping_ns = time.monotonic_ns() + int(ABSENT_PING_S * 1e9)
            return False
        ms = self.puppet.safety.bus_watchdog_ms
        if arm and ms and self.bus.set_bus_watchdog([s.spec.id], ms):
            log.warning("%s: bus watchdog not armed: %s", s.name, self.bus.stats.last_error)
        self._brought_up(s, pos)
        return True

    def _brought_up(self, s: _Servo, pos: int) -> None:
        """``s`` holds at ``pos`` (its present position) with torque on: drive it from there."""
        self.core.resync(s.index, float(pos))
        s.status = "ok"
        s.misses = 0
        s.hw_error = 0
        s.position = pos

    def _realtime(self, priority: int) -> None:
        """Every thread of this process to SCHED_FIFO at ``priority`` (the loop's first), or a
        warning why not. All of them, not the loop's alone: another Python thread (the orphan
        guard) preempted at normal priority while it holds the GIL would hold the loop up as
        long as the machine keeps it waiting (priority inversion), and ZeroMQ's I/O thread
        delivers the loop's input."""
        param = os.sched_param(priority)
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, param)
        except (PermissionError, OSError) as exc:
            log.warning("realtime_priority = %d: not permitted (%s); the loop runs with normal scheduling. "
                        "Allow it with CAP_SYS_NICE or an rtprio limit (/etc/security/limits.conf: "
                        "<user> - rtprio %d)", priority, exc.strerror or exc, priority)
            return
        others = 0
        with contextlib.suppress(OSError):
            for tid in os.listdir("/proc/self/task"):
                if int(tid) != threading.get_native_id():
                    with contextlib.suppress(OSError):
                        os.sched_setscheduler(int(tid), os.SCHED_FIFO, param)
                        others += 1
        log.info("control loop at real-time priority %d (SCHED_FIFO; %d other threads too)", priority, others)

    def start(self, now_ns: int) -> list[Output]:
        cfg = self.config
        if cfg.realtime_priority:
            self._realtime(cfg.realtime_priority)
        if cfg.fakebus:
            from hw.dynamixel.fake import fakebus_for

            fb = self._stack.enter_context(fakebus_for(self.puppet, cfg.fakebus, **cfg.fakebus_options))
            self.port = fb.port
            self.fakebus_port = fb.port
            log.info("fake servo bus with %d servos on %s (demo/test mode)", cfg.fakebus, fb.port)
        self.bus = self._make_bus()
        self.bus.open()
        # All together in a few group packets first; one by one only those that did not come
        # up that way, which also says what is wrong with them.
        group = self.bus.bring_up([s.spec for s in self.servos])
        for s in self.servos:
            if s.spec.id in group:
                self._brought_up(s, group[s.spec.id])
                continue
            model = self.bus.ping(s.spec.id)
            if model is None:
                s.status = "absent"
                s.next_ping_ns = now_ns + int(ABSENT_PING_S * 1e9)
                log.error("%s does not answer on %s; retrying every %g s", s.name, self.port, ABSENT_PING_S)
            elif model != s.spec.model_number:
                s.status = "wrong_model"
                log.error("%s is model %d, the puppet file says %s (%d): never driven; fix the ID assignment",
                          s.name, model, s.spec.model, s.spec.model_number)
            else:
                # Watchdogs are armed once all are up: bringing up the others takes longer
                # than a watchdog period, and nothing writes goals meanwhile.
                self._bring_up(s, arm=False)
        ok = self._ok_ids()
        if not ok:
            raise BusError(f"no servo of {self.puppet.path} answers on {self.port} at {self.puppet.bus.baud} baud "
                           f"({self.bus.stats.last_error}); check power, wiring, IDs and baud (puppet servo scan)")
        ms = self.puppet.safety.bus_watchdog_ms
        if ms:
            failed = self.bus.set_bus_watchdog(ok, ms)
            if failed:
                log.warning("bus watchdog not armed on servos %s: %s", failed, self.bus.stats.last_error)
        self.core.start(now_ns, self.core.limiter.pos.copy())
        log.info("driving %d of %d servos on %s at %g Hz (telemetry every %d cycles)", len(ok), len(self.servos),
                 self.port, self.puppet.loop.rate_hz, self.puppet.loop.telemetry_every)
        self._last_write_ns = time.monotonic_ns()
        return []

    # -- inputs -----------------------------------------------------------------------------------

    def screen(self, topic: str, payload: bytes) -> str | None:
        """A pose whose bytes do not hold this rig's DOF-set id is refused (``wrong_rig``)
        before decoding: under a flood of poses for another rig it is a byte search per
        message, and none of them can displace the newest pose for this rig."""
        if topic == self.t_pose and self._dof_set_bytes not in payload:
            self.core.counters.wrong_rig += 1
            return "wrong_rig"
        return None

    def on_frame(self, topic: str, frame: f.Frame, now_ns: int) -> list[Output]:
        if topic == self.t_pose and isinstance(frame, f.CreaturePose):
            c = self.core.counters
            resyncs = c.resyncs
            if not self.core.on_pose(frame, now_ns):
                self.refuse(self.core.last_refusal or "refused", topic, f"seq {frame.seq}, t_ns {frame.t_ns}")
            elif c.resyncs != resyncs:
                log.warning("poses refused for %.0f ms: following the stream from seq %d, t_ns %d (%d resyncs)",
                            RESYNC_NS / 1e6, frame.seq, frame.t_ns, c.resyncs)
            if c.refused in (1, 10, 100) or (c.refused and c.refused % 1000 == 0):
                log.warning("poses refused so far: %d wrong rig, %d non-finite, %d out of range, %d stale, "
                            "%d implausible time", c.wrong_rig, c.non_finite, c.out_of_range, c.stale, c.implausible)
            return []
        if topic == "sys.estop" and isinstance(frame, f.EStop):
            return self._estop(frame, now_ns)
        return []

    def _estop(self, frame: f.EStop, now_ns: int) -> list[Output]:
        if self.bus is None or frame.engage == self.core.estop_engaged:
            return []
        mode = self.puppet.safety.estop
        who = f"{frame.origin or '?'}{': ' + frame.reason if frame.reason else ''}"
        if frame.engage:
            self.core.engage_estop(True, now_ns)
            if mode == "torque_off":
                failed = self.bus.set_torque(self._ok_ids(), False)
                if failed:
                    log.error("E-STOP: torque off not confirmed by servos %s", failed)
            log.warning("E-STOP engaged (%s): %s", who, "torque off" if mode == "torque_off" else "holding")
        else:
            if mode == "torque_off":
                ids = self._ok_ids()
                present = self.bus.read_positions(ids)
                for s in self.servos:
                    if s.status == "ok" and s.spec.id in present:
                        self.core.resync(s.index, float(present[s.spec.id]))
                self.core.engage_estop(False, now_ns)
                goals = dict(zip(self.core.map.ids, self.core.limiter.goals()))
                self.bus.write_goals({i: goals[i] for i in ids})
                self.bus.set_bus_watchdog(ids, 0)
                self.bus.set_torque(ids, True)
                self.bus.set_bus_watchdog(ids, self.puppet.safety.bus_watchdog_ms)
            else:
                self.core.engage_estop(False, now_ns)
            log.warning("E-STOP released (%s)", who)
        return [(self.t_state, self._state_frame(now_ns))]

    # -- the loop ---------------------------------------------------------------------------------

    def on_tick(self, now_ns: int) -> list[Output]:
        if self.bus is None:
            return []
        outs: list[Output] = []
        self._maintenance(now_ns)
        res = self.core.tick(now_ns)
        ids = self._ok_ids()
        if res.write and ids:
            goals = dict(zip(self.core.map.ids, res.goals))
            sent = {i: goals[i] for i in ids}
            if self.bus.write_goals(sent):
                done = time.monotonic_ns()
                self._last_write_ns = done
                if res.pose_recv_ns and res.pose_recv_ns != self.latency.last_pose_ns:
                    self.latency.samples.append((done - res.pose_recv_ns) / 1e6)
                    self.latency.last_pose_ns = res.pose_recv_ns
                outs.append((self.t_cmd, f.ServoCommand(
                    seq=self._cmd_seq, src_t_ns=res.src_t_ns, ids=list(sent), goal=list(sent.values()), torque=True)))
                self._cmd_seq += 1
        self._cycle += 1
        if self._cycle % self.puppet.loop.telemetry_every == 0:
            self._telemetry(now_ns)
            outs.append((self.t_state, self._state_frame(now_ns)))
        return outs

    def _maintenance(self, now_ns: int) -> None:
        assert self.bus is not None
        ms = self.puppet.safety.bus_watchdog_ms
        if ms and self._last_write_ns and (now_ns - self._last_write_ns) > 0.8 * ms * 1e6:
            # The loop (or the bus) stalled for about the watchdog time: the servos may have
            # stopped and now refuse goals until the watchdog is cleared. Clear and re-arm.
            line = self._rearm_log.note(now_ns, (now_ns - self._last_write_ns) / 1e6, ms)
            if line:
                log.warning("%s", line)
            self.bus.broadcast_watchdog(ms)
            self._last_write_ns = now_ns
        for s in self.servos:
            if s.status == "fault" and s.reboot_at_ns is not None and now_ns >= s.reboot_at_ns:
                s.reboot_at_ns = None
                s.reboots += 1
                log.warning("%s: rebooting (attempt %d of %d)", s.name, s.reboots, self.puppet.safety.max_reboots)
                self.bus.reboot(s.spec.id)
                s.status = "rebooting"
                s.reboot_sent_ns = now_ns
                s.next_ping_ns = now_ns + 100_000_000
            elif s.status == "rebooting" and now_ns >= s.next_ping_ns:
                if self.bus.ping(s.spec.id) == s.spec.model_number:
                    self._after_reboot(s, now_ns)
                elif now_ns - s.reboot_sent_ns > REBOOT_TIMEOUT_S * 1e9:
                    log.error("%s did not come back after its reboot; retrying every %g s", s.name, ABSENT_PING_S)
                    s.status = "absent"
                    s.next_ping_ns = now_ns + int(ABSENT_PING_S * 1e9)
                else:
                    s.next_ping_ns = now_ns + 50_000_000
            elif s.status == "absent" and now_ns >= s.next_ping_ns:
                s.next_ping_ns = now_ns + int(ABSENT_PING_S * 1e9)
                model = self.bus.ping(s.spec.id)
                if model == s.spec.model_number and self._bring_up(s):
                    log.warning("%s answers again: configured and re-enabled", s.name)

    def _after_reboot(self, s: _Servo, now_ns: int) -> None:
        assert self.bus is not None
        if not self._bring_up(s):
            return
        hw = self.bus.read(s.spec.id, ADDR_HW_ERROR)
        if hw:
            self.bus.set_torque([s.spec.id], False)
            s.status = "ok"  # so _fault() applies the policy again
            self._fault(s, hw, now_ns)
            return
        log.warning("%s recovered after reboot %d: re-enabled", s.name, s.reboots)

    def _fault(self, s: _Servo, hw_error: int, now_ns: int) -> None:
        safety = self.puppet.safety
        s.hw_error = hw_error
        cause = describe_hw_error(hw_error) if hw_error > 0 else "unreadable"
        detail = f"temperature {s.temperature_c} C, input {s.voltage_dv / 10:.1f} V, load {s.load}"
        if safety.recovery == "reboot" and s.reboots < safety.max_reboots:
            s.status = "fault"
            s.reboot_at_ns = now_ns + int(safety.reboot_delay_s * 1e9)
            log.error("%s: hardware error %s (0x%02x; %s): torque is off; recovery: reboot in %g s (%d of %d)",
                      s.name, cause, max(hw_error, 0), detail, safety.reboot_delay_s, s.reboots + 1, safety.max_reboots)
        else:
            s.status = "off"
            why = "recovery = stay_off" if safety.recovery == "stay_off" else f"{s.reboots} reboots did not clear it"
            log.error("%s: hardware error %s (0x%02x; %s): stays off (%s)", s.name, cause, max(hw_error, 0), detail, why)

    def _telemetry(self, now_ns: int) -> None:
        assert self.bus is not None
        ids = [s.spec.id for s in self.servos if s.status in ("ok", "fault", "off")]
        if not ids:
            return
        tel = self.bus.read_telemetry(ids)
        by_id = {s.spec.id: s for s in self.servos}
        for sid in tel.missing:
            s = by_id[sid]
            s.misses += 1
            if s.misses >= ABSENT_AFTER_MISSES and s.status != "absent":
                log.error("%s stopped answering (%d reads missed; %s): excluded, retrying every %g s",
                          s.name, s.misses, self.bus.stats.last_error, ABSENT_PING_S)
                s.status = "absent"
                s.next_ping_ns = now_ns + int(ABSENT_PING_S * 1e9)
        for sid, r in tel.readings.items():
            s = by_id[sid]
            s.misses = 0
            s.position, s.load, s.temperature_c, s.voltage_dv = r.position, r.load, r.temperature_c, r.voltage_dv
            if r.alert and r.hw_error != 0 and s.status == "ok":
                self._fault(s, r.hw_error, now_ns)
            elif not r.alert:
                s.hw_error = 0

    def _state_frame(self, now_ns: int) -> f.ServoState:
        state = self.core.state
        if state not in ("estop", "closing") and any(s.status != "ok" for s in self.servos):
            state = "fault"
        frame = f.ServoState(
            seq=self._state_seq,
            ids=[s.spec.id for s in self.servos],
            position=[s.position for s in self.servos],
            load=[s.load for s in self.servos],
            temperature_c=[s.temperature_c for s in self.servos],
            voltage_dv=[s.voltage_dv for s in self.servos],
            hw_error=[s.hw_error if s.status != "absent" else -1 for s in self.servos],
            state=state,
            bus_errors=self.bus.stats.errors if self.bus else 0,
        )
        self._state_seq += 1
        return frame

    def status(self) -> str:
        return self.core.state

    # -- shutdown ---------------------------------------------------------------------------------

    def close(self, now_ns: int) -> list[Output]:
        outs: list[Output] = []
        try:
            if self.bus is not None and self.bus.is_open:
                try:
                    self._ease_to_rest()
                finally:
                    ids = [s.spec.id for s in self.servos if s.status not in ("absent", "wrong_model")]
                    if self.hurry and self.puppet.safety.estop == "hold":
                        self._hold_where_they_are(ids)
                    else:
                        failed = self.bus.set_torque(ids, False)
                        self.bus.set_bus_watchdog([i for i in ids if i not in failed], 0)
                        if failed:
                            log.error("torque off not confirmed by servos %s", failed)
                        else:
                            log.info("torque off on %d servos", len(ids))
                        self.core.state = "off"
                    outs.append((self.t_state, self._state_frame(time.monotonic_ns())))
                    line = self._rearm_log.summary(time.monotonic_ns(), self.puppet.safety.bus_watchdog_ms)
                    if line:
                        log.warning("%s", line)
                    lat = sorted(self.latency.samples)
                    if lat:
                        log.info("pose -> goal written: median %.1f ms, p99 %.1f ms over %d poses; bus: %s",
                                 lat[len(lat) // 2], lat[int(len(lat) * 0.99)], len(lat), self.bus.stats.as_dict())
        finally:
            if self.bus is not None:
                self.bus.close()
            self._stack.close()
        return outs

    def _hold_where_they_are(self, ids: list[int]) -> None:
        """A hurried stop on a puppet whose safe state is ``estop = "hold"``: each servo's goal
        is its present position, torque stays on (the bus watchdog, still armed, stops any
        motion once this process is gone)."""
        assert self.bus is not None
        present = self.bus.read_positions(ids)
        if present:
            self.bus.write_goals(present)
        missing = [i for i in ids if i not in present]
        if missing:
            log.error("hold: present position not read from servos %s; their last goal stands", missing)
        log.info("holding %d servos where they are, torque on (estop = \"hold\")", len(ids))
        self.core.state = "estop"

    def _ease_to_rest(self) -> None:
        """Bounded ease to rest at the rest speed (skipped while a torque-off E-stop holds)."""
        assert self.bus is not None
        if self.core.estop_engaged and self.puppet.safety.estop == "torque_off":
            return
        safe = "holding" if self.puppet.safety.estop == "hold" else "torque off"
        if self.hurry:
            log.warning("hurried stop (second Ctrl-C): skipping the ease to rest; servos %s", safe)
            return
        self.core.begin_close()
        period_ns = int(1e9 / self.puppet.loop.rate_hz)
        t0 = time.monotonic_ns()
        deadline = t0 + int(self.puppet.safety.close_timeout_s * 1e9)
        nxt = time.monotonic_ns()
        while time.monotonic_ns() < deadline:
            if self.hurry:
                log.warning("hurried stop (second Ctrl-C): ease to rest cut short after %.1f s; servos %s",
                            (time.monotonic_ns() - t0) / 1e9, safe)
                return
            ids = self._ok_ids()
            if not ids:
                return
            res = self.core.tick(time.monotonic_ns())
            goals = dict(zip(self.core.map.ids, res.goals))
            self.bus.write_goals({i: goals[i] for i in ids})
            if self.core.at_rest():
                return
            nxt += period_ns
            delay = (nxt - time.monotonic_ns()) / 1e9
            if delay > 0:
                time.sleep(delay)
        log.warning("shutdown: not at rest after %g s; switching torque off anyway", self.puppet.safety.close_timeout_s)
