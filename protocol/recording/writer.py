"""Writing recordings: :class:`RecordingWriter` (chunked, flushed on size or age, so a killed
recorder leaves a file readable up to its last chunk) and :func:`write_frames`."""

from __future__ import annotations

import math
import os
import sys
import threading
import time
from collections.abc import Iterable, Mapping
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _dist_version
from pathlib import Path
from typing import IO

from mcap.writer import CompressionType
from mcap.writer import Writer as _McapWriter

from protocol import frames as f
from protocol.codec import encode
from protocol.recording.layout import (
    MESSAGE_ENCODING,
    MESSAGE_OVERHEAD,
    METADATA_NAME,
    RESERVED_METADATA_KEYS,
    SCHEMA_PREFIX,
    U32,
    U64,
    ClosingContext,
    RecordingError,
    frame_kind,
)
from protocol.topics import TOPICS, is_known, spec
from protocol.version import PROTOCOL_VERSION


def _package_version() -> str:
    try:
        return _dist_version("creature-puppetry")
    except PackageNotFoundError:
        return "unknown"


def _check_int(name: str, value: int, limit: int) -> int:
    # bool is an int subclass but is never a sensible timestamp.
    if not isinstance(value, int) or isinstance(value, bool):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if value < 0 or value > limit:
        raise ValueError(f"{name} must lie in 0..{limit}, got {value}")
    return value


def _check_topic(topic: str) -> None:
    if not isinstance(topic, str) or not is_known(topic):
        known = ", ".join(sorted(TOPICS))
        raise ValueError(
            f"cannot record topic {topic!r}: it is not in the topic table (protocol.topics); "
            f"known topics: {known} (optionally namespaced, e.g. 'p2/capture.skeleton')"
        )


def _build_metadata(user: Mapping[str, str] | None) -> dict[str, str]:
    meta: dict[str, str] = {}
    for key, value in (user or {}).items():
        if not isinstance(key, str) or not isinstance(value, str):
            raise TypeError(
                f"recording metadata must map str to str; got {key!r}: {type(value).__name__}"
            )
        if key in RESERVED_METADATA_KEYS:
            raise ValueError(
                f"recording metadata key {key!r} is set by the writer itself; "
                f"use another key (reserved: {', '.join(sorted(RESERVED_METADATA_KEYS))})"
            )
        meta[key] = value
    meta["protocol_version"] = str(PROTOCOL_VERSION)
    meta["package_version"] = _package_version()
    meta["created"] = datetime.now(UTC).isoformat(timespec="milliseconds")
    return meta


# -- writing ------------------------------------------------------------------------------------


