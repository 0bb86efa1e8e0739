"""Recording files: MCAP with msgpack frames, crash-safe writing, truncation-tolerant reading.

File layout (standard MCAP, readable by any MCAP tool, e.g. the ``mcap`` Python package or CLI):

- one channel per topic; the channel topic is the bus topic, namespace included
  (``p2/capture.skeleton``); ``message_encoding`` is ``"msgpack"``; channel metadata holds
  ``{"frame_kind": <kind>}``;
- one schema per frame kind, named ``creature_puppetry.<kind>`` (``creature_puppetry.skeleton``,
  ...) with schema encoding ``""`` and empty data. msgpack maps are self-describing and the
  definitions live in :mod:`protocol.frames`, so the schema only *names* the frame type;
- message data are the exact bytes of :func:`protocol.codec.encode` (written and read back byte
  for byte), with log time, publish time and the publisher's sequence number (MCAP sequence
  numbers are 32 bit, so ``seq`` is stored modulo 2**32);
- a Metadata record named ``creature_puppetry`` right after the header, before any message, with
  ``protocol_version``, ``package_version``, ``created`` (ISO 8601, UTC) and the caller's keys
  (e.g. ``launch``, ``source``);
- zstd-compressed chunks with message indexes, and a summary (chunk/metadata indexes,
  statistics) written on :meth:`RecordingWriter.close`.

Crash safety: the writer cuts a chunk when ``chunk_size`` bytes are pending *or* when the oldest
pending message is ``flush_interval_s`` old (a background thread enforces the second rule when
no writes arrive), and flushes the file after every chunk. A process killed with SIGKILL
therefore loses at most the last ``flush_interval_s`` of messages. The reader uses the summary
when the file is complete; when the footer is missing it scans the records sequentially,
stops at the first incomplete or damaged record, and sets ``truncated``. That also makes a
recording that is still being written readable up to its last chunk.

Damage and bombs: every chunk is checked against its ``uncompressed_crc`` when it is read. A
chunk that fails (bit flips, zeroed bytes, a wrong length) or that declares more than
:data:`MAX_CHUNK_UNCOMPRESSED_BYTES` is *damaged*: reading skips it with a counted warning
(``damaged_chunks``) and goes on with the next one. Decompression never produces more than the
chunk declares, and no record larger than :data:`MAX_RECORD_BYTES` is read into memory.
:meth:`RecordingReader.verify` checks every chunk; ``puppet info`` uses it.

Modules, as foxglove's mcap splits them: :mod:`~protocol.recording.writer`
(:class:`RecordingWriter`, :func:`write_frames`), :mod:`~protocol.recording.reader`
(:class:`RecordingReader`), :mod:`~protocol.recording.summary` (:class:`RecordingInfo`,
:func:`format_info`) and :mod:`~protocol.recording.layout`, what the writer and the reader share
(names, limits, :class:`RecordingError`, :class:`RecordedMessage`). This package re-exports
their public names: import from ``protocol.recording``.
"""

from protocol.recording.layout import (
    MAX_CHUNK_UNCOMPRESSED_BYTES,
    MAX_RECORD_BYTES,
    MESSAGE_ENCODING,
    METADATA_NAME,
    SCHEMA_PREFIX,
    RecordedMessage,
    RecordingError,
    frame_kind,
)
from protocol.recording.reader import RecordingReader
from protocol.recording.summary import RecordingInfo, TopicInfo, format_info
from protocol.recording.writer import RecordingWriter, write_frames

__all__ = [
    "MAX_CHUNK_UNCOMPRESSED_BYTES",
    "MAX_RECORD_BYTES",
    "MESSAGE_ENCODING",
    "METADATA_NAME",
    "SCHEMA_PREFIX",
    "RecordedMessage",
    "RecordingError",
    "RecordingInfo",
    "RecordingReader",
    "RecordingWriter",
    "TopicInfo",
    "format_info",
    "frame_kind",
    "write_frames",
]
