"""The bus emulator: routes instruction packets to the emulated servos and builds their replies.

No I/O here: :meth:`FakeBus.handle` takes a parsed packet and returns the replies in wire order,
each with the replying servo's Return Delay; the server (``cli.py``) times and writes them. That
keeps the protocol logic testable without a pty.

Rules (hardware.md, e-manual):

- Broadcast (0xFE) WRITE / REG WRITE / ACTION / REBOOT / FACTORY RESET / CLEAR / SYNC WRITE /
  BULK WRITE get no status. PING, SYNC READ and BULK READ get one status per servo, in ID order
  for a ping and in the order listed for the others. FAST SYNC READ / FAST BULK READ get one
  packet (ID 0xFE) of ``[ERR, ID, data, CRC]`` blocks, not stuffed.
- Status Return Level (68): 0 answers pings only, 1 also reads, 2 everything.
- A unicast packet with a bad CRC answers CRC error (3); an unknown instruction answers
  instruction error (2); params of the wrong size answer data length error (5).
- Decisions: a servo that is silent in the middle of a fast sync/bulk read chain (absent,
  dropped, rebooting) ends the chain there (the next servo waits for it), so the controller
  gets a truncated packet. Servos after a silent one in a plain sync/bulk read still answer.
  Two servos sharing an ID both answer: the collision reaches the controller as one packet with
  a bad CRC. A status to a write that changes the ID or the Status Return Level follows the
  old ID and old level (the write is confirmed the way it was asked for).
- A servo's bus-watchdog interval restarts on every valid packet addressed to it (its ID,
  broadcast, or listed in a sync/bulk instruction).
"""

from __future__ import annotations

import random
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from hw.fakebus import control_table as ct
from hw.fakebus import protocol2 as p2
from hw.fakebus.config import FakeBusConfig
from hw.fakebus.servo import Servo

_READS = {p2.INST_READ, p2.INST_SYNC_READ, p2.INST_FAST_SYNC_READ, p2.INST_BULK_READ,
          p2.INST_FAST_BULK_READ}


@dataclass(slots=True)
class Reply:
    """Bytes one servo (or a fast-read chain) puts on the wire, after ``delay`` s of return delay."""

    data: bytes
    delay: float
    dxl_id: int


@dataclass(slots=True)
class Transaction:
    """What :meth:`FakeBus.handle` did with one packet (for the transaction log)."""

    inst: str
    dxl_id: int
    crc_ok: bool
    replies: list[int] = field(default_factory=list)
    errors: dict[int, int] = field(default_factory=dict)
    dropped: list[int] = field(default_factory=list)
    corrupted: list[int] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"inst": self.inst, "id": self.dxl_id, "crc_ok": self.crc_ok, "replies": self.replies,
                "errors": self.errors, "dropped": self.dropped, "corrupted": self.corrupted}


