"""Reading recordings: :class:`RecordingReader`, through the summary of a complete file or by a
sequential scan of one cut short, with every chunk checked (CRC, size limits) and a damaged one
skipped and counted."""

from __future__ import annotations

import heapq
import io
import os
import struct
import zlib
from collections.abc import Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TypeVar

import msgspec
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    Footer,
    Message,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
)
from mcap.stream_reader import StreamReader

from protocol import frames as f
from protocol.codec import AnyFrame, decode_strict
from protocol.recording.layout import (
    FOOTER_BODY,
    FOOTER_RECORD,
    MAGIC,
    MAX_CHUNK_UNCOMPRESSED_BYTES,
    MAX_RECORD_BYTES,
    METADATA_NAME,
    RECORD_HEADER,
    SCHEMA_PREFIX,
    U64,
    ClosingContext,
    RecordedMessage,
    RecordingError,
    frame_kind,
    log,
)
from protocol.recording.summary import RecordingInfo, TopicInfo, human_size
from protocol.topics import UnknownTopic, spec
from protocol.version import PROTOCOL_VERSION

# -- reading ------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _DataRef:
    """Where messages live: a Chunk record (or a lone Message record) and its time span."""

    offset: int
    start_ns: int
    end_ns: int
    channel_ids: frozenset[int] | None  # None: unknown (chunk without message indexes)


@dataclass
class _Summary:
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    chunk_indexes: list[ChunkIndex] = field(default_factory=list)
    metadata_offsets: list[tuple[str, int]] = field(default_factory=list)
    statistics: Statistics | None = None


@dataclass
class _Scan:
    refs: list[_DataRef]
    stats: dict[int, list[int]]  # channel id -> [count, first_ns, last_ns]
    truncated: bool


class _Damaged(Exception):
    """Internal: a record could not be parsed (the file ends or is damaged here)."""


class _ChunkDamaged(Exception):
    """Internal: one chunk (or lone message) is unreadable; the records around it are fine."""


R = TypeVar("R")