class RecordingWriter(ClosingContext):
    """Writes one recording file; use as a context manager (or call :meth:`close`).

    ``chunk_size`` is the uncompressed size at which a chunk is cut; ``flush_interval_s`` bounds
    how long a written message may stay in memory before its chunk is on disk (a background
    thread cuts the chunk when no further write does). The writer is thread-safe. Without
    :meth:`close` the file has no summary; it still reads back (as truncated) up to the last
    flushed chunk.
    """

    def __init__(
        self,
        path: str | Path,
        metadata: Mapping[str, str] | None = None,
        *,
        chunk_size: int = 256 * 1024,
        flush_interval_s: float = 0.5,
    ) -> None:
        if not isinstance(chunk_size, int) or chunk_size <= 0:
            raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
        if not (isinstance(flush_interval_s, (int, float)) and math.isfinite(flush_interval_s)):
            raise ValueError(f"flush_interval_s must be a finite number, got {flush_interval_s!r}")
        if flush_interval_s <= 0:
            raise ValueError(f"flush_interval_s must be > 0, got {flush_interval_s!r}")
        meta = _build_metadata(metadata)
        self.path = Path(path)
        #: Messages accepted by :meth:`write` so far.
        self.messages_written = 0
        #: Chunks written to the file so far.
        self.chunks_written = 0
        self._chunk_size = chunk_size
        self._interval = float(flush_interval_s)
        # One condition guards the mcap writer: write() and the flusher thread both use it.
        self._cond = threading.Condition(threading.Lock())
        self._closed = False
        self._error: BaseException | None = None
        self._schemas: dict[type[f.Frame], int] = {}
        self._channels: dict[str, int] = {}
        self._pending_messages = 0
        self._pending_bytes = 0
        self._pending_since = 0.0
        if not hasattr(_McapWriter, "flush"):
            raise RecordingError(
                "the installed mcap package has no Writer.flush() (added in mcap 1.5), which "
                "crash-safe chunking needs: pip install 'mcap>=1.5'"
            )
        try:
            # The file lives as long as the writer; close() closes it.
            self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115
        except OSError as exc:
            raise RecordingError(
                f"cannot create recording {self.path}: {exc.strerror or exc}; "
                "check that the directory exists and is writable"
            ) from exc
        try:
            # The mcap writer's own size trigger cuts chunks without flushing the file, so it is
            # disabled (chunk_size=maxsize) and every chunk is cut by Writer.flush(), which ends
            # the open chunk, writes it with its message indexes, and flushes the stream.
            self._mcap = _McapWriter(
                self._file, chunk_size=sys.maxsize, compression=CompressionType.ZSTD
            )
            self._mcap.start(profile="", library=f"creature-puppetry/{meta['package_version']}")
            self._mcap.add_metadata(METADATA_NAME, meta)
            # Header and metadata reach the file now, so even a recorder killed before its first
            # chunk leaves a file that says what it is.
            self._mcap.flush()
        except OSError as exc:
            self._file.close()
            raise RecordingError(f"cannot write recording {self.path}: {exc}") from exc
        self._thread = threading.Thread(
            target=self._flusher, name=f"recording-flusher:{self.path.name}", daemon=True
        )
        self._thread.start()

    # -- writing

    def write(
        self,
        topic: str,
        payload: bytes | bytearray | memoryview,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        sequence: int = 0,
    ) -> None:
        """Append one message with the exact ``payload`` bytes.

        ``topic`` must be in :mod:`protocol.topics` (namespaced names allowed), else
        ``ValueError``. ``publish_time_ns`` defaults to ``log_time_ns``; ``sequence`` is stored
        modulo 2**32. Raises :class:`RecordingError` when the writer is closed or the file
        cannot be written.
        """
        _check_topic(topic)
        if not isinstance(payload, (bytes, bytearray, memoryview)):
            raise TypeError(f"payload must be bytes, got {type(payload).__name__}")
        data = bytes(payload)
        _check_int("log_time_ns", log_time_ns, U64)
        if publish_time_ns is None:
            publish_time_ns = log_time_ns
        _check_int("publish_time_ns", publish_time_ns, U64)
        if not isinstance(sequence, int) or sequence < 0:
            raise ValueError(f"sequence must be a non-negative int, got {sequence!r}")
        with self._cond:
            self._check_usable()
            try:
                channel_id = self._channels.get(topic)
                if channel_id is None:
                    channel_id = self._register(topic)
                self._mcap.add_message(
                    channel_id=channel_id,
                    log_time=log_time_ns,
                    data=data,
                    publish_time=publish_time_ns,
                    sequence=sequence & U32,
                )
            except OSError as exc:
                self._error = exc
                raise self._failure() from exc
            self.messages_written += 1
            now = time.monotonic()
            first = self._pending_messages == 0
            if first:
                self._pending_since = now
            self._pending_messages += 1
            self._pending_bytes += len(data) + MESSAGE_OVERHEAD
            if (
                self._pending_bytes >= self._chunk_size
                or now - self._pending_since >= self._interval
            ):
                self._flush_locked()
            elif first:
                # Wake the flusher so it times this chunk from now.
                self._cond.notify_all()

    def write_frame(self, topic: str, frame: f.Frame, log_time_ns: int | None = None) -> None:
        """Encode ``frame`` and :meth:`write` it; log time defaults to ``frame.t_ns``.

        The frame's type must be the one the topic carries (``ValueError`` otherwise); publish
        time is ``frame.t_ns`` and the sequence number ``frame.seq``.
        """
        _check_topic(topic)
        expected = spec(topic).frame
        if type(frame) is not expected:
            raise ValueError(
                f"cannot record a {type(frame).__name__} on {topic!r}: "
                f"that topic carries {expected.__name__} frames"
            )
        self.write(
            topic,
            encode(frame),
            frame.t_ns if log_time_ns is None else log_time_ns,
            publish_time_ns=frame.t_ns,
            sequence=frame.seq,
        )

    def flush(self) -> None:
        """Cut the open chunk now and flush the file (no-op when nothing is pending)."""
        with self._cond:
            self._check_usable()
            if self._pending_messages:
                self._flush_locked()

    def close(self) -> None:
        """Write the last chunk and the summary, and close the file. Idempotent."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
        self._thread.join()
        with self._cond:
            try:
                if self._error is None:
                    self._mcap.finish()
                    if self._pending_messages:
                        self.chunks_written += 1
                    self._pending_messages = 0
                    self._file.flush()
            except OSError as exc:
                self._error = exc
            finally:
                self._file.close()
            if self._error is not None:
                raise self._failure() from self._error

    # -- internals

    def _failure(self) -> RecordingError:
        return RecordingError(
            f"writing recording {self.path} failed: {self._error}; the file holds the chunks "
            "written before the failure (check free disk space and the device)"
        )

    def _check_usable(self) -> None:
        if self._error is not None:
            raise self._failure()
        if self._closed:
            raise RecordingError(f"recording {self.path} is closed; open a new RecordingWriter")

    def _register(self, topic: str) -> int:
        frame_type = spec(topic).frame
        kind = frame_kind(frame_type)
        schema_id = self._schemas.get(frame_type)
        if schema_id is None:
            schema_id = self._mcap.register_schema(name=SCHEMA_PREFIX + kind, encoding="", data=b"")
            self._schemas[frame_type] = schema_id
        channel_id = self._mcap.register_channel(
            topic=topic,
            message_encoding=MESSAGE_ENCODING,
            schema_id=schema_id,
            metadata={"frame_kind": kind},
        )
        self._channels[topic] = channel_id
        return channel_id

    def _flush_locked(self) -> None:
        """Cut the open chunk and flush the file; caller holds the lock."""
        try:
            self._mcap.flush()
        except OSError as exc:
            self._error = exc
            raise self._failure() from exc
        self.chunks_written += 1
        self._pending_messages = 0
        self._pending_bytes = 0

    def _flusher(self) -> None:
        """Background thread: cut a chunk once its oldest message is ``flush_interval_s`` old."""
        with self._cond:
            while not self._closed and self._error is None:
                if self._pending_messages == 0:
                    self._cond.wait()
                    continue
                delay = self._pending_since + self._interval - time.monotonic()
                if delay > 0:
                    self._cond.wait(delay)
                    continue
                try:
                    self._flush_locked()
                except RecordingError:
                    # _error is set; the next write() or close() reports it to the caller.
                    return


def write_frames(
    path: str | Path,
    frames: Iterable[tuple[str, f.Frame]],
    metadata: Mapping[str, str] | None = None,
) -> int:
    """Write ``(topic, frame)`` pairs to a new recording (log time = ``frame.t_ns``).

    Returns the number of messages written. The file appears complete or not at all: it is
    written under a temporary name beside ``path`` and renamed once closed; on any error the
    temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with RecordingWriter(tmp, metadata) as writer:
            for topic, frame in frames:
                writer.write_frame(topic, frame)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return writer.messages_written
