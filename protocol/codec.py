"""Encoding and validating decoding of frames.

``encode`` turns a frame into msgpack bytes. :class:`FrameDecoder` turns bytes back into a frame
and never raises on bad input: random bytes, truncated frames, wrong types, NaN/Inf where not
allowed, oversized arrays and frames of the wrong kind for their topic are rejected, counted per
reason, and logged at most once per ``log_interval_s`` per reason so a flood of garbage cannot
flood the log either.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable
from typing import TypeAlias, TypeVar

import msgspec

from protocol import frames as f
from protocol.topics import UnknownTopic, spec

#: Frames larger than this are rejected before decoding (the largest real frame is a few KiB).
MAX_FRAME_BYTES = 256 * 1024

#: First bytes of a msgpack map (fixmap, map 16, map 32). Every frame is a map, so a payload
#: starting with anything else is refused on this byte alone, without decoding (a flood of
#: garbage costs a byte compare a message, not a decode and an exception).
_MAP_FIRST_BYTES = frozenset([*range(0x80, 0x90), 0xDE, 0xDF])
#: The one byte msgpack never uses.
_NEVER_USED = 0xC1

AnyFrame: TypeAlias = (
    f.Skeleton
    | f.DirectPose
    | f.CoupledPose
    | f.CreaturePose
    | f.ClassifierState
    | f.ServoCommand
    | f.ServoState
    | f.EStop
    | f.Heartbeat
    | f.Log
)

F = TypeVar("F", bound=f.Frame)

_encoder = msgspec.msgpack.Encoder()
_any_decoder = msgspec.msgpack.Decoder(AnyFrame)


def encode(frame: f.Frame) -> bytes:
    """msgpack bytes of ``frame`` (a map with a ``kind`` tag)."""
    return _encoder.encode(frame)


def decode_strict(data: bytes, frame_type: type[F] | None = None) -> F | AnyFrame:
    """Decode and validate, raising ``msgspec.DecodeError``/``ValidationError`` on bad input.

    For tools and tests; services use :class:`FrameDecoder`, which counts instead of raising.
    """
    if frame_type is None:
        return _any_decoder.decode(data)
    return msgspec.msgpack.decode(data, type=frame_type)


class FrameDecoder:
    """Validating decoder with rejection counters and rate-limited logging.

    ``decode(topic, data)`` returns the frame, or ``None`` if it was rejected. Counters are in
    ``rejected`` (total) and ``reasons`` (per reason).
    """

    def __init__(
        self,
        logger: logging.Logger | None = None,
        log_interval_s: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._log = logger or logging.getLogger("protocol.codec")
        self._interval = log_interval_s
        self._clock = clock
        self._last_log: dict[str, float] = {}
        self._suppressed: Counter[str] = Counter()
        self._decoders: dict[type[f.Frame], msgspec.msgpack.Decoder] = {}
        self.reasons: Counter[str] = Counter()
        self.rejected = 0
        self.accepted = 0
        #: Of ``rejected``, how many were refused by :meth:`screen` (size or first byte) without
        #: reaching the msgpack decoder.
        self.screened = 0

    def _decoder_for(self, frame_type: type[f.Frame]) -> msgspec.msgpack.Decoder:
        dec = self._decoders.get(frame_type)
        if dec is None:
            dec = msgspec.msgpack.Decoder(frame_type)
            self._decoders[frame_type] = dec
        return dec

    def reject(self, reason: str, topic: str, detail: str) -> None:
        """Count a rejection and log it, rate-limited per reason."""
        self.rejected += 1
        self.reasons[reason] += 1
        now = self._clock()
        last = self._last_log.get(reason)
        if last is not None and now - last < self._interval:
            self._suppressed[reason] += 1
            return
        more = self._suppressed.pop(reason, 0)
        extra = f" (+{more} more since last report)" if more else ""
        self._log.warning(
            "rejected frame on %s: %s: %s%s [total rejected %d]",
            topic,
            reason,
            detail[:200],
            extra,
            self.rejected,
        )
        self._last_log[reason] = now

    def screen(self, topic: str, data: bytes) -> bool:
        """The cheap checks of :meth:`decode`, on the bytes alone: False (rejected and counted,
        never decoded) for an oversized payload or one that is not a msgpack map, whose first
        byte shows it cannot be a frame: ``malformed`` when empty or ``0xc1``, ``invalid`` (not
        a map) otherwise. True means only that the payload is worth decoding."""
        n = len(data)
        if n > MAX_FRAME_BYTES:
            self.screened += 1
            self.reject("oversized", topic, f"{n} bytes > {MAX_FRAME_BYTES}")
            return False
        if not n or data[0] not in _MAP_FIRST_BYTES:
            self.screened += 1
            if not n or data[0] == _NEVER_USED:
                self.reject("malformed", topic, "empty payload" if not n else "invalid opcode 0xc1 (byte 0)")
            else:
                self.reject("invalid", topic, f"not a msgpack map (first byte 0x{data[0]:02x}): a frame is a map")
            return False
        return True

    def decode(self, topic: str, data: bytes) -> AnyFrame | None:
        """The validated frame for ``topic``, or ``None`` (rejected and counted)."""
        if not self.screen(topic, data):
            return None
        try:
            frame_type = spec(topic).frame
        except UnknownTopic as exc:
            self.reject("unknown-topic", topic, str(exc))
            return None
        try:
            frame = self._decoder_for(frame_type).decode(data)
        except msgspec.ValidationError as exc:
            self.reject("invalid", topic, str(exc))
            return None
        except msgspec.DecodeError as exc:
            self.reject("malformed", topic, str(exc))
            return None
        except Exception as exc:  # noqa: BLE001 - hostile bytes must never kill a loop
            self.reject("malformed", topic, f"{type(exc).__name__}: {exc}")
            return None
        self.accepted += 1
        return frame  # type: ignore[return-value]
