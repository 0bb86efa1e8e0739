"""The X-series control table (XL430-W250, model 1060; XM430-W350, model 1020) with write checks.

Each item has an address, a size (1/2/4 bytes, little endian), an access (``R`` or ``RW``), a
default and a value check. :class:`ControlTable` holds the bytes and answers the Protocol 2.0
error a real servo gives for a write (see :meth:`ControlTable.check_write`).

Decisions where the e-manual leaves room (each is tested in tests/test_fakebus.py):

- A write is all or nothing: if any byte of it fails a check, nothing is written.
- Writing a read-only item, an undefined address or past the table's end -> access error (7).
  EEPROM (addresses below 64) while torque is on -> access error (7).
- Writing only part of a multi-byte item -> data length error (5) (the e-manual's example).
- A value outside the item's own fixed range (operating mode 2 on an XL430, baud 8, status return
  level 3, ...) -> data range error (4).
- A value outside a limit set in another item (goal position outside min/max position limit,
  goal velocity above velocity limit, goal current above current limit, goal PWM above PWM limit)
  -> data limit error (6).
- Reading gaps (reserved addresses) returns zeros; reading past the end -> access error.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Final

from hw.fakebus.protocol2 import (
    ERR_ACCESS,
    ERR_DATA_LENGTH,
    ERR_DATA_LIMIT,
    ERR_DATA_RANGE,
    ERR_NONE,
)

EEPROM_END: Final = 64  # addresses below this are EEPROM, locked while torque is on
TABLE_END: Final = 148  # one past the last emulated address (present temperature 146 + backup 147)

# Addresses used by the emulator (names follow the e-manual).
MODEL_NUMBER, MODEL_INFO, FIRMWARE, ID, BAUD, RETURN_DELAY = 0, 2, 6, 7, 8, 9
DRIVE_MODE, OPERATING_MODE, SHADOW_ID, PROTOCOL_TYPE = 10, 11, 12, 13
HOMING_OFFSET, MOVING_THRESHOLD, TEMPERATURE_LIMIT = 20, 24, 31
MAX_VOLTAGE, MIN_VOLTAGE, PWM_LIMIT, CURRENT_LIMIT = 32, 34, 36, 38
VELOCITY_LIMIT, MAX_POSITION, MIN_POSITION, STARTUP_CONFIG, SHUTDOWN = 44, 48, 52, 60, 63
TORQUE_ENABLE, LED, STATUS_RETURN_LEVEL, REGISTERED_INSTRUCTION, HARDWARE_ERROR = 64, 65, 68, 69, 70
VELOCITY_I, VELOCITY_P, POSITION_D, POSITION_I, POSITION_P = 76, 78, 80, 82, 84
FF2_GAIN, FF1_GAIN, BUS_WATCHDOG = 88, 90, 98
GOAL_PWM, GOAL_CURRENT, GOAL_VELOCITY = 100, 102, 104
PROFILE_ACCELERATION, PROFILE_VELOCITY, GOAL_POSITION = 108, 112, 116
REALTIME_TICK, MOVING, MOVING_STATUS, PRESENT_PWM, PRESENT_LOAD = 120, 122, 123, 124, 126
PRESENT_CURRENT = 126  # XM430: present current (2.69 mA units) at the address of XL430's load
PRESENT_VELOCITY, PRESENT_POSITION, VELOCITY_TRAJECTORY, POSITION_TRAJECTORY = 128, 132, 136, 140
PRESENT_INPUT_VOLTAGE, PRESENT_TEMPERATURE, BACKUP_READY = 144, 146, 147

#: Baud rate register value -> bits per second.
BAUD_RATES: Final = {0: 9600, 1: 57600, 2: 115200, 3: 1_000_000, 4: 2_000_000, 5: 3_000_000,
                     6: 4_000_000, 7: 4_500_000}
BAUD_INDEX: Final = {v: k for k, v in BAUD_RATES.items()}

#: The goal items the bus watchdog error blocks.
GOAL_ITEMS: Final = (GOAL_PWM, GOAL_CURRENT, GOAL_VELOCITY, GOAL_POSITION)

# A check gets (value, table) and returns an error number (0 = fine).
Check = Callable[[int, "ControlTable"], int]


def _range(lo: int, hi: int) -> Check:
    return lambda v, _t: ERR_NONE if lo <= v <= hi else ERR_DATA_RANGE


def _choices(*allowed: int) -> Check:
    return lambda v, _t: ERR_NONE if v in allowed else ERR_DATA_RANGE


def _limit_sym(limit_addr: int, hard: int) -> Check:
    """|value| <= the limit item (data limit error) and <= the item's own range (range error)."""

    def check(v: int, t: ControlTable) -> int:
        if abs(v) > hard:
            return ERR_DATA_RANGE
        return ERR_NONE if abs(v) <= t.get(limit_addr) else ERR_DATA_LIMIT

    return check


