"""Dynamixel Protocol 2.0 packet codec: CRC-16, byte stuffing, packet builders and a stream parser.

Packet layout (hardware.md): ``FF FF FD 00 | ID | LEN_L LEN_H | INST | params | CRC_L CRC_H`` with
``LEN = len(stuffed params) + 3``. Status packets use ``INST = 0x55`` and start their params with
the ERR byte. The CRC (poly 0x8005, init 0, MSB first, no reflection, no final XOR) covers every
byte from the header to the end of the stuffed params.

Pure functions and a pure parser class: no I/O, no clocks, so this module is also usable by an
adapter or a protocol sniffer.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

HEADER: Final = b"\xff\xff\xfd\x00"
BROADCAST_ID: Final = 0xFE
MAX_ID: Final = 0xFC

INST_PING: Final = 0x01
INST_READ: Final = 0x02
INST_WRITE: Final = 0x03
INST_REG_WRITE: Final = 0x04
INST_ACTION: Final = 0x05
INST_FACTORY_RESET: Final = 0x06
INST_REBOOT: Final = 0x08
INST_CLEAR: Final = 0x10
INST_STATUS: Final = 0x55
INST_SYNC_READ: Final = 0x82
INST_SYNC_WRITE: Final = 0x83
INST_FAST_SYNC_READ: Final = 0x8A
INST_BULK_READ: Final = 0x92
INST_BULK_WRITE: Final = 0x93
INST_FAST_BULK_READ: Final = 0x9A

INSTRUCTION_NAMES: Final = {
    INST_PING: "ping", INST_READ: "read", INST_WRITE: "write", INST_REG_WRITE: "reg_write",
    INST_ACTION: "action", INST_FACTORY_RESET: "factory_reset", INST_REBOOT: "reboot",
    INST_CLEAR: "clear", INST_STATUS: "status", INST_SYNC_READ: "sync_read",
    INST_SYNC_WRITE: "sync_write", INST_FAST_SYNC_READ: "fast_sync_read",
    INST_BULK_READ: "bulk_read", INST_BULK_WRITE: "bulk_write",
    INST_FAST_BULK_READ: "fast_bulk_read",
}

# ERR byte: bit 7 is the alert flag, the low 7 bits one of these numbers.
ERR_NONE: Final = 0
ERR_RESULT_FAIL: Final = 1
ERR_INSTRUCTION: Final = 2
ERR_CRC: Final = 3
ERR_DATA_RANGE: Final = 4
ERR_DATA_LENGTH: Final = 5
ERR_DATA_LIMIT: Final = 6
ERR_ACCESS: Final = 7
ERR_ALERT: Final = 0x80

#: The longest LEN the parser accepts; longer ones are treated as a corrupt header (the SDK's own
#: buffers are 1 KiB, and no X-series instruction needs more).
MAX_LENGTH: Final = 1024


def _make_crc_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE: Final = _make_crc_table()


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-16/BUYPASS (poly 0x8005, MSB first) of ``data``, continuing from ``crc``."""
    table = _CRC_TABLE
    for b in data:
        crc = ((crc << 8) ^ table[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(payload: bytes | bytearray) -> bytes:
    """Byte-stuff INST+params: after every ``FF FF FD`` inside the payload insert an extra ``FD``.

    Decision: the pattern is searched only within the payload (INST onwards). The SDK also looks
    back into LEN_L/LEN_H, but LEN never reaches 0xFFxx, so the two agree on every legal packet.
    """
    out = bytearray()
    for b in payload:
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-2] == 0xFF and out[-3] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(payload: bytes | bytearray) -> bytes:
    """Undo :func:`stuff`: drop the ``FD`` that follows each ``FF FF FD``."""
    out = bytearray()
    i, n = 0, len(payload)
    while i < n:
        b = payload[i]
        out.append(b)
        if (b == 0xFD and len(out) >= 3 and out[-2] == 0xFF and out[-3] == 0xFF
                and i + 1 < n and payload[i + 1] == 0xFD):
            i += 1  # skip the stuffing byte
        i += 1
    return bytes(out)


def build_packet(dxl_id: int, inst: int, params: bytes | bytearray = b"", *, do_stuff: bool = True) -> bytes:
    """A complete packet (header, ID, LEN, stuffed INST+params, CRC)."""
    body = bytes([inst]) + bytes(params)
    if do_stuff:
        body = stuff(body)
    length = len(body) + 2
    pkt = bytearray(HEADER)
    pkt += bytes([dxl_id & 0xFF, length & 0xFF, (length >> 8) & 0xFF])
    pkt += body
    crc = crc16(pkt)
    pkt += bytes([crc & 0xFF, crc >> 8])
    return bytes(pkt)


def build_instruction(dxl_id: int, inst: int, params: bytes | bytearray = b"") -> bytes:
    """An instruction packet, as a controller would send it."""
    return build_packet(dxl_id, inst, params)


def build_status(dxl_id: int, error: int, params: bytes | bytearray = b"") -> bytes:
    """A status packet (``INST 0x55``, ERR byte first in the params), stuffed."""
    return build_packet(dxl_id, INST_STATUS, bytes([error & 0xFF]) + bytes(params))


def build_fast_status(blocks: list[tuple[int, int, bytes]]) -> bytes:
    """The single reply to a fast sync/bulk read: ``[ERR, ID, data, CRC]`` per servo, unstuffed.

    The header has ID 0xFE and LEN covering every block; the last block's CRC is the packet CRC.
    Decision: each intermediate block's CRC is the running CRC of the packet up to the end of
    that block's data, which is how the servos chain their answers on the wire (each continues
    the previous one's CRC). The SDK checks only the final one.
    """
    length = 1 + sum(4 + len(data) for _, _, data in blocks)
    pkt = bytearray(HEADER)
    pkt += bytes([BROADCAST_ID, length & 0xFF, (length >> 8) & 0xFF, INST_STATUS])
    for err, dxl_id, data in blocks:
        pkt += bytes([err & 0xFF, dxl_id & 0xFF]) + data
        crc = crc16(pkt)
        pkt += bytes([crc & 0xFF, crc >> 8])
    return bytes(pkt)


@dataclass(frozen=True, slots=True)
class Packet:
    """One parsed packet. ``params`` are unstuffed; for a status packet ``params[0]`` is ERR."""

    dxl_id: int
    inst: int
    params: bytes
    crc_ok: bool = True

    @property
    def name(self) -> str:
        """The instruction's name (``"0x??"`` if unknown)."""
        return INSTRUCTION_NAMES.get(self.inst, f"0x{self.inst:02x}")


class PacketParser:
    """Incremental parser of a byte stream into :class:`Packet` objects.

    Robust against garbage, split reads and corrupt headers: it hunts for ``FF FF FD 00`` (not
    followed by the stuffing ``FD``), rejects impossible lengths, and on a CRC mismatch yields the
    packet with ``crc_ok=False`` but advances by one byte only, so a valid packet swallowed by a
    corrupt LEN is found again. :meth:`expire` drops a stalled partial packet the same way.
    """

    def __init__(self, max_length: int = MAX_LENGTH) -> None:
        self._buf = bytearray()
        self._max_length = max_length

    @property
    def pending(self) -> int:
        """Bytes held, waiting for the rest of a packet."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray) -> list[Packet]:
        """Add bytes; return every packet completed by them (CRC failures included, flagged)."""
        self._buf += data
        out: list[Packet] = []
        buf = self._buf
        while True:
            start = buf.find(b"\xff\xff\xfd")
            if start < 0:
                # keep a possible header prefix (FF or FF FF) at the end
                keep = 2 if buf.endswith(b"\xff\xff") else (1 if buf.endswith(b"\xff") else 0)
                del buf[: len(buf) - keep]
                break
            if start:
                del buf[:start]
            if len(buf) < 4:
                break
            if buf[3] != 0x00:  # reserved byte must be 0 (FF FF FD FD is stuffing, not a header)
                del buf[:1]
                continue
            if len(buf) < 7:
                break
            length = buf[5] | (buf[6] << 8)
            if length < 3 or length > self._max_length:
                del buf[:1]
                continue
            total = 7 + length
            if len(buf) < total:
                break
            raw = bytes(buf[:total])
            crc = raw[-2] | (raw[-1] << 8)
            body = unstuff(raw[7:-2])
            if crc16(raw[:-2]) == crc:
                out.append(Packet(raw[4], body[0], body[1:], True))
                del buf[:total]
            else:
                out.append(Packet(raw[4], body[0] if body else 0, body[1:], False))
                del buf[:1]
        return out

    def expire(self) -> list[Packet]:
        """Give up on the partial packet at the head (an inter-byte timeout); rescan the rest."""
        if not self._buf:
            return []
        del self._buf[:1]
        return self.feed(b"")

    def clear(self) -> None:
        """Drop everything held."""
        self._buf.clear()