class FakeBus:
    """N emulated servos on one bus, with fault injection from a seeded generator."""

    def __init__(self, cfg: FakeBusConfig, now: float, rng: random.Random | None = None) -> None:
        cfg.validate()
        self.cfg = cfg
        self.rng = rng if rng is not None else random.Random(cfg.seed)
        baud_index = ct.BAUD_INDEX[cfg.baud]
        absent = set(cfg.fault.absent_ids)
        self.servos: list[Servo] = [Servo(s, baud_index, now) for s in cfg.servos if s.dxl_id not in absent]
        for s in self.servos:
            if s.cfg.dxl_id in cfg.fault.voltage:
                s.voltage_override = cfg.fault.voltage[s.cfg.dxl_id]
        self.t0 = now
        # (time, servo ID, action) one-shot fault events
        self._events: list[tuple[float, int, Callable[[Servo], None]]] = []
        for sid, after in cfg.fault.overheat.items():
            self._events.append((now + after, sid, Servo.inject_heat))
        for sid, after in cfg.fault.overload.items():
            self._events.append((now + after, sid, Servo.inject_overload))
        self._events.sort(key=lambda e: e[0])

    # -- helpers -------------------------------------------------------------------------------
    def servo(self, dxl_id: int) -> Servo | None:
        """The (first) servo currently at ``dxl_id``."""
        for s in self.servos:
            if s.dxl_id == dxl_id:
                return s
        return None

    def fire_events(self, now: float) -> None:
        """Fire the fault events that are due."""
        while self._events and self._events[0][0] <= now:
            t, sid, fn = self._events.pop(0)
            s = self.servo(sid)
            if s is not None:
                s.tick(t)
                fn(s)

    def tick(self, now: float) -> None:
        """Fire due fault events and advance every servo (servos also advance lazily)."""
        self.fire_events(now)
        for s in self.servos:
            s.tick(now)

    def _hears(self, s: Servo, now: float, client_baud: int | None) -> bool:
        if self.cfg.fault.wrong_baud or not s.alive(now):
            return False
        return not (self.cfg.check_baud and client_baud is not None and client_baud != s.baud)

    def _listeners(self, now: float, client_baud: int | None) -> list[Servo]:
        return [s for s in self.servos if self._hears(s, now, client_baud)]

    @staticmethod
    def _wants_reply(s: Servo, inst: int) -> bool:
        level = s.status_return_level
        if inst == p2.INST_PING:
            return True
        if inst in _READS:
            return level >= 1
        return level >= 2

    def _status(self, tx: Transaction, s: Servo, dxl_id: int, err: int, params: bytes = b"") -> Reply | None:
        """One servo's status packet through the fault filters (None if dropped)."""
        if err:
            tx.errors[dxl_id] = err
        if self.cfg.fault.drop_rate and self.rng.random() < self.cfg.fault.drop_rate:
            tx.dropped.append(dxl_id)
            return None
        pkt = p2.build_status(dxl_id, s.error_byte(err), params)
        if self.cfg.fault.crc_rate and self.rng.random() < self.cfg.fault.crc_rate:
            pkt = _corrupt_crc(pkt)
            tx.corrupted.append(dxl_id)
        tx.replies.append(dxl_id)
        return Reply(pkt, s.return_delay, dxl_id)

    # -- dispatch ------------------------------------------------------------------------------
    def handle(self, pkt: p2.Packet, now: float, client_baud: int | None = None) -> tuple[list[Reply], Transaction]:
        """Process one instruction packet; return the replies in wire order and a log record."""
        tx = Transaction(pkt.name, pkt.dxl_id, pkt.crc_ok)
        if pkt.inst == p2.INST_STATUS:
            return [], tx  # another device's status (or our own echo): not for us
        self.fire_events(now)
        listeners = self._listeners(now, client_baud)
        if not pkt.crc_ok:
            replies: list[Reply] = []
            if pkt.dxl_id != p2.BROADCAST_ID:
                for s in listeners:
                    if s.dxl_id == pkt.dxl_id and self._wants_reply(s, pkt.inst):
                        r = self._status(tx, s, s.dxl_id, p2.ERR_CRC)
                        if r:
                            replies.append(r)
            return _collide(replies), tx
        handler = _HANDLERS.get(pkt.inst)
        if handler is None:
            replies = []
            if pkt.dxl_id != p2.BROADCAST_ID:
                for s in listeners:
                    if s.dxl_id == pkt.dxl_id:
                        s.touch(now)
                        if self._wants_reply(s, pkt.inst):
                            r = self._status(tx, s, s.dxl_id, p2.ERR_INSTRUCTION)
                            if r:
                                replies.append(r)
            return _collide(replies), tx
        return handler(self, pkt, listeners, now, tx), tx

    def _targets(self, pkt: p2.Packet, listeners: list[Servo], now: float) -> list[Servo]:
        if pkt.dxl_id == p2.BROADCAST_ID:
            targets = sorted(listeners, key=lambda s: s.dxl_id)
        else:
            targets = [s for s in listeners if s.dxl_id == pkt.dxl_id]
        for s in targets:
            s.touch(now)
        return targets

    def _simple(self, pkt: p2.Packet, listeners: list[Servo], now: float, tx: Transaction,
                op: Callable[[Servo], tuple[int, bytes, Callable[[], None] | None]]) -> list[Reply]:
        """Unicast/broadcast instructions with one status per addressed servo (none if broadcast).

        ``op`` returns ``(error, params, after)``; ``after`` runs once the status is built (a
        reboot must answer first with the state it had).
        """
        replies: list[Reply] = []
        afters: list[Callable[[], None]] = []
        for s in self._targets(pkt, listeners, now):
            # the status follows the ID and Status Return Level the instruction arrived with
            old_id, wants = s.dxl_id, self._wants_reply(s, pkt.inst)
            err, params, after = op(s)
            if after is not None:
                afters.append(after)
            if pkt.dxl_id != p2.BROADCAST_ID and wants:
                r = self._status(tx, s, old_id, err, params)
                if r:
                    replies.append(r)
        for a in afters:
            a()
        return _collide(replies)

    def _ping(self, pkt: p2.Packet, listeners: list[Servo], now: float, tx: Transaction) -> list[Reply]:
        replies = []
        for s in self._targets(pkt, listeners, now):
            model = s.table.get(ct.MODEL_NUMBER)
            r = self._status(tx, s, s.dxl_id, 0, bytes([model & 0xFF, model >> 8, s.table.get(ct.FIRMWARE)]))
            if r:
                replies.append(r)
        return replies if pkt.dxl_id == p2.BROADCAST_ID else _collide(replies)

    def _read(self, pkt: p2.Packet, listeners: list[Servo], now: float, tx: Transaction) -> list[Reply]:
        if pkt.dxl_id == p2.BROADCAST_ID:
            return []  # a broadcast read is meaningless; real servos ignore it

        def op(s: Servo) -> tuple[int, bytes, None]:
            if len(pkt.params) != 4:
                return p2.ERR_DATA_LENGTH, b"", None
            addr, length = _u16(pkt.params, 0), _u16(pkt.params, 2)
            err, data = s.read(addr, length, now)
            return err, data, None

        return self._simple(pkt, listeners, now, tx, op)

    def _write(self, pkt: p2.Packet, listeners: list[Servo], now: float, tx: Transaction) -> list[Reply]:
        reg = pkt.inst == p2.INST_REG_WRITE

        def op(s: Servo) -> tuple[int, bytes, None]:
            if len(pkt.params) < 3:
                return p2.ERR_DATA_LENGTH, b"", None
            addr, data = _u16(pkt.params, 0), pkt.params[2:]
            err = s.reg_write(addr, data, now) if reg else s.write(addr, data, now)
            return err, b"", None

        return self._simple(pkt, listeners, now, tx, op)

    def _action(self, pkt: p2.Packet, listeners: list[Servo], now: float, tx: Transaction) -> list[Reply]:
        return self._simple(pkt, listeners, now, tx, lambda s: (s.action(now), b"", None))

    def _reboot(self, pkt: p2.Packet, listeners: list[Servo], now: float, tx: Transaction) -> list[Reply]:
        rt = self.cfg.reboot_time
        return self._simple(pkt, listeners, now, tx, lambda s: (0, b"", lambda: s.reboot(now, rt)))

    def _factory_reset(self, pkt: p2.Packet, listeners: list[Servo], now: float, tx: Transaction) -> list[Reply]:
        rt = self.cfg.reboot_time

        def op(s: Servo) -> tuple[int, bytes, Callable[[], None] | None]:
            if len(pkt.params) != 1:
                return p2.ERR_DATA_LENGTH, b"", None
            option = pkt.params[0]
            if option not in (0x01, 0x02, 0xFF):
                return p2.ERR_DATA_RANGE, b"", None
            if s.torque_on:
                return p2.ERR_ACCESS, b"", None
            def reset() -> None:
                s.factory_reset(option, now, rt)

            return 0, b"", reset

        return self._simple(pkt, listeners, now, tx, op)

    def _clear(self, pkt: p2.Packet, listeners: list[Servo], now: float, tx: Transaction) -> list[Reply]:
        def op(s: Servo) -> tuple[int, bytes, None]:
            if len(pkt.params) != 5:
                return p2.ERR_DATA_LENGTH, b"", None
            if pkt.params != bytes([0x01, 0x44, 0x58, 0x4C, 0x22]):
                return p2.ERR_DATA_RANGE, b"", None
            return s.clear_multi_turn(now), b"", None

        return self._simple(pkt, listeners, now, tx, op)

    def _by_id(self, listeners: list[Servo], dxl_id: int) -> list[Servo]:
        return [s for s in listeners if s.dxl_id == dxl_id]

    def _sync_read(self, pkt: p2.Packet, listeners: list[Servo], now: float, tx: Transaction) -> list[Reply]:
        if pkt.dxl_id != p2.BROADCAST_ID or len(pkt.params) < 5:
            return []
        addr, length = _u16(pkt.params, 0), _u16(pkt.params, 2)
        requests = [(i, addr, length) for i in pkt.params[4:]]
        return self._group_read(requests, listeners, now, tx, fast=pkt.inst == p2.INST_FAST_SYNC_READ)

    def _bulk_read(self, pkt: p2.Packet, listeners: list[Servo], now: float, tx: Transaction) -> list[Reply]:
        if pkt.dxl_id != p2.BROADCAST_ID or not pkt.params or len(pkt.params) % 5:
            return []
        ps = pkt.params
        requests = [(ps[k], _u16(ps, k + 1), _u16(ps, k + 3)) for k in range(0, len(ps), 5)]
        return self._group_read(requests, listeners, now, tx, fast=pkt.inst == p2.INST_FAST_BULK_READ)

    def _group_read(self, requests: list[tuple[int, int, int]], listeners: list[Servo], now: float,
                    tx: Transaction, fast: bool) -> list[Reply]:
        replies: list[Reply] = []
        blocks: list[tuple[int, int, bytes]] = []
        first_delay: float | None = None
        corrupt = False
        for dxl_id, addr, length in requests:
            group = self._by_id(listeners, dxl_id)
            for s in group:
                s.touch(now)
            answering = [s for s in group if self._wants_reply(s, p2.INST_SYNC_READ)]
            if not fast:
                rs = []
                for s in answering:
                    err, data = s.read(addr, length, now)
                    r = self._status(tx, s, dxl_id, err, data)
                    if r:
                        rs.append(r)
                replies.extend(_collide(rs))
                continue
            # fast: the chain breaks at the first silent servo
            if not answering:
                break
            s = answering[0]
            if self.cfg.fault.drop_rate and self.rng.random() < self.cfg.fault.drop_rate:
                tx.dropped.append(dxl_id)
                break
            err, data = s.read(addr, length, now)
            if err:
                tx.errors[dxl_id] = err
                data = bytes(length)
            if len(answering) > 1 or (self.cfg.fault.crc_rate and self.rng.random() < self.cfg.fault.crc_rate):
                corrupt = True
                tx.corrupted.append(dxl_id)
            blocks.append((s.error_byte(err), dxl_id, data))
            tx.replies.append(dxl_id)
            if first_delay is None:
                first_delay = s.return_delay
        if fast:
            if not blocks:
                return []
            pkt = p2.build_fast_status(blocks)
            if corrupt:
                pkt = _corrupt_crc(pkt)
            if len(blocks) < len(requests):
                # truncated chain: the header's LEN promises every block; cut the packet CRC too
                pkt = pkt[:-2]
            return [Reply(pkt, first_delay or 0.0, p2.BROADCAST_ID)]
        return replies

    def _sync_write(self, pkt: p2.Packet, listeners: list[Servo], now: float, tx: Transaction) -> list[Reply]:
        if pkt.dxl_id != p2.BROADCAST_ID or len(pkt.params) < 4:
            return []
        addr, length = _u16(pkt.params, 0), _u16(pkt.params, 2)
        body = pkt.params[4:]
        if length == 0 or len(body) % (length + 1):
            return []
        for k in range(0, len(body), length + 1):
            dxl_id, data = body[k], body[k + 1: k + 1 + length]
            for s in self._by_id(listeners, dxl_id):
                s.touch(now)
                err = s.write(addr, data, now)
                if err:
                    tx.errors[dxl_id] = err
        return []

    def _bulk_write(self, pkt: p2.Packet, listeners: list[Servo], now: float, tx: Transaction) -> list[Reply]:
        if pkt.dxl_id != p2.BROADCAST_ID:
            return []
        ps, k = pkt.params, 0
        while k + 5 <= len(ps):
            dxl_id, addr, length = ps[k], _u16(ps, k + 1), _u16(ps, k + 3)
            data = ps[k + 5: k + 5 + length]
            k += 5 + length
            if len(data) != length:
                break
            for s in self._by_id(listeners, dxl_id):
                s.touch(now)
                err = s.write(addr, data, now)
                if err:
                    tx.errors[dxl_id] = err
        return []


