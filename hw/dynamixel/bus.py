"""The servo bus interface: what the servo service needs from a chain of smart servos.

:class:`ServoBus` is typed and abstract; :class:`hw.dynamixel.sdk_bus.DynamixelBus` implements it
on the Dynamixel SDK (Protocol 2.0, X series). Every method returns what happened instead of
raising for one failed transaction: a show loop must survive "There is no status packet". Errors
are counted in :class:`BusStats` (retried transactions, failures by kind).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

from hw.dynamixel.puppet_file import ServoSpec

# -- X-series control table (address, size) ----------------------------------------------------
ADDR_MODEL = (0, 2)
ADDR_ID = (7, 1)
ADDR_BAUD = (8, 1)
ADDR_RETURN_DELAY = (9, 1)
ADDR_OPERATING_MODE = (11, 1)
ADDR_VELOCITY_LIMIT = (44, 4)
ADDR_MAX_POSITION = (48, 4)
ADDR_MIN_POSITION = (52, 4)
ADDR_TORQUE_ENABLE = (64, 1)
ADDR_STATUS_RETURN = (68, 1)
ADDR_HW_ERROR = (70, 1)
ADDR_BUS_WATCHDOG = (98, 1)
ADDR_PROFILE_ACCEL = (108, 4)
ADDR_PROFILE_VELOCITY = (112, 4)
ADDR_GOAL_POSITION = (116, 4)
ADDR_PRESENT_LOAD = (126, 2)
ADDR_PRESENT_POSITION = (132, 4)
ADDR_INPUT_VOLTAGE = (144, 2)
ADDR_TEMPERATURE = (146, 1)
#: The telemetry block read in one (fast) sync read: present load .. present temperature.
TELEMETRY_START = 126
TELEMETRY_LEN = 146 + 1 - 126

OPERATING_MODE_POSITION = 3
#: Velocity and profile units: 0.229 rev/min per unit -> ticks/s.
VELOCITY_UNIT_TPS = 0.229 * 4096 / 60.0
#: Profile acceleration unit: 214.577 rev/min^2 -> ticks/s^2.
ACCEL_UNIT_TPS2 = 214.577 * 4096 / 3600.0

#: Hardware Error Status (address 70) bits -> cause.
HW_ERROR_BITS: dict[int, str] = {
    0: "input voltage",
    2: "overheating",
    3: "motor encoder",
    4: "electrical shock",
    5: "overload",
}
#: Status packet ERR byte bit 7: a hardware error is latched.
ERR_ALERT = 0x80
ERR_CODES: dict[int, str] = {
    1: "result fail", 2: "instruction error", 3: "CRC error", 4: "data range error",
    5: "data length error", 6: "data limit error", 7: "access error",
}


def describe_hw_error(bits: int) -> str:
    """``0x24`` -> ``"overheating, overload"``."""
    names = [name for bit, name in HW_ERROR_BITS.items() if bits & (1 << bit)]
    unknown = bits & ~sum(1 << b for b in HW_ERROR_BITS)
    if unknown:
        names.append(f"unknown bits 0x{unknown:02x}")
    return ", ".join(names) or "none"


class BusError(RuntimeError):
    """A bus operation that must succeed (open, configure) failed; the message says which servo
    and what the bus answered."""


@dataclass
class ServoReading:
    """One servo's telemetry from one read."""

    id: int
    position: int  # ticks
    load: int  # signed raw present load (XL: 0.1 %) / current (XM: 2.69 mA)
    voltage_dv: int  # 0.1 V
    temperature_c: int
    alert: bool  # the status ERR byte's alert bit (a hardware error is latched)
    hw_error: int = 0  # Hardware Error Status bits (read only when ``alert``)


@dataclass
class Telemetry:
    """The result of one telemetry read over a group of servos."""

    readings: dict[int, ServoReading] = field(default_factory=dict)
    missing: list[int] = field(default_factory=list)  # no (valid) reply this time
    #: Not read this time (a staged read, see ``DynamixelBus``): no reading, and no miss either.
    pending: list[int] = field(default_factory=list)
    method: str = ""  # "fast_sync_read" or "sync_read"