class RecordingReader(ClosingContext):
    """Reads a recording; use as a context manager (or call :meth:`close`).

    Complete files are read through their summary (indexes); files without a footer (the
    writer crashed or is still writing) are scanned sequentially up to the last complete chunk
    and flagged ``truncated``. Only one chunk at a time is held in memory (more only where
    chunks overlap in time).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        #: True once a read found the file cut short (no footer, or a damaged/incomplete record).
        self.truncated = False
        self.metadata: dict[str, str] = {}
        self.protocol_version = 0
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._summary: _Summary | None = None
        self._scan_result: _Scan | None = None
        #: Damaged chunks found so far: file offset -> what is wrong (see ``verify``).
        self.damaged: dict[int, str] = {}
        self._scanned_chunks = 0
        self._file = self._open()
        try:
            self._size = os.fstat(self._file.fileno()).st_size
            self._check_magic()
            self._summary = self._read_summary()
            self.metadata = self._read_metadata()
            self.protocol_version = self._check_version()
        except BaseException:
            self._file.close()
            raise

    def close(self) -> None:
        """Close the file. Idempotent; iterators still running fail with RecordingError."""
        self._file.close()

    # -- public reading

    def messages(
        self,
        topics: Collection[str] | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[RecordedMessage]:
        """Messages in log-time order (ties in file order), optionally filtered.

        ``topics``: exact topic names (a single string is one topic); ``start_ns`` inclusive,
        ``end_ns`` exclusive. On a truncated file the messages of every complete chunk are
        returned and ``truncated`` is set; iteration does not raise for the truncation.
        """
        if isinstance(topics, str):
            topics = [topics]
        refs = self._data_refs()  # also completes self._channels
        wanted: set[int] | None = None
        if topics is not None:
            names = set(topics)
            wanted = {cid for cid, ch in self._channels.items() if ch.topic in names}
        selected = [
            r
            for r in refs
            if (start_ns is None or r.end_ns >= start_ns)
            and (end_ns is None or r.start_ns < end_ns)
            and (wanted is None or r.channel_ids is None or r.channel_ids & wanted)
        ]
        selected.sort(key=lambda r: (r.start_ns, r.offset))
        # k-way merge: load a chunk only when no pending message is older than its start, so
        # the output is in log-time order while only overlapping chunks are held in memory.
        heap: list[tuple[int, int, int, RecordedMessage]] = []
        i = 0
        while i < len(selected) or heap:
            while i < len(selected) and (not heap or selected[i].start_ns <= heap[0][0]):
                ref = selected[i]
                i += 1
                try:
                    loaded = self._load(ref)
                except _ChunkDamaged as exc:
                    self._note_damage(ref.offset, str(exc))
                    continue
                for index, msg in enumerate(loaded):
                    if wanted is not None and msg.channel_id not in wanted:
                        continue
                    if start_ns is not None and msg.log_time < start_ns:
                        continue
                    if end_ns is not None and msg.log_time >= end_ns:
                        continue
                    channel = self._channels.get(msg.channel_id)
                    if channel is None:
                        continue  # a message whose channel record was lost with a damaged chunk
                    rec = RecordedMessage(
                        topic=channel.topic,
                        log_time_ns=msg.log_time,
                        publish_time_ns=msg.publish_time,
                        sequence=msg.sequence,
                        payload=msg.data,
                    )
                    heapq.heappush(heap, (msg.log_time, ref.offset, index, rec))
            if heap:
                yield heapq.heappop(heap)[3]

    def frames(
        self,
        topics: Collection[str] | None = None,
        *,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[tuple[str, int, AnyFrame]]:
        """``(topic, log_time_ns, frame)`` in log-time order, decoded by the topic's frame type.

        Topics this build does not know (from a newer minor version) are skipped with one
        warning each. A payload that does not decode raises :class:`RecordingError`.
        """
        skipped: set[str] = set()
        for m in self.messages(topics, start_ns, end_ns):
            try:
                frame_type = spec(m.topic).frame
            except UnknownTopic:
                if m.topic not in skipped:
                    skipped.add(m.topic)
                    log.warning("%s: skipping topic %r unknown to this build", self.path, m.topic)
                continue
            try:
                frame = decode_strict(m.payload, frame_type)
            except (msgspec.DecodeError, msgspec.ValidationError, f.FrameError) as exc:
                raise RecordingError(
                    f"recording {self.path}: message on {m.topic!r} at log time "
                    f"{m.log_time_ns} does not decode as {frame_type.__name__}: {exc}; "
                    "use messages() to read the raw bytes"
                ) from exc
            yield m.topic, m.log_time_ns, frame  # type: ignore[misc]

    @property
    def damaged_chunks(self) -> int:
        """Damaged chunks found so far (by reading, scanning or :meth:`verify`)."""
        return len(self.damaged)

    def verify(self) -> int:
        """Read every chunk and check its CRC and size; returns the number of chunks checked.

        Damaged chunks land in :attr:`damaged` (nothing raises for them).
        """
        refs = self._data_refs()
        if self._summary is None:
            return self._scanned_chunks  # the scan has read (and checked) every chunk
        for ref in refs:
            if ref.offset in self.damaged:
                continue
            try:
                self._load(ref)
            except _ChunkDamaged as exc:
                self.damaged[ref.offset] = str(exc)
        return len(refs)

    def _note_damage(self, offset: int, what: str) -> None:
        first = offset not in self.damaged
        self.damaged[offset] = what
        if first:
            log.warning(
                "%s: skipping damaged chunk at byte %d (%s); %d damaged chunk(s) so far",
                self.path, offset, what, len(self.damaged),
            )

    def info(self, verify: bool = False) -> RecordingInfo:
        """Counts, times and rates per topic (from the indexes, or a scan when truncated).

        ``verify``: also read every chunk and check its CRC (:meth:`verify`), so that damage is
        reported in ``damaged_chunks``; without it only damage already met is.
        """
        checked = self.verify() if verify else 0
        stats = self._stats()
        by_topic: dict[str, list[int]] = {}
        kinds: dict[str, str] = {}
        for cid, channel in self._channels.items():
            s = stats.get(cid)
            agg = by_topic.setdefault(channel.topic, [0, 0, 0])
            kinds.setdefault(channel.topic, self._kind_of(channel))
            if not s or s[0] == 0:
                continue
            if agg[0] == 0:
                agg[1], agg[2] = s[1], s[2]
            else:
                agg[1], agg[2] = min(agg[1], s[1]), max(agg[2], s[2])
            agg[0] += s[0]
        topics = []
        for topic in sorted(by_topic):
            count, first, last = by_topic[topic]
            rate = (count - 1) / ((last - first) / 1e9) if count > 1 and last > first else 0.0
            topics.append(TopicInfo(topic, kinds[topic], count, first, last, rate))
        counted = [t for t in topics if t.count]
        start = min((t.first_ns for t in counted), default=0)
        end = max((t.last_ns for t in counted), default=0)
        return RecordingInfo(
            path=self.path,
            size_bytes=self._size,
            protocol_version=self.protocol_version,
            metadata=dict(self.metadata),
            start_ns=start,
            end_ns=end,
            duration_s=(end - start) / 1e9,
            message_count=sum(t.count for t in topics),
            topics=topics,
            truncated=self.truncated,
            damaged_chunks=len(self.damaged),
            chunks_checked=checked,
            damage=[f"byte {o}: {w}" for o, w in sorted(self.damaged.items())[:10]],
        )

    # -- opening

    def _open(self) -> IO[bytes]:
        if not self.path.exists():
            raise RecordingError(f"recording {self.path} does not exist; check the path")
        if self.path.is_dir():
            raise RecordingError(f"recording {self.path} is a directory, not an .mcap file")
        try:
            return open(self.path, "rb")
        except OSError as exc:
            raise RecordingError(
                f"cannot open recording {self.path}: {exc.strerror or exc}; check permissions"
            ) from exc

    def _check_magic(self) -> None:
        if self._size == 0:
            raise RecordingError(
                f"recording {self.path} is empty (0 bytes), not an MCAP file; the recorder "
                "probably died before writing anything: record again"
            )
        head = self._read_at(0, len(MAGIC))
        if not MAGIC.startswith(head) or (len(head) == len(MAGIC) and head != MAGIC):
            raise RecordingError(
                f"{self.path} is not an MCAP file (it does not start with the MCAP magic bytes); "
                "recordings are .mcap files written by the recorder"
            )
        if len(head) < len(MAGIC):
            raise self._cut_before_metadata()

    def _cut_before_metadata(self) -> RecordingError:
        return RecordingError(
            f"recording {self.path} is truncated before its metadata ({self._size} bytes): "
            "it holds no messages (the recorder died right after starting); record again"
        )

    def _read_summary(self) -> _Summary | None:
        """The summary of a complete, indexed file; None (and maybe ``truncated``) otherwise."""
        footer = self._read_footer()
        if footer is None:
            # Every complete MCAP file ends with a footer and the magic: this one was cut short.
            self.truncated = True
            return None
        if footer.summary_start == 0:
            return None  # complete but unindexed: read sequentially
        footer_at = self._size - len(MAGIC) - FOOTER_RECORD
        if not len(MAGIC) <= footer.summary_start <= footer_at:
            self.truncated = True
            return None
        if footer.summary_crc != 0:
            # The mcap reader does not check the summary CRC; we do, so that a cut file whose
            # last bytes happen to look like a footer is never trusted.
            data = self._read_at(footer.summary_start, footer_at - footer.summary_start)
            crc = zlib.crc32(data)
            crc = zlib.crc32(
                RECORD_HEADER.pack(Opcode.FOOTER, FOOTER_BODY)
                + struct.pack("<QQ", footer.summary_start, footer.summary_offset_start),
                crc,
            )
            if crc != footer.summary_crc:
                self.truncated = True
                return None
        summary = _Summary()
        try:
            self._file.seek(footer.summary_start)
            for record in StreamReader(self._file, skip_magic=True).records:
                if isinstance(record, Schema):
                    summary.schemas[record.id] = record
                elif isinstance(record, Channel):
                    summary.channels[record.id] = record
                elif isinstance(record, ChunkIndex):
                    summary.chunk_indexes.append(record)
                elif isinstance(record, Statistics):
                    summary.statistics = record
                elif isinstance(record, MetadataIndex):
                    summary.metadata_offsets.append((record.name, record.offset))
                elif isinstance(record, Footer):
                    break
        except Exception:  # noqa: BLE001 - any parse failure: do not trust the summary
            self.truncated = True
            return None
        has_messages = summary.statistics is None or summary.statistics.message_count > 0
        if has_messages and not summary.chunk_indexes:
            return None  # unchunked or unindexed: read sequentially
        self._schemas.update(summary.schemas)
        self._channels.update(summary.channels)
        return summary

    def _read_footer(self) -> Footer | None:
        if self._size < 2 * len(MAGIC) + FOOTER_RECORD:
            return None
        tail = self._read_at(self._size - len(MAGIC) - FOOTER_RECORD, FOOTER_RECORD + 8)
        if tail[-len(MAGIC) :] != MAGIC:
            return None
        opcode, length = RECORD_HEADER.unpack_from(tail)
        if opcode != Opcode.FOOTER or length != FOOTER_BODY:
            return None
        start, offset_start, crc = struct.unpack_from("<QQI", tail, RECORD_HEADER.size)
        return Footer(summary_start=start, summary_offset_start=offset_start, summary_crc=crc)

    def _read_metadata(self) -> dict[str, str]:
        if self._summary is not None:
            for name, offset in self._summary.metadata_offsets:
                if name == METADATA_NAME:
                    record = self._record_at(offset, Opcode.METADATA)
                    if record is not None:
                        # The data section is not covered by the summary CRC: a damaged record
                        # must surface as RecordingError, never as the internal _Damaged.
                        try:
                            return dict(_parse(Metadata, record).metadata)
                        except _Damaged as exc:
                            raise self._damaged(offset, str(exc)) from exc
        # Sequential: our writer puts the metadata right after the header, before any data.
        first = True
        reached_data = False
        walker = _RecordWalker(self)
        for offset, opcode, length in walker:
            if first and opcode != Opcode.HEADER:
                raise RecordingError(
                    f"{self.path} is not a valid MCAP file (no header record after the magic)"
                )
            first = False
            if opcode == Opcode.METADATA:
                try:
                    meta = _parse(Metadata, self._read_at(offset + 9, length))
                except _Damaged:
                    break
                if meta.name == METADATA_NAME:
                    return dict(meta.metadata)
            elif opcode in (Opcode.CHUNK, Opcode.MESSAGE, Opcode.DATA_END):
                reached_data = True
                break
        if not reached_data and not walker.clean:
            # The file ends before any data and before the metadata: nothing was recorded.
            self.truncated = True
            raise self._cut_before_metadata()
        raise RecordingError(
            f"{self.path} is an MCAP file but not a creature-puppetry recording "
            f"(no {METADATA_NAME!r} metadata record); write recordings with RecordingWriter"
        )

    def _check_version(self) -> int:
        raw = self.metadata.get("protocol_version")
        try:
            version = int(raw) if raw is not None else -1
        except ValueError:
            version = -1
        if version < 0:
            raise RecordingError(
                f"recording {self.path} has no valid protocol_version in its metadata "
                f"(got {raw!r}); it was not written by RecordingWriter"
            )
        if version > PROTOCOL_VERSION:
            raise RecordingError(
                f"recording {self.path} was written with protocol version {version}; "
                f"this build reads up to {PROTOCOL_VERSION}: upgrade creature-puppetry"
            )
        return version

    # -- low-level file access

    def _read_at(self, offset: int, length: int) -> bytes:
        # Seek and read together, never across a yield, so several iterators can share the file.
        if self._file.closed:
            raise RecordingError(f"recording {self.path} is closed")
        self._file.seek(offset)
        return self._file.read(length)

    def _record_at(self, offset: int, opcode: int) -> bytes | None:
        """Body of the record at ``offset`` if it is complete and has ``opcode``."""
        head = self._read_at(offset, RECORD_HEADER.size)
        if len(head) < RECORD_HEADER.size:
            return None
        op, length = RECORD_HEADER.unpack(head)
        if op != opcode or offset + RECORD_HEADER.size + length > self._size:
            return None
        return self._read_at(offset + RECORD_HEADER.size, length)

    def _load(self, ref: _DataRef) -> list[Message]:
        """Messages of one chunk (or one lone Message record), in file order.

        Raises :class:`_ChunkDamaged` (never anything else for bad bytes) when it is unreadable.
        """
        head = self._read_at(ref.offset, RECORD_HEADER.size)
        opcode = head[0] if head else -1
        if len(head) == RECORD_HEADER.size:
            length = RECORD_HEADER.unpack(head)[1]
            if length > MAX_RECORD_BYTES:
                raise _ChunkDamaged(_over_limit("record holds", length, "MAX_RECORD_BYTES", MAX_RECORD_BYTES))
        if opcode == Opcode.MESSAGE:
            body = self._record_at(ref.offset, Opcode.MESSAGE)
            if body is None:
                raise _ChunkDamaged("incomplete message record")
            try:
                return [_parse_message(body)]
            except _Damaged as exc:
                raise _ChunkDamaged(str(exc)) from exc
        body = self._record_at(ref.offset, Opcode.CHUNK)
        if body is None:
            raise _ChunkDamaged("no complete chunk record there")
        return [r for r in _chunk_records(body) if isinstance(r, Message)]

    def _damaged(self, offset: int, what: str) -> RecordingError:
        return RecordingError(
            f"recording {self.path} is damaged at byte {offset} ({what}); the file changed "
            "while being read or is corrupt: copy it again or re-record"
        )

    # -- indexes and scanning

    def _data_refs(self) -> list[_DataRef]:
        if self._summary is not None:
            return [
                _DataRef(
                    offset=ci.chunk_start_offset,
                    start_ns=ci.message_start_time,
                    end_ns=ci.message_end_time,
                    channel_ids=frozenset(ci.message_index_offsets) or None,
                )
                for ci in self._summary.chunk_indexes
            ]
        return self._scan().refs

    def _stats(self) -> dict[int, list[int]]:
        if self._summary is None:
            return self._scan().stats
        stats: dict[int, list[int]] = {}
        for ci in self._summary.chunk_indexes:
            if ci.message_index_offsets and ci.message_index_length:
                start = min(ci.message_index_offsets.values())
                block = self._read_at(start, ci.message_index_length)
                if len(block) == ci.message_index_length and _index_stats(block, stats):
                    continue
            # No (usable) message index: count from the chunk itself.
            ref = _DataRef(ci.chunk_start_offset, 0, 0, None)
            try:
                loaded = self._load(ref)
            except _ChunkDamaged as exc:
                self.damaged[ref.offset] = str(exc)
                continue
            for msg in loaded:
                _account(stats, msg.channel_id, msg.log_time)
        return stats

    def _scan(self) -> _Scan:
        """Read every record sequentially; stop at the first incomplete or damaged one.

        A complete chunk record whose contents are damaged (CRC, decompression, size limit) is
        skipped and noted in :attr:`damaged`; the scan goes on after it.
        """
        if self._scan_result is not None:
            return self._scan_result
        refs: list[_DataRef] = []
        stats: dict[int, list[int]] = {}
        damaged = False
        walker = _RecordWalker(self)
        for offset, opcode, length in walker:
            if opcode not in (Opcode.CHUNK, Opcode.MESSAGE, Opcode.SCHEMA, Opcode.CHANNEL):
                continue  # indexes, metadata, attachments...: skipped without reading them
            if opcode == Opcode.CHUNK:
                self._scanned_chunks += 1
            if length > MAX_RECORD_BYTES:
                what = _over_limit("record holds", length, "MAX_RECORD_BYTES", MAX_RECORD_BYTES)
                if opcode == Opcode.CHUNK:
                    self.damaged[offset] = what
                    continue
                damaged = True
                break
            body = self._read_at(offset + RECORD_HEADER.size, length)
            try:
                if opcode == Opcode.CHUNK:
                    try:
                        records = _chunk_records(body)
                    except _ChunkDamaged as exc:
                        self.damaged[offset] = str(exc)
                        continue
                elif opcode == Opcode.MESSAGE:
                    records = [_parse_message(body)]
                elif opcode == Opcode.SCHEMA:
                    records = [_parse(Schema, body)]
                else:
                    records = [_parse(Channel, body)]
            except Exception:  # noqa: BLE001 - a damaged record ends the readable part
                damaged = True
                break
            ids: set[int] = set()
            lo, hi = U64, 0
            for rec in records:
                # The first definition of an id wins (MCAP requires repeats to be identical): a
                # repeat from a summary section whose footer is lost has no CRC, and a damaged
                # one must not rename a channel read from a CRC-checked chunk.
                if isinstance(rec, Schema):
                    self._schemas.setdefault(rec.id, rec)
                elif isinstance(rec, Channel):
                    self._channels.setdefault(rec.id, rec)
                elif isinstance(rec, Message):
                    ids.add(rec.channel_id)
                    lo, hi = min(lo, rec.log_time), max(hi, rec.log_time)
                    _account(stats, rec.channel_id, rec.log_time)
            if ids:
                # Times from the messages themselves, not the chunk header, for a safe merge.
                refs.append(_DataRef(offset, lo, hi, frozenset(ids)))
        if damaged or not walker.clean:
            self.truncated = True
        self._scan_result = _Scan(refs, stats, damaged or not walker.clean)
        return self._scan_result

    def _kind_of(self, channel: Channel) -> str:
        schema = self._schemas.get(channel.schema_id)
        if schema is not None and schema.name.startswith(SCHEMA_PREFIX):
            return schema.name[len(SCHEMA_PREFIX) :]
        try:
            return frame_kind(spec(channel.topic).frame)
        except UnknownTopic:
            return channel.metadata.get("frame_kind", "unknown")


class _RecordWalker:
    """Iterates ``(offset, opcode, body_length)`` of the complete top-level records.

    Stops at the footer (``clean`` True) or at the first record that is cut short or cannot be
    a record (``clean`` False). Only the 9-byte record headers are read here.
    """

    def __init__(self, reader: RecordingReader) -> None:
        self._reader = reader
        self.clean = False

    def __iter__(self) -> Iterator[tuple[int, int, int]]:
        size = self._reader._size
        pos = len(MAGIC)
        while pos + RECORD_HEADER.size <= size:
            head = self._reader._read_at(pos, RECORD_HEADER.size)
            if len(head) < RECORD_HEADER.size:
                return
            opcode, length = RECORD_HEADER.unpack(head)
            # Opcode 0 is reserved: a zero-filled tail (power loss) must not loop forever.
            if opcode == 0 or pos + RECORD_HEADER.size + length > size:
                return
            if opcode == Opcode.FOOTER:
                self.clean = True
                return
            yield pos, opcode, length
            pos += RECORD_HEADER.size + length


def _parse(cls: type[R], body: bytes) -> R:
    try:
        return cls.read(ReadDataStream(io.BytesIO(body)))  # type: ignore[attr-defined,no-any-return]
    except Exception as exc:  # EndOfFile, struct.error, UnicodeDecodeError...
        raise _Damaged(f"bad {cls.__name__} record: {type(exc).__name__}: {exc}") from exc


def _over_limit(what: str, size: int, name: str, limit: int) -> str:
    return (
        f"{what} {human_size(size)} ({size} bytes), over the reader's limit "
        f"{name} = {human_size(limit)}; a recorder never writes one this large (corrupt or "
        "hostile file)"
    )


def _decompress(chunk: Chunk) -> bytes:
    """The chunk's records, decompressed without ever producing more than it declares."""
    declared = chunk.uncompressed_size
    if declared > MAX_CHUNK_UNCOMPRESSED_BYTES:
        raise _ChunkDamaged(
            _over_limit("chunk declares", declared, "MAX_CHUNK_UNCOMPRESSED_BYTES", MAX_CHUNK_UNCOMPRESSED_BYTES)
        )
    if chunk.compression == "":
        data = bytes(chunk.data)
    elif chunk.compression == "zstd":
        import zstandard

        out = bytearray()
        try:
            with zstandard.ZstdDecompressor().stream_reader(chunk.data, read_across_frames=True) as r:
                while len(out) <= declared:
                    block = r.read(min(1 << 20, declared + 1 - len(out)))
                    if not block:
                        break
                    out += block
        except zstandard.ZstdError as exc:
            raise _ChunkDamaged(f"zstd decompression failed: {exc}") from exc
        data = bytes(out)
    elif chunk.compression == "lz4":
        try:
            import lz4.frame
        except ImportError as exc:
            raise _ChunkDamaged("lz4-compressed chunk and the lz4 package is not installed") from exc
        try:
            data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=declared + 1)
        except RuntimeError as exc:
            raise _ChunkDamaged(f"lz4 decompression failed: {exc}") from exc
    else:
        raise _ChunkDamaged(f"unknown chunk compression {chunk.compression!r}")
    if len(data) != declared:
        got = "more" if len(data) > declared else f"{len(data)} bytes, less"
        raise _ChunkDamaged(f"chunk decompresses to {got} than the {declared} bytes it declares")
    return data


