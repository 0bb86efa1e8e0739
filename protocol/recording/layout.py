"""The recording file's layout, shared by :mod:`~protocol.recording.writer` and
:mod:`~protocol.recording.reader`: record names and encodings, MCAP framing constants, the
reader's size limits, the error type, the message type and the context-manager base both are
(see :mod:`protocol.recording`)."""

from __future__ import annotations

import logging
import struct
from abc import ABC, abstractmethod
from dataclasses import dataclass
from types import TracebackType
from typing import Self

from protocol import frames as f

log = logging.getLogger("protocol.recording")

#: Name of the Metadata record describing the recording.
METADATA_NAME = "creature_puppetry"
#: Schema names are this prefix plus the frame kind (``creature_puppetry.skeleton``).
SCHEMA_PREFIX = "creature_puppetry."
#: Channel ``message_encoding`` of every channel.
MESSAGE_ENCODING = "msgpack"
#: Metadata keys the writer sets itself; callers may not supply them.
RESERVED_METADATA_KEYS = frozenset({"protocol_version", "package_version", "created"})

MAGIC = b"\x89MCAP0\r\n"
RECORD_HEADER = struct.Struct("<BQ")  # opcode, body length
FOOTER_BODY = 8 + 8 + 4  # summary_start, summary_offset_start, summary_crc
FOOTER_RECORD = RECORD_HEADER.size + FOOTER_BODY
# A Message record is opcode+length (9) + channel id (2) + sequence (4) + two times (16).
MESSAGE_OVERHEAD = 31
U32 = 0xFFFFFFFF
U64 = 0xFFFFFFFFFFFFFFFF

# -- reader limits (decompression and size bombs) ------------------------------------------------
#: Largest uncompressed chunk the reader decompresses (the writer cuts at 256 KiB by default).
MAX_CHUNK_UNCOMPRESSED_BYTES = 64 << 20
#: Largest single record (a chunk as stored, a lone message, a schema...) read into memory.
MAX_RECORD_BYTES = MAX_CHUNK_UNCOMPRESSED_BYTES + (1 << 20)


class RecordingError(Exception):
    """A recording cannot be written or read; the message says what is wrong and what to do."""


@dataclass(frozen=True, slots=True)
class RecordedMessage:
    """One message of a recording: the topic and the exact payload bytes, with its times."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    payload: bytes


def frame_kind(frame_type: type[f.Frame]) -> str:
    """The ``kind`` tag of a frame type (``"skeleton"`` for :class:`protocol.frames.Skeleton`)."""
    tag = frame_type.__struct_config__.tag
    return str(tag) if tag is not None else frame_type.__name__


class ClosingContext(ABC):
    """A context manager that is its own ``with`` target and calls :meth:`close` on leaving the
    block, also when the block raised (a writer then still finishes its file)."""

    @abstractmethod
    def close(self) -> None:
        """Release the file; idempotent."""

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