@dataclass
class BusStats:
    """Transaction counters since the bus was opened."""

    transactions: int = 0
    retries: int = 0  # failed attempts that were retried
    errors: int = 0  # transactions that failed after all retries
    by_kind: Counter[str] = field(default_factory=Counter)  # "rx_timeout", "rx_corrupt", ...
    last_error: str = ""
    fast_read_fallbacks: int = 0

    def as_dict(self) -> dict[str, object]:
        return {
            "transactions": self.transactions, "retries": self.retries, "errors": self.errors,
            "by_kind": dict(self.by_kind), "last_error": self.last_error,
            "fast_read_fallbacks": self.fast_read_fallbacks,
        }


class ServoBus(ABC):
    """A half-duplex chain of position servos."""

    port: str
    stats: BusStats

    @abstractmethod
    def open(self) -> None:
        """Open the port exclusively (:class:`~hw.dynamixel.portlock.PortBusyError` if held)."""

    @abstractmethod
    def close(self) -> None:
        """Close the port (idempotent)."""

    @property
    @abstractmethod
    def is_open(self) -> bool:
        """Whether the port is open."""

    @abstractmethod
    def ping(self, servo_id: int) -> int | None:
        """The servo's model number, or None if it does not answer."""

    @abstractmethod
    def scan(self, ids: Iterable[int] | None = None) -> dict[int, int]:
        """IDs that answer -> model numbers (``ids`` None: the whole bus)."""

    @abstractmethod
    def read(self, servo_id: int, address: tuple[int, int]) -> int | None:
        """One register (``(address, size)``), unsigned; None on failure."""

    @abstractmethod
    def write(self, servo_id: int, address: tuple[int, int], value: int) -> bool:
        """One register, acknowledged; False on failure (after retries)."""

    @abstractmethod
    def configure(self, spec: ServoSpec) -> None:
        """Torque off, then EEPROM: return delay 0, position mode, position limits, velocity
        limit; then the profile velocity/acceleration. :class:`BusError` on failure."""

    def bring_up(self, specs: Sequence[ServoSpec]) -> dict[int, int]:
        """Bring up several servos at once, as :meth:`configure` (but torque off only where the
        EEPROM must be written), then the goal at the present position (clipped into the
        limits) and torque on, each step checked by reading it back.
        Returns {id: present position} of the servos brought up; the others are left for the
        one-by-one path (:meth:`configure` ...), which says what is wrong with them. This
        default brings up none."""
        return {}

    @abstractmethod
    def set_torque(self, ids: Iterable[int], on: bool) -> list[int]:
        """Torque on/off; returns the IDs that failed."""

    @abstractmethod
    def write_goals(self, goals: Mapping[int, int]) -> bool:
        """Goal positions of several servos in one sync write (no reply); False on failure."""

    @abstractmethod
    def read_positions(self, ids: Iterable[int]) -> dict[int, int]:
        """Present positions of the servos that answered."""

    @abstractmethod
    def read_telemetry(self, ids: Iterable[int]) -> Telemetry:
        """Position, load, voltage, temperature and hardware error of ``ids``."""

    @abstractmethod
    def reboot(self, servo_id: int) -> bool:
        """Reboot one servo (clears a latched hardware error; torque comes back off)."""

    @abstractmethod
    def set_bus_watchdog(self, ids: Iterable[int], ms: int) -> list[int]:
        """Arm (``ms`` > 0) or disarm (0) the servos' bus watchdog; returns the IDs that failed.
        Writing 0 also clears an expired watchdog (goal writes are refused until then)."""

    @abstractmethod
    def broadcast_watchdog(self, ms: int) -> bool:
        """Disarm and re-arm the bus watchdog of every servo at once (two broadcast writes,
        no replies): recovers servos whose watchdog expired during a stall of the loop."""