def _chunk_records(body: bytes) -> list[Schema | Channel | Message]:
    """Schema, Channel and Message records of a Chunk record body, CRC checked."""
    try:
        chunk = _parse(Chunk, body)
    except _Damaged as exc:
        raise _ChunkDamaged(str(exc)) from exc
    data = _decompress(chunk)
    if chunk.uncompressed_crc != 0:
        crc = zlib.crc32(data)
        if crc != chunk.uncompressed_crc:
            raise _ChunkDamaged(f"CRC mismatch: the chunk says {chunk.uncompressed_crc:#010x}, its data {crc:#010x}")
    records: list[Schema | Channel | Message] = []
    stream = ReadDataStream(io.BytesIO(data))
    try:
        while stream.count < len(data):
            opcode = stream.read1()
            length = stream.read8()
            if stream.count + length > len(data):
                raise ValueError(f"record of {length} bytes runs past the chunk's end")
            if opcode == Opcode.CHANNEL:
                records.append(Channel.read(stream))
            elif opcode == Opcode.MESSAGE:
                records.append(Message.read(stream, length))
            elif opcode == Opcode.SCHEMA:
                records.append(Schema.read(stream))
            else:
                stream.read(length)
    except Exception as exc:  # EndOfFile, struct.error, UnicodeDecodeError...
        raise _ChunkDamaged(f"bad record inside the chunk: {type(exc).__name__}: {exc}") from exc
    return records


