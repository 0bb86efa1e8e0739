"""One emulated X-series servo: control table, motion, heat, voltage, errors and bus watchdog.

The model (deliberately simple, but with the behaviours a controller must cope with):

- Profile generator (position modes 3/4): a velocity/acceleration-limited trajectory toward Goal
  Position, as the e-manual's velocity-based profile (Drive Mode bit 2 = 0): Profile Velocity
  (0.229 rpm units; 0 = as fast as the motor goes), Profile Acceleration (214.577 rev/min^2; 0 =
  unlimited), braking in time to stop at the goal. Time-based profile (bit 2 = 1): Profile
  Velocity is the move time in ms and Profile Acceleration the ramp time, fixed when the goal is
  written. Velocity mode (1) ramps to Goal Velocity. Other modes hold position.
- Motor: the horn follows the trajectory with a first-order lag (``TAU`` s) and a rate limit
  (the no-load speed scaled by input voltage). An obstacle range stops the horn; the load is
  proportional to the tracking error, so it rises while the trajectory runs on against a block.
- Load (XL430: 0.1 % units at 126; XM430: current in 2.69 mA units, 100 % = Current Limit).
  |load| >= 100 % for ``OVERLOAD_TIME`` s -> overload error.
- Temperature: first order toward ambient + heating by load^2 (minutes), plus an injected heat
  pulse (forced overheating) that decays in about a second.
- Hardware errors latch in address 70 when their Shutdown (63) bit is set (default 0x34:
  overheating, electrical shock, overload; input voltage only if bit 0 is set), switch torque
  off, set the alert bit of every status, and refuse Torque Enable = 1 (result fail) until a
  REBOOT. A reboot re-checks the physics: a servo that is still too hot latches again.
- Bus watchdog (98, 20 ms units, active while torque is on): when no instruction reached the
  servo for longer, it stops where it is (Goal Position := Present Position, torque stays on,
  so it holds), 98 reads -1, and goal writes answer data range error until 0 is written to 98.
- Torque Enable 0 -> 1 sets Goal Position to Present Position (decision: no jump on enable).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from hw.fakebus import control_table as ct
from hw.fakebus.config import ServoConfig
from hw.fakebus.protocol2 import ERR_ACCESS, ERR_DATA_RANGE, ERR_NONE, ERR_RESULT_FAIL

TICKS_PER_S_PER_VEL_UNIT = 0.229 * 4096 / 60.0  # Profile/Present Velocity unit in ticks/s
TICKS_PER_S2_PER_ACC_UNIT = 214.577 * 4096 / 3600.0  # Profile Acceleration unit in ticks/s^2
TAU = 0.006  # s, position loop lag of the horn behind the trajectory
LOAD_PER_TICK = 0.5  # % load per tick of tracking error (100 % at 200 ticks behind)
FRICTION_PCT = 3.0  # % load while moving freely
OVERLOAD_TIME = 1.0  # s of saturated load before an overload error
AMBIENT_C = 30.0
THERMAL_TAU = 120.0  # s
HEAT_AT_FULL_LOAD_C = 50.0  # steady-state rise at 100 % load
HEAT_PULSE_TAU = 1.0  # s, decay of an injected overheating pulse
SUBSTEP = 0.002  # s, integration step
MAX_CATCHUP = 5.0  # s integrated at full resolution after a long gap

HW_INPUT_VOLTAGE = 0x01
HW_OVERHEATING = 0x04
HW_ENCODER = 0x08
HW_ELECTRICAL_SHOCK = 0x10
HW_OVERLOAD = 0x20


@dataclass(slots=True)
class PendingWrite:
    """A REG WRITE waiting for ACTION."""

    address: int
    data: bytes


class Servo:
    """One servo. All times are seconds on the caller's monotonic clock."""

    def __init__(self, cfg: ServoConfig, baud_index: int, now: float) -> None:
        self.cfg = cfg
        self.spec = ct.MODELS[cfg.model]
        self.table = ct.ControlTable(self.spec)
        self.table.set(ct.ID, cfg.dxl_id)
        self.table.set(ct.BAUD, baud_index)
        self.pos = float(cfg.start_position)
        self.vel = 0.0
        self.p_ref = self.pos
        self.v_ref = 0.0
        self.load = 0.0  # percent, signed
        self.temp = AMBIENT_C
        self.heat_pulse = 0.0
        self.voltage_override: float | None = None  # volts
        self.hw_error = 0
        self.watchdog_expired = False
        self.last_comm = now
        self.last_tick = now
        self.t0 = now
        self.saturated_since: float | None = None
        self.reboot_until = 0.0
        self.pending: PendingWrite | None = None
        self._tb_limits: tuple[float, float] | None = None  # time-based profile (vmax, amax)
        self._dirty = True
        self._thermal_gap = 0.0
        self.table.set(ct.GOAL_POSITION, round(self.pos))
        self._publish(now)

    # -- identity ------------------------------------------------------------------------------
    @property
    def dxl_id(self) -> int:
        """The current ID (address 7; a write changes it)."""
        return self.table.data[ct.ID]

    @property
    def baud(self) -> int:
        """The servo's baud rate in bit/s (address 8)."""
        return ct.BAUD_RATES[self.table.data[ct.BAUD]]

    @property
    def torque_on(self) -> bool:
        """Torque Enable (64)."""
        return self.table.data[ct.TORQUE_ENABLE] == 1

    @property
    def status_return_level(self) -> int:
        """Status Return Level (68): 0 ping only, 1 + reads, 2 all."""
        return self.table.data[ct.STATUS_RETURN_LEVEL]

    @property
    def return_delay(self) -> float:
        """Return Delay Time (9) in seconds (2 us units)."""
        return self.table.data[ct.RETURN_DELAY] * 2e-6

    def alive(self, now: float) -> bool:
        """False while rebooting."""
        return now >= self.reboot_until

    def error_byte(self, err: int) -> int:
        """``err`` plus the alert bit if a hardware error is latched."""
        return err | (0x80 if self.hw_error else 0)

    def touch(self, now: float) -> None:
        """An instruction reached this servo: restart the bus watchdog interval."""
        self.last_comm = now

    # -- faults --------------------------------------------------------------------------------
    def inject_heat(self) -> None:
        """Forced overheating: a heat pulse taking the temperature 3 C above its limit."""
        limit = self.table.get(ct.TEMPERATURE_LIMIT)
        self.heat_pulse = max(self.heat_pulse, limit + 3.0 - self.temp)

    def inject_overload(self) -> None:
        """Forced overload: latch the overload error now (if Shutdown selects it)."""
        self._latch(HW_OVERLOAD)

    # -- protocol operations -------------------------------------------------------------------
    def read(self, address: int, length: int, now: float) -> tuple[int, bytes]:
        """``(error, data)`` of a read (after bringing the state up to ``now``)."""
        self.tick(now)
        if self._dirty and address + length > ct.REALTIME_TICK:
            self._publish(now)
        return self.table.read(address, length)

    def check_write(self, address: int, data: bytes) -> int:
        """The error a write would answer, without applying it."""
        err = self.table.check_write(address, data, self.torque_on)
        if err:
            return err
        end = address + len(data)
        touches = lambda a: address <= a < end
        if self.watchdog_expired and any(touches(a) for a in ct.GOAL_ITEMS if a in self.spec.items):
            return ERR_DATA_RANGE
        if touches(ct.TORQUE_ENABLE) and data[ct.TORQUE_ENABLE - address] == 1 and self.hw_error:
            return ERR_RESULT_FAIL
        return ERR_NONE

    def write(self, address: int, data: bytes, now: float) -> int:
        """Check and apply a write; returns the error (nothing is written on error)."""
        self.tick(now)
        err = self.check_write(address, data)
        if err:
            return err
        self._apply(address, data, now)
        return ERR_NONE

    def reg_write(self, address: int, data: bytes, now: float) -> int:
        """REG WRITE: checked now, applied by ACTION."""
        self.tick(now)
        err = self.check_write(address, data)
        if err:
            return err
        self.pending = PendingWrite(address, bytes(data))
        self.table.set(ct.REGISTERED_INSTRUCTION, 1)
        return ERR_NONE

    def action(self, now: float) -> int:
        """ACTION: apply the registered write (instruction error if there is none)."""
        from hw.fakebus.protocol2 import ERR_INSTRUCTION

        self.tick(now)
        if self.pending is None:
            return ERR_INSTRUCTION
        p, self.pending = self.pending, None
        self.table.set(ct.REGISTERED_INSTRUCTION, 0)
        err = self.check_write(p.address, p.data)  # the state may have changed since
        if not err:
            self._apply(p.address, p.data, now)
        return err

    def reboot(self, now: float, reboot_time: float) -> None:
        """REBOOT: RAM to defaults, latched errors cleared, torque off, silent for a while."""
        self.tick(now)
        self.table.reset_ram()
        self.hw_error = 0
        self.watchdog_expired = False
        self.pending = None
        self.saturated_since = None
        self.p_ref, self.v_ref = self.pos, 0.0
        self.table.set(ct.GOAL_POSITION, round(self.pos))
        self.reboot_until = now + reboot_time
        self.last_comm = now
        self._publish(now)

    def factory_reset(self, option: int, now: float, reboot_time: float) -> int:
        """FACTORY RESET: 0xFF all, 0x01 all but ID, 0x02 all but ID and baud; then a reboot."""
        if option not in (0x01, 0x02, 0xFF):
            return ERR_DATA_RANGE
        if self.torque_on:
            return ERR_ACCESS  # decision: EEPROM is locked under torque, so is a reset
        keep_id, keep_baud = self.dxl_id, self.table.data[ct.BAUD]
        self.table.reset_all()
        if option in (0x01, 0x02):
            self.table.set(ct.ID, keep_id)
        if option == 0x02:
            self.table.set(ct.BAUD, keep_baud)
        self.reboot(now, reboot_time)
        return ERR_NONE

    def clear_multi_turn(self, now: float) -> int:
        """CLEAR (option 0x01): keep the position within one turn; result fail while moving."""
        self.tick(now)
        if abs(self.v_ref) > 0 or abs(self.vel) > 1.0:
            return ERR_RESULT_FAIL
        self.pos = self.pos % 4096
        self.p_ref = self.pos
        self._publish(now)
        return ERR_NONE

    # -- simulation ----------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        """Advance the physics to ``now`` (lazily: callers tick a servo when they touch it).

        A bus-watchdog expiry inside the interval is handled at its own time, so the servo stops
        where it was when the watchdog fired, however late the next tick comes.
        """
        if now <= self.last_tick:
            return
        deadline = self._watchdog_deadline()
        if deadline is not None and deadline < now:
            self._integrate(max(deadline, self.last_tick))
            self._expire_watchdog()
        self._integrate(now)
        self._dirty = True

    def _integrate(self, now: float) -> None:
        gap = now - self.last_tick
        if gap <= 0:
            return
        if self._settled():
            self.last_tick = now
            self._thermal(gap, now)
            return
        step_total = min(gap, MAX_CATCHUP)
        n = max(1, math.ceil(step_total / SUBSTEP))
        dt = step_total / n
        base = now - step_total
        for k in range(n):
            self._step(dt, base + (k + 1) * dt)
        self.last_tick = now
        self._thermal(gap, now)

    def _settled(self) -> bool:
        """Nothing moves: torque off without a hand on it, or resting on its goal."""
        if not self.torque_on:
            return self.cfg.hand is None and self.vel == 0.0
        mode = self.table.data[ct.OPERATING_MODE]
        if mode in (3, 4):
            goal = float(self.table.get(ct.GOAL_POSITION))
            return self.v_ref == 0.0 and self.p_ref == goal and abs(self.pos - goal) < 1e-3 and abs(self.load) < 1e-3
        return mode != 1 and self.v_ref == 0.0 and self.vel == 0.0

    def _motor_max(self) -> float:
        v = self.input_voltage()
        return self.spec.no_load_speed * TICKS_PER_S_PER_VEL_UNIT * max(0.0, v / (self.spec.nominal_voltage / 10))

    def input_voltage(self) -> float:
        """Present input voltage in volts (sags a little under load)."""
        base = self.voltage_override if self.voltage_override is not None else self.spec.nominal_voltage / 10
        return base - 0.4 * abs(self.load) / 100.0

    def _limits(self) -> tuple[float, float]:
        motor = self._motor_max()
        if self._tb_limits is not None:
            vmax, amax = self._tb_limits
            return min(vmax, motor), amax
        pv = self.table.get(ct.PROFILE_VELOCITY)
        pa = self.table.get(ct.PROFILE_ACCELERATION)
        vlim = self.table.get(ct.VELOCITY_LIMIT)
        vmax = motor
        if pv > 0:
            vmax = min(vmax, pv * TICKS_PER_S_PER_VEL_UNIT)
        if vlim > 0:
            vmax = min(vmax, vlim * TICKS_PER_S_PER_VEL_UNIT)
        amax = pa * TICKS_PER_S2_PER_ACC_UNIT if pa > 0 else math.inf
        return vmax, amax

    def _step(self, dt: float, t: float) -> None:
        if not self.torque_on:
            if self.cfg.hand is not None:  # moved by hand for calibration
                lo, hi, period = self.cfg.hand
                phase = 2 * math.pi * (t - self.t0) / period
                new = lo + (hi - lo) * 0.5 * (1 - math.cos(phase))
                self.vel = (new - self.pos) / dt
                self.pos = new
            else:
                self.vel = 0.0
            self.p_ref, self.v_ref, self.load = self.pos, 0.0, 0.0
            self.saturated_since = None
            return
        mode = self.table.data[ct.OPERATING_MODE]
        vmax, amax = self._limits()
        if mode in (3, 4):
            goal = float(self.table.get(ct.GOAL_POSITION))
            err = goal - self.p_ref
            v_des = math.copysign(min(vmax, math.sqrt(2 * amax * abs(err)) if math.isfinite(amax) else math.inf,
                                      abs(err) / dt), err)
            dv = v_des - self.v_ref
            if math.isfinite(amax):
                dv = max(-amax * dt, min(amax * dt, dv))
            self.v_ref += dv
            before = goal - self.p_ref
            self.p_ref += self.v_ref * dt
            after = goal - self.p_ref
            crossed = before == 0 or (before > 0) != (after > 0)
            slow = abs(self.v_ref) <= (amax * dt * 2 if math.isfinite(amax) else math.inf)
            if abs(after) < 1e-6 or (crossed and slow):
                self.p_ref, self.v_ref = goal, 0.0  # arrived (snap the discretisation error)
        elif mode == 1:
            target = self.table.get(ct.GOAL_VELOCITY) * TICKS_PER_S_PER_VEL_UNIT
            target = max(-vmax, min(vmax, target))
            dv = target - self.v_ref
            if math.isfinite(amax):
                dv = max(-amax * dt, min(amax * dt, dv))
            self.v_ref += dv
            self.p_ref += self.v_ref * dt
        else:
            self.v_ref = 0.0
        motor = self._motor_max()
        v_cmd = max(-motor, min(motor, (self.p_ref - self.pos) / TAU))
        new = self.pos + v_cmd * dt
        if self.cfg.obstacle is not None:
            lo, hi = self.cfg.obstacle
            new = max(float(lo), min(float(hi), new))
        if mode == 3:
            new = max(0.0, min(4095.0, new))
        self.vel = (new - self.pos) / dt
        self.pos = new
        lag = self.p_ref - self.pos
        load = LOAD_PER_TICK * lag + (math.copysign(FRICTION_PCT, self.vel) if abs(self.vel) > 1 else 0.0)
        self.load = max(-100.0, min(100.0, load))
        if abs(self.load) >= 100.0:
            if self.saturated_since is None:
                self.saturated_since = t
            elif t - self.saturated_since >= OVERLOAD_TIME:
                self._latch(HW_OVERLOAD)
        else:
            self.saturated_since = None

    def _thermal(self, gap: float, now: float) -> None:
        # decision: heat and voltage are evaluated every 10 ms at most (they change slowly and
        # this keeps a read of 20 servos cheap)
        self._thermal_gap += gap
        if self._thermal_gap < 0.01:
            return
        gap, self._thermal_gap = self._thermal_gap, 0.0
        target = AMBIENT_C + HEAT_AT_FULL_LOAD_C * (self.load / 100.0) ** 2
        self.temp = target + (self.temp - target) * math.exp(-gap / THERMAL_TAU)
        self.heat_pulse *= math.exp(-gap / HEAT_PULSE_TAU)
        if self.temperature() > self.table.get(ct.TEMPERATURE_LIMIT):
            self._latch(HW_OVERHEATING)
        v10 = self.input_voltage() * 10
        if not self.table.get(ct.MIN_VOLTAGE) <= v10 <= self.table.get(ct.MAX_VOLTAGE):
            self._latch(HW_INPUT_VOLTAGE)

    def temperature(self) -> float:
        """Present temperature in C."""
        return self.temp + self.heat_pulse

    def _latch(self, bit: int) -> None:
        if not self.table.data[ct.SHUTDOWN] & bit:
            return
        self.hw_error |= bit
        self.table.set(ct.HARDWARE_ERROR, self.hw_error)
        self.table.set(ct.TORQUE_ENABLE, 0)

    def _watchdog_deadline(self) -> float | None:
        wd = self.table.get(ct.BUS_WATCHDOG)
        if wd > 0 and self.torque_on and not self.watchdog_expired:
            return self.last_comm + wd * 0.02
        return None

    def _expire_watchdog(self) -> None:
        self.watchdog_expired = True
        self.table.set(ct.BUS_WATCHDOG, -1)
        # stop where it is and hold (torque stays on)
        self.p_ref, self.v_ref = self.pos, 0.0
        self.table.set(ct.GOAL_POSITION, round(self.pos))
        self.table.set(ct.GOAL_VELOCITY, 0)

    def _apply(self, address: int, data: bytes, now: float) -> None:
        was_on = self.torque_on
        end = address + len(data)
        self.table.data[address:end] = data
        touches = lambda a: address <= a < end
        if touches(ct.TORQUE_ENABLE) and self.torque_on and not was_on:
            self.p_ref, self.v_ref = self.pos, 0.0
            self.table.set(ct.GOAL_POSITION, round(self.pos))
            self.last_comm = now
            self._tb_limits = None
        if touches(ct.BUS_WATCHDOG):
            self.last_comm = now
            if self.table.get(ct.BUS_WATCHDOG) == 0:
                self.watchdog_expired = False
        if touches(ct.OPERATING_MODE):
            self.p_ref, self.v_ref = self.pos, 0.0
        if touches(ct.GOAL_POSITION) or touches(ct.DRIVE_MODE):
            self._tb_limits = None
            if self.table.data[ct.DRIVE_MODE] & 0b100:
                self._tb_limits = self._time_based(float(self.table.get(ct.GOAL_POSITION)))
        self._publish(now)

    def _time_based(self, goal: float) -> tuple[float, float] | None:
        t_total = self.table.get(ct.PROFILE_VELOCITY) / 1000.0
        t_acc = self.table.get(ct.PROFILE_ACCELERATION) / 1000.0
        if t_total <= 0:
            return None
        t_acc = min(t_acc, t_total / 2)
        dist = abs(goal - self.p_ref)
        vmax = max(dist / (t_total - t_acc), 1e-6)
        amax = vmax / t_acc if t_acc > 0 else math.inf
        return vmax, amax

    def _publish(self, now: float) -> None:
        """Write the present values (addresses 120..146) into the table in one pack."""
        t = self.table
        self._dirty = False
        t.data[ct.HARDWARE_ERROR] = self.hw_error
        if self.spec.has_current:
            load = self.load / 100.0 * t.get(ct.CURRENT_LIMIT)
        else:
            load = self.load * 10
        threshold = t.get(ct.MOVING_THRESHOLD)
        moving = self.torque_on and (self.v_ref != 0.0 or abs(self.vel) > threshold * TICKS_PER_S_PER_VEL_UNIT)
        in_pos = abs(t.get(ct.GOAL_POSITION) - self.pos) <= threshold
        values = (
            int((now - self.t0) * 1000) % 32768,
            1 if moving else 0,
            (1 if in_pos else 0) | (2 if self.v_ref != 0.0 else 0),
            round(self.load / 100.0 * t.get(ct.PWM_LIMIT)),
            round(load),
            round(self.vel / TICKS_PER_S_PER_VEL_UNIT),
            round(self.pos),
            round(self.v_ref / TICKS_PER_S_PER_VEL_UNIT),
            round(self.p_ref),
            round(self.input_voltage() * 10),
            round(self.temperature()),
        )
        try:
            _PRESENT.pack_into(t.data, ct.REALTIME_TICK, *values)
        except struct.error:  # an absurd value (e.g. a huge extended-mode position): saturate
            limits = (65535, 255, 255, 32767, 32767, 2**31 - 1, 2**31 - 1, 2**31 - 1, 2**31 - 1, 65535, 255)
            lows = (0, 0, 0, -32768, -32768, -2**31, -2**31, -2**31, -2**31, 0, 0)
            clipped = [max(lo, min(hi, v)) for v, lo, hi in zip(values, lows, limits)]
            _PRESENT.pack_into(t.data, ct.REALTIME_TICK, *clipped)


# 120 tick, 122 moving, 123 moving status, 124 PWM, 126 load/current, 128 velocity, 132 position,
# 136 velocity trajectory, 140 position trajectory, 144 input voltage, 146 temperature
_PRESENT = struct.Struct("<HBBhhiiiiHB")