def _u16(b: bytes, i: int) -> int:
    return b[i] | (b[i + 1] << 8)


def _corrupt_crc(pkt: bytes) -> bytes:
    """Flip bits of the CRC (never yields the right one)."""
    return pkt[:-2] + bytes([pkt[-2] ^ 0x5A, pkt[-1] ^ 0x01])


def _collide(replies: list[Reply]) -> list[Reply]:
    """Two servos answering the same unicast instruction: one garbled packet reaches the host."""
    if len(replies) <= 1:
        return replies
    return [Reply(_corrupt_crc(replies[0].data), replies[0].delay, replies[0].dxl_id)]


_HANDLERS: dict[int, Callable[[FakeBus, p2.Packet, list[Servo], float, Transaction], list[Reply]]] = {
    p2.INST_PING: FakeBus._ping,
    p2.INST_READ: FakeBus._read,
    p2.INST_WRITE: FakeBus._write,
    p2.INST_REG_WRITE: FakeBus._write,
    p2.INST_ACTION: FakeBus._action,
    p2.INST_REBOOT: FakeBus._reboot,
    p2.INST_FACTORY_RESET: FakeBus._factory_reset,
    p2.INST_CLEAR: FakeBus._clear,
    p2.INST_SYNC_READ: FakeBus._sync_read,
    p2.INST_FAST_SYNC_READ: FakeBus._sync_read,
    p2.INST_BULK_READ: FakeBus._bulk_read,
    p2.INST_FAST_BULK_READ: FakeBus._bulk_read,
    p2.INST_SYNC_WRITE: FakeBus._sync_write,
    p2.INST_BULK_WRITE: FakeBus._bulk_write,
}
