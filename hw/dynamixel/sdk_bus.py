"""The Dynamixel implementation of :class:`~hw.dynamixel.bus.ServoBus` on ``dynamixel-sdk``.

The SDK is imported lazily (only when a bus is opened), so nothing else in the stack needs it.
What this adapter adds to the SDK, and why:

- **Exclusive port**: the SDK opens with plain ``serial.Serial``; we pass ``exclusive=True``
  (pyserial's ``flock``) and set ``TIOCEXCL``, and a second process fails naming the holder.
- **Waiting replies sleep**: the SDK polls a non-blocking port in a loop until a reply is
  complete or times out, a spinning core per read; here a read with nothing waiting sleeps on
  the port until a byte arrives or the packet timeout is up.
- **Monotonic packet timeouts**: the SDK times packets on ``time.time()``, which jumps when the
  wall clock is set; we use ``time.monotonic``. The latency term (the SDK's global
  ``LATENCY_TIMER``) is per port here (``latency_timer_ms``).
- **Retries, and no stuck port**: after an interrupted transaction the SDK answers "Port is in
  use!" forever unless ``is_using`` is cleared; every failed attempt clears it, drops stale
  input, and is retried ``retries`` times, then counted and reported, never raised.
- **Group reads that keep partial results**: the SDK's ``GroupSyncRead`` fails the whole read
  when one servo is silent, and its reading of the servo after a silent one can swallow that
  servo's reply; we collect status packets by ID, so one absent servo costs only its own data.
  The fast sync read is tried first (one reply packet); on failure the same call falls back to
  a sync read, or, for a control loop's telemetry (``telemetry_defers_fallback``), the next
  call does, so that no call waits more than one packet timeout. The per-servo ERR byte (alert bit = latched hardware error) is kept, which the
  SDK's group classes discard.
- **Bring-up in group packets** (:meth:`DynamixelBus.bring_up`): configuring a puppet one
  servo at a time takes about twenty round trips per servo; sync writes, each read back in one
  group read, take seven in all. A service restarted in a show drives its puppet sooner.
- **Packets that fit**: the SDK refuses packets over 1024 bytes, so a group read or write for a
  big puppet goes in several packets instead of failing every time.
"""

from __future__ import annotations

import contextlib
import logging
import math
import select
import termios
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from typing import Any, Self

from hw.dynamixel.bus import (
    ACCEL_UNIT_TPS2,
    ADDR_BUS_WATCHDOG,
    ADDR_GOAL_POSITION,
    ADDR_HW_ERROR,
    ADDR_MAX_POSITION,
    ADDR_MIN_POSITION,
    ADDR_MODEL,
    ADDR_OPERATING_MODE,
    ADDR_PRESENT_POSITION,
    ADDR_PROFILE_ACCEL,
    ADDR_PROFILE_VELOCITY,
    ADDR_RETURN_DELAY,
    ADDR_TORQUE_ENABLE,
    ADDR_VELOCITY_LIMIT,
    ERR_ALERT,
    ERR_CODES,
    OPERATING_MODE_POSITION,
    TELEMETRY_LEN,
    TELEMETRY_START,
    VELOCITY_UNIT_TPS,
    BusError,
    BusStats,
    ServoBus,
    ServoReading,
    Telemetry,
)
from hw.dynamixel.portlock import PortBusyError, lock_holder
from hw.dynamixel.puppet_file import ServoSpec, watchdog_units

log = logging.getLogger("hw.dynamixel")

#: What a vanished device or a torn packet raises from inside the SDK (pyserial's
#: SerialException is an OSError; a dead pty raises termios.error from tcflush).
_IO_ERRORS: tuple[type[BaseException], ...] = (OSError, IndexError, TypeError, termios.error)

BROADCAST_ID = 0xFE
#: Staged telemetry: fast sync reads failed this many times in a row while every servo answered
#: the sync read after them means servos without Fast Sync Read; it is then tried once in
#: :data:`FAST_RETRY_EVERY` telemetry reads.
FAST_GIVE_UP = 3
FAST_RETRY_EVERY = 50
_COMM_SUCCESS = 0
#: What one packet may carry for the servos (the SDK refuses packets over 1024 bytes; less
#: header, instruction, address and CRC): group reads and writes are split to fit.
_PACKET_ROOM = 1024 - 24
_COMM_NAMES = {
    -1000: "port_busy", -1001: "tx_fail", -1002: "rx_fail", -2000: "tx_error",
    -3000: "rx_waiting", -3001: "rx_timeout", -3002: "rx_corrupt", -9000: "not_available",
}
# Status packet layout (Protocol 2.0): FF FF FD 00 ID LEN_L LEN_H 55 ERR params.. CRC_L CRC_H
_PKT_ID = 4
_PKT_ERROR = 8
_PKT_PARAM = 9