def _goal_position(v: int, t: ControlTable) -> int:
    mode = t.get(OPERATING_MODE)
    if mode == 4:  # extended position: the limits do not apply, +-256 turns
        return ERR_NONE if -1_048_575 <= v <= 1_048_575 else ERR_DATA_RANGE
    if not 0 <= v <= 4095:
        # outside one turn is beyond the limits too; the limit error is what the servo reports
        # for any goal outside [min, max] position limit in position mode
        return ERR_DATA_LIMIT
    return ERR_NONE if t.get(MIN_POSITION) <= v <= t.get(MAX_POSITION) else ERR_DATA_LIMIT


@dataclass(frozen=True, slots=True)
class Item:
    """One control-table item."""

    name: str
    address: int
    size: int
    access: str  # "R" or "RW"
    default: int = 0
    signed: bool = False
    check: Check | None = None

    @property
    def eeprom(self) -> bool:
        """True for EEPROM items (locked while torque is on)."""
        return self.address < EEPROM_END


@dataclass(frozen=True, slots=True)
class ModelSpec:
    """What differs between the emulated models."""

    key: str
    name: str
    model_number: int
    firmware: int
    operating_modes: tuple[int, ...]
    has_current: bool
    temperature_limit: int
    max_voltage: int
    min_voltage: int
    voltage_range: tuple[int, int]
    velocity_limit: int
    no_load_speed: int  # profile velocity units (0.229 rpm) at nominal voltage
    nominal_voltage: int  # 0.1 V
    velocity_i: int
    position_p: int
    items: dict[int, Item] = field(default_factory=dict)