def _parse_message(body: bytes) -> Message:
    try:
        return Message.read(ReadDataStream(io.BytesIO(body)), len(body))
    except Exception as exc:  # as in _parse
        raise _Damaged(f"bad Message record: {type(exc).__name__}: {exc}") from exc


def _account(stats: dict[int, list[int]], channel_id: int, t: int) -> None:
    s = stats.get(channel_id)
    if s is None:
        stats[channel_id] = [1, t, t]
    else:
        s[0] += 1
        s[1] = min(s[1], t)
        s[2] = max(s[2], t)


def _index_stats(block: bytes, stats: dict[int, list[int]]) -> bool:
    """Add the counts/first/last times of a chunk's MessageIndex records; False if malformed."""
    import numpy as np  # local: only info() on a complete file needs it

    parsed: list[tuple[int, int, int, int]] = []
    pos = 0
    while pos < len(block):
        if pos + RECORD_HEADER.size + 6 > len(block):
            return False
        opcode, length = RECORD_HEADER.unpack_from(block, pos)
        body = pos + RECORD_HEADER.size
        if opcode != Opcode.MESSAGE_INDEX or body + length > len(block):
            return False
        channel_id, nbytes = struct.unpack_from("<HI", block, body)
        if nbytes % 16 or 6 + nbytes > length:
            return False
        if nbytes:
            # Each entry is (log_time u64, offset u64): the times are every other u64.
            times = np.frombuffer(block, dtype="<u8", count=nbytes // 8, offset=body + 6)[0::2]
            parsed.append((channel_id, len(times), int(times.min()), int(times.max())))
        pos = body + length
    # Apply only once the whole block parsed, so a fallback never double counts.
    for channel_id, count, lo, hi in parsed:
        s = stats.get(channel_id)
        if s is None:
            stats[channel_id] = [count, lo, hi]
        else:
            s[0] += count
            s[1] = min(s[1], lo)
            s[2] = max(s[2], hi)
    return True