def _sdk() -> Any:
    try:
        import dynamixel_sdk
    except ModuleNotFoundError as exc:  # pragma: no cover - the dev install has it
        raise BusError(
            "the Dynamixel bus needs the dynamixel-sdk package: pip install 'creature-puppetry[servo]'"
        ) from exc
    return dynamixel_sdk


_PORT_CLASS: type | None = None


def _port_class() -> type:
    """A PortHandler subclass (built on first use, so the SDK import stays lazy)."""
    global _PORT_CLASS
    if _PORT_CLASS is not None:
        return _PORT_CLASS
    sdk = _sdk()
    import serial

    class ExclusivePortHandler(sdk.PortHandler):  # type: ignore[misc, name-defined]
        def __init__(self, port_name: str, latency_timer_ms: float) -> None:
            super().__init__(port_name)
            self.latency_timer_ms = latency_timer_ms

        def setupPort(self, cflag_baud: int) -> bool:
            if self.is_open:  # type: ignore[has-type]
                self.closePort()
            try:
                self.ser = serial.Serial(
                    port=self.port_name, baudrate=self.baudrate, bytesize=serial.EIGHTBITS,
                    timeout=0, exclusive=True,
                )
            except serial.SerialException as exc:
                if "exclusively lock" in str(exc):
                    holder = lock_holder(self.port_name)
                    who = f"held by {holder}" if holder else "held by another process"
                    raise PortBusyError(
                        f"serial port {self.port_name} is in use ({who}); stop that process first "
                        "(two masters on one Dynamixel bus corrupt each other's packets)"
                    ) from None
                raise BusError(f"cannot open serial port {self.port_name}: {exc}") from None
            try:
                import fcntl
                import termios

                fcntl.ioctl(self.ser.fd, termios.TIOCEXCL)
            except OSError:
                pass  # not a tty: the flock still guards every user of this adapter
            self.is_open = True
            self.ser.reset_input_buffer()
            self.tx_time_per_byte = (1000.0 / self.baudrate) * 10.0
            return True

        def readPort(self, length: int) -> bytes:
            # The SDK calls this in a loop until a reply is complete or its packet timeout has
            # passed, and the port reads without blocking: with nothing waiting, that loop
            # spins a core for the whole wait. Sleep on the port instead until a byte arrives
            # or the packet's time is up (the SDK's timeout logic is unchanged). A process that
            # sleeps while it waits for its servos is also one the scheduler wakes on time.
            data: bytes = self.ser.read(length)
            if data or length <= 0:
                return data
            started: float = getattr(self, "packet_start_time", 0.0)
            left_ms = float(getattr(self, "packet_timeout", 0.0)) - (self.getCurrentTime() - started)
            if left_ms > 0:
                try:
                    select.select([self.ser.fd], [], [], left_ms / 1000.0 + 0.0002)
                except (OSError, ValueError, TypeError):
                    return data  # no pollable descriptor: the SDK's own polling
                data = self.ser.read(length)
            return data

        def setPacketTimeout(self, packet_length: int) -> None:
            self.packet_start_time = self.getCurrentTime()
            self.packet_timeout = self.tx_time_per_byte * packet_length + 2.0 * self.latency_timer_ms + 2.0

        def getCurrentTime(self) -> float:
            return time.monotonic_ns() / 1e6

    _PORT_CLASS = ExclusivePortHandler
    return ExclusivePortHandler


def _le(data: Iterable[int], signed: bool = False) -> int:
    b = bytes(data)
    return int.from_bytes(b, "little", signed=signed)


def _le_bytes(v: int, size: int) -> bytes:
    """``v`` as ``size`` little-endian bytes (two's complement for negative values)."""
    return (v & ((1 << (8 * size)) - 1)).to_bytes(size, "little")


def _profile_units(spec: ServoSpec) -> tuple[int, int]:
    """The velocity limit / profile velocity and the profile acceleration, in register units."""
    return (max(1, math.ceil(spec.max_speed_tps / VELOCITY_UNIT_TPS)),
            max(1, math.ceil(spec.max_accel_tps2 / ACCEL_UNIT_TPS2)))