def _items(spec: ModelSpec) -> dict[int, Item]:
    vlo, vhi = spec.voltage_range
    items = [
        Item("model_number", MODEL_NUMBER, 2, "R", spec.model_number),
        Item("model_information", MODEL_INFO, 4, "R", 0),
        Item("firmware_version", FIRMWARE, 1, "R", spec.firmware),
        Item("id", ID, 1, "RW", 1, check=_range(0, 252)),
        Item("baud_rate", BAUD, 1, "RW", 1, check=_range(0, 7)),
        Item("return_delay_time", RETURN_DELAY, 1, "RW", 250, check=_range(0, 254)),
        Item("drive_mode", DRIVE_MODE, 1, "RW", 0,
             check=lambda v, _t: ERR_NONE if v & ~0b1101 == 0 else ERR_DATA_RANGE),
        Item("operating_mode", OPERATING_MODE, 1, "RW", 3, check=_choices(*spec.operating_modes)),
        Item("secondary_id", SHADOW_ID, 1, "RW", 255,
             check=lambda v, _t: ERR_NONE if v <= 252 or v == 255 else ERR_DATA_RANGE),
        Item("protocol_type", PROTOCOL_TYPE, 1, "RW", 2, check=_choices(1, 2)),
        Item("homing_offset", HOMING_OFFSET, 4, "RW", 0, True, _range(-1_044_479, 1_044_479)),
        Item("moving_threshold", MOVING_THRESHOLD, 4, "RW", 10, check=_range(0, 1023)),
        Item("temperature_limit", TEMPERATURE_LIMIT, 1, "RW", spec.temperature_limit,
             check=_range(0, 100)),
        Item("max_voltage_limit", MAX_VOLTAGE, 2, "RW", spec.max_voltage, check=_range(vlo, vhi)),
        Item("min_voltage_limit", MIN_VOLTAGE, 2, "RW", spec.min_voltage, check=_range(vlo, vhi)),
        Item("pwm_limit", PWM_LIMIT, 2, "RW", 885, check=_range(0, 885)),
        Item("velocity_limit", VELOCITY_LIMIT, 4, "RW", spec.velocity_limit, check=_range(0, 1023)),
        Item("max_position_limit", MAX_POSITION, 4, "RW", 4095, check=_range(0, 4095)),
        Item("min_position_limit", MIN_POSITION, 4, "RW", 0, check=_range(0, 4095)),
        Item("startup_configuration", STARTUP_CONFIG, 1, "RW", 0, check=_range(0, 3)),
        Item("shutdown", SHUTDOWN, 1, "RW", 52, check=_range(0, 0x3F)),
        Item("torque_enable", TORQUE_ENABLE, 1, "RW", 0, check=_range(0, 1)),
        Item("led", LED, 1, "RW", 0, check=_range(0, 1)),
        Item("status_return_level", STATUS_RETURN_LEVEL, 1, "RW", 2, check=_range(0, 2)),
        Item("registered_instruction", REGISTERED_INSTRUCTION, 1, "R", 0),
        Item("hardware_error_status", HARDWARE_ERROR, 1, "R", 0),
        Item("velocity_i_gain", VELOCITY_I, 2, "RW", spec.velocity_i, check=_range(0, 16383)),
        Item("velocity_p_gain", VELOCITY_P, 2, "RW", 100, check=_range(0, 16383)),
        Item("position_d_gain", POSITION_D, 2, "RW", 0, check=_range(0, 16383)),
        Item("position_i_gain", POSITION_I, 2, "RW", 0, check=_range(0, 16383)),
        Item("position_p_gain", POSITION_P, 2, "RW", spec.position_p, check=_range(0, 16383)),
        Item("feedforward_2nd_gain", FF2_GAIN, 2, "RW", 0, check=_range(0, 16383)),
        Item("feedforward_1st_gain", FF1_GAIN, 2, "RW", 0, check=_range(0, 16383)),
        # -1 (0xFF) is the servo's own "watchdog expired" mark; writes accept 0..127
        Item("bus_watchdog", BUS_WATCHDOG, 1, "RW", 0, True, _range(0, 127)),
        Item("goal_pwm", GOAL_PWM, 2, "RW", 0, True, _limit_sym(PWM_LIMIT, 885)),
        Item("goal_velocity", GOAL_VELOCITY, 4, "RW", 0, True, _limit_sym(VELOCITY_LIMIT, 1023)),
        Item("profile_acceleration", PROFILE_ACCELERATION, 4, "RW", 0, check=_range(0, 32767)),
        Item("profile_velocity", PROFILE_VELOCITY, 4, "RW", 0, check=_range(0, 32767)),
        Item("goal_position", GOAL_POSITION, 4, "RW", 0, True, _goal_position),
        Item("realtime_tick", REALTIME_TICK, 2, "R", 0),
        Item("moving", MOVING, 1, "R", 0),
        Item("moving_status", MOVING_STATUS, 1, "R", 0),
        Item("present_pwm", PRESENT_PWM, 2, "R", 0, True),
        Item("present_current" if spec.has_current else "present_load", PRESENT_LOAD, 2, "R", 0, True),
        Item("present_velocity", PRESENT_VELOCITY, 4, "R", 0, True),
        Item("present_position", PRESENT_POSITION, 4, "R", 0, True),
        Item("velocity_trajectory", VELOCITY_TRAJECTORY, 4, "R", 0, True),
        Item("position_trajectory", POSITION_TRAJECTORY, 4, "R", 0, True),
        Item("present_input_voltage", PRESENT_INPUT_VOLTAGE, 2, "R", spec.nominal_voltage),
        Item("present_temperature", PRESENT_TEMPERATURE, 1, "R", 30),
        Item("backup_ready", BACKUP_READY, 1, "R", 0),
    ]
    if spec.has_current:
        items.append(Item("current_limit", CURRENT_LIMIT, 2, "RW", 1193, check=_range(0, 1193)))
        items.append(Item("goal_current", GOAL_CURRENT, 2, "RW", 0, True,
                          _limit_sym(CURRENT_LIMIT, 1193)))
    return {it.address: it for it in sorted(items, key=lambda i: i.address)}


def _spec(**kw: object) -> ModelSpec:
    spec = ModelSpec(**kw)  # type: ignore[arg-type]
    spec.items.update(_items(spec))
    return spec


MODELS: Final[dict[str, ModelSpec]] = {
    "xl430": _spec(key="xl430", name="XL430-W250", model_number=1060, firmware=46,
                   operating_modes=(1, 3, 4, 16), has_current=False, temperature_limit=72,
                   max_voltage=140, min_voltage=60, voltage_range=(60, 140), velocity_limit=265,
                   no_load_speed=249, nominal_voltage=111, velocity_i=1000, position_p=640),
    "xm430": _spec(key="xm430", name="XM430-W350", model_number=1020, firmware=46,
                   operating_modes=(0, 1, 3, 4, 5, 16), has_current=True, temperature_limit=80,
                   max_voltage=160, min_voltage=95, voltage_range=(95, 160), velocity_limit=200,
                   no_load_speed=201, nominal_voltage=120, velocity_i=1920, position_p=800),
}
MODEL_BY_NUMBER: Final = {m.model_number: m for m in MODELS.values()}


class ControlTable:
    """The bytes of one servo's control table plus typed access and Protocol 2.0 write checks."""

    def __init__(self, spec: ModelSpec) -> None:
        self.spec = spec
        self.data = bytearray(TABLE_END)
        # byte address -> the item covering it
        self._owner: dict[int, Item] = {}
        for it in spec.items.values():
            for a in range(it.address, it.address + it.size):
                self._owner[a] = it
        self.reset_all()

    # -- typed access (no checks: the servo's own bookkeeping) -------------------------------
    def item(self, address: int) -> Item:
        """The item starting at ``address`` (KeyError if none)."""
        return self.spec.items[address]

    def get(self, address: int) -> int:
        """The value of the item at ``address``."""
        it = self.spec.items[address]
        return int.from_bytes(self.data[address: address + it.size], "little", signed=it.signed)

    def set(self, address: int, value: int) -> None:
        """Store ``value`` in the item at ``address`` (wrapped to its size)."""
        it = self.spec.items[address]
        value &= (1 << (8 * it.size)) - 1
        self.data[address: address + it.size] = value.to_bytes(it.size, "little")

    def reset_all(self) -> None:
        """Every item to its default (a factory reset)."""
        for it in self.spec.items.values():
            self.set(it.address, it.default)

    def reset_ram(self) -> None:
        """RAM items (address >= 64) to their defaults (a reboot); EEPROM is kept."""
        for it in self.spec.items.values():
            if not it.eeprom:
                self.set(it.address, it.default)

    # -- protocol access -----------------------------------------------------------------------
    def read(self, address: int, length: int) -> tuple[int, bytes]:
        """``(error, bytes)`` of a read: access error past the end, zeros in reserved gaps."""
        if length < 0 or address < 0 or address + length > TABLE_END:
            return ERR_ACCESS, b""
        return ERR_NONE, bytes(self.data[address: address + length])

    def check_write(self, address: int, data: bytes, torque_on: bool) -> int:
        """The error a servo answers for writing ``data`` at ``address`` (0 if it is accepted).

        Checks run item by item against a trial copy, so a write that sets the min/max
        position limits together with a goal in one packet is judged with the new limits.
        """
        end = address + len(data)
        if address < 0 or not data or end > TABLE_END:
            return ERR_ACCESS
        trial = ControlTable.__new__(ControlTable)
        trial.spec, trial._owner, trial.data = self.spec, self._owner, bytearray(self.data)
        trial.data[address:end] = data
        a = address
        while a < end:
            it = self._owner.get(a)
            if it is None:
                return ERR_ACCESS
            if it.access != "RW":
                return ERR_ACCESS
            if it.eeprom and torque_on:
                return ERR_ACCESS
            if a != it.address or it.address + it.size > end:
                return ERR_DATA_LENGTH
            a += it.size
        a = address
        while a < end:
            it = self._owner[a]
            if it.check is not None:
                err = it.check(trial.get(it.address), trial)
                if err:
                    return err
            a += it.size
        return ERR_NONE

    def items_in(self, address: int, length: int) -> list[Item]:
        """The items a write of ``length`` bytes at ``address`` touches."""
        seen: list[Item] = []
        for a in range(address, address + length):
            it = self._owner.get(a)
            if it is not None and (not seen or seen[-1] is not it):
                seen.append(it)
        return seen