#: The EEPROM items a bring-up sets, and the block read that holds them and torque enable.
_POSITION_LIMITS = (ADDR_MAX_POSITION[0], 8)  # max (48..51), then min (52..55)
_EEPROM_ITEMS = (ADDR_RETURN_DELAY, ADDR_OPERATING_MODE, ADDR_VELOCITY_LIMIT, _POSITION_LIMITS)
_EEPROM_BLOCK = (ADDR_RETURN_DELAY[0], ADDR_TORQUE_ENABLE[0] + 1 - ADDR_RETURN_DELAY[0])


def _eeprom_value(spec: ServoSpec, item: tuple[int, int]) -> bytes:
    if item == ADDR_RETURN_DELAY:
        return _le_bytes(0, 1)
    if item == ADDR_OPERATING_MODE:
        return _le_bytes(OPERATING_MODE_POSITION, 1)
    if item == ADDR_VELOCITY_LIMIT:
        return _le_bytes(_profile_units(spec)[0], 4)
    assert item == _POSITION_LIMITS, item
    return _le_bytes(spec.max_ticks, 4) + _le_bytes(spec.min_ticks, 4)


def _cut(block: bytes, base: int, item: tuple[int, int]) -> bytes:
    return block[item[0] - base: item[0] - base + item[1]]


def _bytes4(v: int) -> list[int]:
    return list(int(v).to_bytes(4, "little", signed=v < 0))


class DynamixelBus(ServoBus):
    """X-series servos on one serial port, Protocol 2.0."""

    def __init__(
        self,
        port: str,
        baud: int = 1_000_000,
        *,
        latency_timer_ms: float = 16.0,
        retries: int = 1,
        fast_read: bool = True,
        telemetry_defers_fallback: bool = False,
    ) -> None:
        self.port = port
        #: Staged telemetry, for a control loop: one telemetry read waits for at most one packet
        #: timeout. Unstaged, a failed fast sync read falls back to a sync read and its retry in
        #: the same call, three packet timeouts (about 100 ms at the FTDI default latency), a
        #: gap between goal writes that the servos' bus watchdog does not survive; a reply that
        #: was merely late (a loaded machine) caused it. Staged, the fallback runs at the next
        #: telemetry read instead of the fast read, and its retry of the servos still missing at
        #: the one after; servos not read in a call are ``Telemetry.pending`` (neither read nor
        #: missed). After a complete sync read the fast read is tried again, unless it has failed
        #: :data:`FAST_GIVE_UP` times in a row with every servo answering the sync read (servos
        #: without Fast Sync Read): then it is tried once in :data:`FAST_RETRY_EVERY` reads.
        #: Position reads are never staged.
        self.telemetry_defers_fallback = telemetry_defers_fallback
        self.deferred_fallbacks = 0
        self._tel_next = "fast"  # the next staged telemetry read: "fast", "sync" or "retry"
        self._tel_retry: list[int] = []  # the servos the "retry" stage reads
        self._tel_sync_only = 0  # sync-only reads left before the fast read is tried again
        self.baud = baud
        self.latency_timer_ms = latency_timer_ms
        self.retries = retries
        self.fast_read = fast_read
        self.stats = BusStats()
        self._port: Any = None
        self._ph: Any = None
        self._fast_failures_in_row = 0

    # -- port ------------------------------------------------------------------------------------

    def open(self) -> None:
        sdk = _sdk()
        port = _port_class()(self.port, self.latency_timer_ms)
        if not port.setBaudRate(self.baud):
            raise BusError(f"{self.port}: baud rate {self.baud} is not supported by the SDK")
        self._port = port
        self._ph = sdk.PacketHandler(2.0)

    def close(self) -> None:
        if self._port is not None and self._port.is_open:
            with contextlib.suppress(Exception):  # closing anyway
                self._port.closePort()
        self._port = None

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._port is not None and self._port.is_open

    def _need(self) -> tuple[Any, Any]:
        if self._port is None:
            raise BusError(f"{self.port}: bus is not open")
        return self._port, self._ph

    # -- transactions ----------------------------------------------------------------------------

    def _fail(self, comm: int, what: str, err: int = 0) -> None:
        kind = _COMM_NAMES.get(comm, f"comm_{comm}") if comm != _COMM_SUCCESS else "status_error"
        self.stats.by_kind[kind] += 1
        detail = kind if comm != _COMM_SUCCESS else ERR_CODES.get(err & 0x7F, f"error 0x{err:02x}")
        self.stats.last_error = f"{what}: {detail}"

    def _recover(self) -> None:
        # An interrupted transaction leaves is_using set and perhaps a late reply on its way:
        # clear both so the next transaction starts clean.
        port = self._port
        if port is None:
            return
        port.is_using = False
        with contextlib.suppress(Exception):  # a broken port shows up in the next transaction
            port.clearPort()

    def _txn(self, what: str, fn: Callable[[], tuple[int, int, Any]], *, check_err: bool = True) -> tuple[bool, int, Any]:
        """Run ``fn() -> (comm_result, err_byte, value)`` with retries; errors counted."""
        self._need()
        comm, err, value = -1001, 0, None
        for attempt in range(self.retries + 1):
            self.stats.transactions += 1
            try:
                comm, err, value = fn()
            except _IO_ERRORS as exc:  # a vanished device, a torn packet
                comm, err, value = -1002, 0, None
                self.stats.last_error = f"{what}: {exc}"
            bad_status = check_err and comm == _COMM_SUCCESS and (err & 0x7F) != 0
            if comm == _COMM_SUCCESS and not bad_status:
                return True, err, value
            self._fail(comm, what, err)
            self._recover()
            if bad_status:
                break  # the servo understood and refused: repeating will not help
            if attempt < self.retries:
                self.stats.retries += 1
        self.stats.errors += 1
        return False, err, value

    def ping(self, servo_id: int) -> int | None:
        _, ph = self._need()
        ok, _, model = self._txn(f"ping {servo_id}", lambda: self._swap(ph.ping(self._port, servo_id)),
                                 check_err=False)
        return int(model) if ok else None

    @staticmethod
    def _swap(r: tuple[Any, int, int]) -> tuple[int, int, Any]:
        value, comm, err = r
        return comm, err, value

    def scan(self, ids: Iterable[int] | None = None) -> dict[int, int]:
        port, ph = self._need()
        if ids is None:
            # One broadcast ping (about 0.8 s) instead of 253 pings that mostly time out.
            self.stats.transactions += 1
            try:
                found, _comm = ph.broadcastPing(port)
            except _IO_ERRORS:
                found, _comm = {}, -1002
            self._recover()
            if found:
                return {int(i): int(v[0]) for i, v in sorted(found.items())}
            ids = range(253)
        out: dict[int, int] = {}
        saved = self.retries
        self.retries = 0  # silence is the common answer in a scan: don't double its cost
        try:
            for i in ids:
                m = self.ping(i)
                if m is not None:
                    out[i] = m
        finally:
            self.retries = saved
        return out

    def read(self, servo_id: int, address: tuple[int, int]) -> int | None:
        port, ph = self._need()
        addr, size = address

        def go() -> tuple[int, int, Any]:
            data, comm, err = ph.readTxRx(port, servo_id, addr, size)
            if comm == _COMM_SUCCESS and len(data) != size:
                return -3002, err, None
            return comm, err, data

        ok, _, data = self._txn(f"read {servo_id}@{addr}", go)
        return _le(data) if ok and data is not None else None

    def write(self, servo_id: int, address: tuple[int, int], value: int) -> bool:
        port, ph = self._need()
        addr, size = address
        fn = {1: ph.write1ByteTxRx, 2: ph.write2ByteTxRx, 4: ph.write4ByteTxRx}[size]
        v = value & ((1 << (8 * size)) - 1)  # two's complement for negative values

        def go() -> tuple[int, int, Any]:
            comm, err = fn(port, servo_id, addr, v)
            return comm, err, None

        ok, _, _ = self._txn(f"write {servo_id}@{addr}={value}", go)
        return ok

    def _must_write(self, spec_id: int, address: tuple[int, int], value: int, name: str) -> None:
        if not self.write(spec_id, address, value):
            raise BusError(f"servo {spec_id}: writing {name} = {value} failed ({self.stats.last_error})")

    def _write_if_changed(self, sid: int, address: tuple[int, int], value: int, name: str) -> None:
        # EEPROM cells wear out: only write what differs.
        if self.read(sid, address) != (value & ((1 << (8 * address[1])) - 1)):
            self._must_write(sid, address, value, name)

    # -- configuration ---------------------------------------------------------------------------

    @contextlib.contextmanager
    def _patient(self, retries: int = 3) -> Iterator[None]:
        """At least ``retries`` retries for what must get through (configuration, torque off)."""
        saved = self.retries
        self.retries = max(saved, retries)
        try:
            yield
        finally:
            self.retries = saved

    def configure(self, spec: ServoSpec) -> None:
        with self._patient():
            self._configure(spec)

    def _configure(self, spec: ServoSpec) -> None:
        sid = spec.id
        model = self.ping(sid)
        if model is None:
            raise BusError(f"servo {sid} ({spec.dof}) does not answer on {self.port} ({self.stats.last_error})")
        if model != spec.model_number:
            raise BusError(
                f"servo {sid} ({spec.dof}) is model {model}, the puppet file says {spec.model} "
                f"({spec.model_number}); check the ID assignment"
            )
        # EEPROM is locked while torque is on.
        self._must_write(sid, ADDR_TORQUE_ENABLE, 0, "torque enable")
        self._write_if_changed(sid, ADDR_RETURN_DELAY, 0, "return delay")
        self._write_if_changed(sid, ADDR_OPERATING_MODE, OPERATING_MODE_POSITION, "operating mode")
        cur_max = self.read(sid, ADDR_MAX_POSITION)
        # Keep min <= max at every step so no intermediate state is refused as a limit error.
        order = [(ADDR_MIN_POSITION, spec.min_ticks, "min position"), (ADDR_MAX_POSITION, spec.max_ticks, "max position")]
        if cur_max is not None and spec.min_ticks > cur_max:
            order.reverse()
        for addr, value, name in order:
            self._write_if_changed(sid, addr, value, name)
        vel_units, acc_units = _profile_units(spec)
        self._write_if_changed(sid, ADDR_VELOCITY_LIMIT, vel_units, "velocity limit")
        # RAM: the servo's own trajectory limits back up the service's rate limiter.
        self._must_write(sid, ADDR_PROFILE_VELOCITY, vel_units, "profile velocity")
        self._must_write(sid, ADDR_PROFILE_ACCEL, acc_units, "profile acceleration")

    # -- bring-up in group packets ---------------------------------------------------------------

    def bring_up(self, specs: Sequence[ServoSpec]) -> dict[int, int]:
        """:meth:`ServoBus.bring_up` in about seven round trips whatever the number of servos,
        where one by one takes about twenty per servo. Each round trip waits for the servos'
        replies (the USB latency timer on real hardware, the scheduler on a loaded machine),
        so a restarted service drives its puppet again sooner. Writes go as sync writes (no
        reply) and each step is read back in one group read before the next; a servo that
        does not read back what was written (or is absent, another model, or has a hardware
        error latched) drops out of the group for the one-by-one path. Torque goes off only on
        servos whose EEPROM must be written."""
        want = {s.id: s for s in specs}
        if not want:
            return {}
        with self._patient():
            return self._bring_up_group(want)

    def _bring_up_group(self, want: dict[int, ServoSpec]) -> dict[int, int]:
        models = self._read_block(sorted(want), *ADDR_MODEL)
        ids = [i for i, d in models.items() if _le(d) == want[i].model_number]
        base, size = _EEPROM_BLOCK
        table = self._read_block(ids, base, size)

        def configured(i: int) -> bool:
            return i in table and all(_eeprom_value(want[i], it) == _cut(table[i], base, it) for it in _EEPROM_ITEMS)

        # EEPROM is locked while torque is on: torque off only where something must be written.
        # A restarted service finds its servos configured and holding (their bus watchdog
        # stopped them, torque on), and they keep holding: no limb sags while it comes up.
        todo = [i for i in ids if i in table and not configured(i)]
        if todo:
            self._sync_write(ADDR_TORQUE_ENABLE, dict.fromkeys(todo, 0))
            table.update(self._read_block(todo, base, size))
            todo = [i for i in todo if table[i][ADDR_TORQUE_ENABLE[0] - base] == 0]
            # EEPROM cells wear out: only what differs is written. The position limits go
            # together (max, then min, adjacent): no intermediate state can be min > max.
            for item in _EEPROM_ITEMS:
                writes = {i: v for i in todo if (v := _eeprom_value(want[i], item)) != _cut(table[i], base, item)}
                if writes:
                    self._sync_write(item, writes)
            for i in todo:
                table.pop(i)  # only what reads back counts
            table.update(self._read_block(todo, base, size))
        ids = [i for i in ids if configured(i)]
        if not ids:
            return {}
        # 0 clears a bus watchdog that expired before (the servo refuses goals until then).
        self._sync_write(ADDR_BUS_WATCHDOG, {i: 0 for i in ids})
        present = self._read_block(ids, *ADDR_PRESENT_POSITION)
        pos = {i: _le(d, signed=True) for i, d in present.items()}
        # Profile acceleration, profile velocity and goal are adjacent (108..119): one write.
        # The goal is where the servo stands, clipped into its limits, as one by one.
        ram: dict[int, bytes] = {}
        for i, p in pos.items():
            vel, acc = _profile_units(want[i])
            goal = min(max(p, want[i].min_ticks), want[i].max_ticks)
            ram[i] = b"".join(_le_bytes(v, 4) for v in (acc, vel, goal))
        self._sync_write((ADDR_PROFILE_ACCEL[0], 12), ram)
        wd, ram_end = ADDR_BUS_WATCHDOG[0], ADDR_GOAL_POSITION[0] + 4
        back = self._read_block(list(ram), wd, ram_end - wd)
        ids = [i for i in ram if i in back and back[i][0] == 0 and back[i][ADDR_PROFILE_ACCEL[0] - wd:] == ram[i]]
        if not ids:
            return {}
        self._sync_write(ADDR_TORQUE_ENABLE, {i: 1 for i in ids})
        on = self._read_block(ids, *ADDR_TORQUE_ENABLE)
        return {i: pos[i] for i in ids if on.get(i) == b"\x01"}

    def _read_block(self, ids: list[int], start: int, length: int) -> dict[int, bytes]:
        """A group read of ``ids``: the data of those that answered without an error (the
        alert bit included: a latched hardware error is for the one-by-one path to report)."""
        got, _ = self._group_read(ids, start, length)
        return {i: d for i, (err, d) in got.items() if err == 0}

    def _sync_write(self, address: tuple[int, int], data: Mapping[int, int | bytes], what: str = "") -> bool:
        """One sync write (no reply) of ``address`` on several servos: an int per servo, or
        exactly ``address``'s size of bytes (``what`` names it in an error)."""
        port, ph = self._need()
        addr, size = address
        items = list(data.items())
        n = max(1, _PACKET_ROOM // (size + 1))  # per servo: ID, the data
        ok = True
        for k in range(0, len(items), n):
            param: list[int] = []
            for sid, v in items[k:k + n]:
                b = v if isinstance(v, bytes) else _le_bytes(v, size)
                assert len(b) == size, (address, sid, b)
                param.append(sid)
                param.extend(b)
            self.stats.transactions += 1
            try:
                comm = ph.syncWriteTxOnly(port, addr, size, param, len(param))
            except _IO_ERRORS:
                comm = -1001
            if comm != _COMM_SUCCESS:
                self._fail(comm, what or f"sync write {addr}")
                self._recover()
                ok = False
        return ok

    def set_torque(self, ids: Iterable[int], on: bool) -> list[int]:
        self._need()
        ids = list(ids)
        if not ids:
            return []
        if not on:
            # Everyone off in one packet first (an E-stop must not wait for acknowledgements),
            # then confirm one by one.
            self._sync_write(ADDR_TORQUE_ENABLE, dict.fromkeys(ids, 0), "sync write torque off")
        with self._patient():
            return [i for i in ids if not self.write(i, ADDR_TORQUE_ENABLE, 1 if on else 0)]

    def write_goals(self, goals: Mapping[int, int]) -> bool:
        port, ph = self._need()
        if not goals:
            return True
        param: list[int] = []
        for sid, g in goals.items():
            param.append(sid)
            param.extend(_bytes4(g))

        def go() -> tuple[int, int, Any]:
            return ph.syncWriteTxOnly(port, 116, 4, param, len(param)), 0, None

        ok, _, _ = self._txn("sync write goals", go)
        return ok

    # -- group reads -----------------------------------------------------------------------------

    def _fast_group_read(self, ids: list[int], start: int, length: int) -> dict[int, tuple[int, bytes]] | None:
        """Every servo of ``ids`` in fast sync reads, or None if one of them failed. One read
        while the reply fits the SDK's packet limit, more for a big puppet: one oversized reply
        would be refused and fall back every time."""
        n = max(1, _PACKET_ROOM // (length + 4))  # per servo: ERR, ID, the data, CRC
        out: dict[int, tuple[int, bytes]] = {}
        for k in range(0, len(ids), n):
            got = self._fast_group_read_one(ids[k:k + n], start, length)
            if got is None:
                return None
            out.update(got)
        return out

    def _fast_group_read_one(self, ids: list[int], start: int, length: int) -> dict[int, tuple[int, bytes]] | None:
        port, ph = self._need()
        n = len(ids)
        self.stats.transactions += 1
        try:
            comm = ph.syncReadTx(port, start, length, list(ids), n, True)
            data: list[int] = []
            if comm == _COMM_SUCCESS:
                data, comm, _ = ph.fastSyncReadRx(port, BROADCAST_ID, (length + 4) * n)
        except _IO_ERRORS as exc:
            comm, data = -1002, []
            self.stats.last_error = f"fast sync read: {exc}"
        if comm != _COMM_SUCCESS or len(data) != (length + 4) * n:
            self._fail(comm if comm != _COMM_SUCCESS else -3002, "fast sync read")
            self._recover()
            return None
        out: dict[int, tuple[int, bytes]] = {}
        want = set(ids)
        for k in range(n):
            block = data[k * (length + 4): (k + 1) * (length + 4)]
            err, sid = block[0], block[1]
            if sid not in want or sid in out:
                self._fail(-3002, f"fast sync read: unexpected id {sid}")
                return None
            out[sid] = (err, bytes(block[2: 2 + length]))
        return out

    def _sync_group_read(self, ids: list[int], start: int, length: int) -> dict[int, tuple[int, bytes]]:
        """Sync read collecting every status packet by its ID (see the module docstring)."""
        port, ph = self._need()
        self.stats.transactions += 1
        out: dict[int, tuple[int, bytes]] = {}
        try:
            comm = ph.syncReadTx(port, start, length, list(ids), len(ids), False)
            if comm != _COMM_SUCCESS:
                self._fail(comm, "sync read")
                self._recover()
                return out
            want = set(ids)
            # One status per servo; a corrupt one is skipped (its bytes are consumed), silence
            # (timeout) ends the read. Bounded: a babbling bus cannot keep us here.
            for _ in range(2 * len(ids) + 2):
                if len(out) == len(want):
                    break
                pkt, comm = ph.rxPacket(port, False)
                if comm != _COMM_SUCCESS:
                    self._fail(comm, f"sync read (missing {sorted(want - set(out))})")
                    if comm == -3002 and not port.isPacketTimeout():
                        continue
                    break
                sid = pkt[_PKT_ID]
                payload = bytes(pkt[_PKT_PARAM: _PKT_PARAM + length])
                if sid in want and len(payload) == length:
                    out[sid] = (pkt[_PKT_ERROR], payload)
        except _IO_ERRORS as exc:
            self.stats.last_error = f"sync read: {exc}"
        finally:
            self._recover()
        return out

    def _group_read(self, ids: list[int], start: int, length: int,
                    defer_fallback: bool = False) -> tuple[dict[int, tuple[int, bytes]], str]:
        if self.fast_read:
            got = self._fast_group_read(ids, start, length)
            if got is not None:
                self._fast_failures_in_row = 0
                return got, "fast_sync_read"
            self.stats.fast_read_fallbacks += 1
            self._fast_failures_in_row += 1
            if self._fast_failures_in_row == 50:
                log.warning("%s: fast sync read failed 50 times in a row (%s); still trying it first",
                            self.port, self.stats.last_error)
            if defer_fallback:
                # Counted as a failed transaction, as before staging: a faulty bus shows in
                # servo.state's bus_errors whether or not the fallback's read then succeeds.
                self.deferred_fallbacks += 1
                self.stats.errors += 1
                return {}, "fast_sync_read"
        got = self._sync_group_read(ids, start, length)
        for _ in range(self.retries):
            missing = [i for i in ids if i not in got]
            if not missing:
                break
            self.stats.retries += 1
            got.update(self._sync_group_read(missing, start, length))
        if len(got) < len(ids):
            self.stats.errors += 1
        return got, "sync_read"

    def read_positions(self, ids: Iterable[int]) -> dict[int, int]:
        ids = list(ids)
        if not ids:
            return {}
        got, _ = self._group_read(ids, *ADDR_PRESENT_POSITION)
        return {sid: _le(data, signed=True) for sid, (_, data) in got.items()}

    def _staged_telemetry(self, ids: list[int]) -> tuple[dict[int, tuple[int, bytes]], str, set[int]]:
        """One stage of a staged telemetry read (see ``telemetry_defers_fallback``): what was
        got, how, and which servos were read at all (the rest are pending)."""
        if self._tel_next == "retry":
            retry = [i for i in ids if i in set(self._tel_retry)]
            self._tel_retry = []
            self._tel_next = "fast" if self._tel_sync_only <= 0 else "sync"
            if retry:
                self.stats.retries += 1
                got = self._sync_group_read(retry, TELEMETRY_START, TELEMETRY_LEN)
                if len(got) < len(retry):
                    self.stats.errors += 1
                    self._tel_next = "sync"  # a servo is gone: a fast read would fail until it is excluded
                return got, "sync_read", set(retry)
        stage = self._tel_next
        if stage == "fast" and self.fast_read:
            got, method = self._group_read(ids, TELEMETRY_START, TELEMETRY_LEN, defer_fallback=True)
            if got or not ids:
                return got, method, set(ids)
            self._tel_next = "sync"  # the fallback, at the next read
            return {}, method, set()
        got = self._sync_group_read(ids, TELEMETRY_START, TELEMETRY_LEN)
        missing = [i for i in ids if i not in got]
        if missing and self.retries > 0:
            self._tel_retry, self._tel_next = missing, "retry"
            return got, "sync_read", set(got)  # the missing ones get their retry first
        if missing:
            self.stats.errors += 1
        if self._tel_sync_only > 0:
            self._tel_sync_only -= 1
        elif not missing and self._fast_failures_in_row >= FAST_GIVE_UP:
            self._tel_sync_only = FAST_RETRY_EVERY - 2  # this read and the fast one are two of them
        self._tel_next = "fast" if self._tel_sync_only <= 0 else "sync"
        return got, "sync_read", set(ids)

    def read_telemetry(self, ids: Iterable[int]) -> Telemetry:
        ids = list(ids)
        tel = Telemetry()
        if not ids:
            return tel
        if self.telemetry_defers_fallback:
            got, tel.method, read = self._staged_telemetry(ids)
        else:
            got, tel.method = self._group_read(ids, TELEMETRY_START, TELEMETRY_LEN)
            read = set(ids)
        o = TELEMETRY_START
        for sid in ids:
            if sid not in read:
                tel.pending.append(sid)
                continue
            if sid not in got:
                tel.missing.append(sid)
                continue
            err, d = got[sid]
            r = ServoReading(
                id=sid,
                load=_le(d[126 - o: 128 - o], signed=True),
                position=_le(d[132 - o: 136 - o], signed=True),
                voltage_dv=_le(d[144 - o: 146 - o]),
                temperature_c=d[146 - o],
                alert=bool(err & ERR_ALERT),
            )
            if r.alert:
                hw = self.read(sid, ADDR_HW_ERROR)
                r.hw_error = hw if hw is not None else -1  # -1: latched but unreadable
            tel.readings[sid] = r
        return tel

    # -- maintenance -----------------------------------------------------------------------------

    def reboot(self, servo_id: int) -> bool:
        port, ph = self._need()
        def txn() -> tuple[int, int, Any]:
            comm, err = ph.reboot(port, servo_id)
            return comm, err, None

        ok, _, _ = self._txn(f"reboot {servo_id}", txn, check_err=False)
        return ok

    def set_bus_watchdog(self, ids: Iterable[int], ms: int) -> list[int]:
        units = watchdog_units(ms)
        ids = list(ids)
        failed = []
        with self._patient():
            if len(ids) > 1:
                # Several at once: two sync writes and one read back, then one by one only for
                # those that did not read back armed.
                self._sync_write(ADDR_BUS_WATCHDOG, dict.fromkeys(ids, 0))
                if units:
                    self._sync_write(ADDR_BUS_WATCHDOG, dict.fromkeys(ids, units))
                back = self._read_block(ids, *ADDR_BUS_WATCHDOG)
                ids = [i for i in ids if back.get(i) != bytes([units])]
            for sid in ids:
                # 0 first: it also clears an expired watchdog (the servo refuses goals until then).
                if not self.write(sid, ADDR_BUS_WATCHDOG, 0) or (units and not self.write(sid, ADDR_BUS_WATCHDOG, units)):
                    failed.append(sid)
        return failed

    def broadcast_watchdog(self, ms: int) -> bool:
        port, ph = self._need()
        ok = True
        for v in (0, watchdog_units(ms)) if ms > 0 else (0,):
            self.stats.transactions += 1
            try:
                comm = ph.write1ByteTxOnly(port, BROADCAST_ID, ADDR_BUS_WATCHDOG[0], v)
            except _IO_ERRORS:
                comm = -1001
            if comm != _COMM_SUCCESS:
                self._fail(comm, "broadcast watchdog")
                self._recover()
                ok = False
        return ok
