"""The replay service: a recording's frames back onto the bus.

Modes:

- real time (``speed`` 1.0, or a factor): each message is published when its recorded log time,
  relative to the first message and divided by ``speed``, has elapsed;
- ``max``: as fast as the consumers take it (the publisher socket applies back-pressure instead
  of dropping, so a recorder downstream gets every frame).

Restamping: by default a real-time replay acts as a live capture, so downstream latency is
meaningful: each frame's ``t_ns`` and ``src_t_ns`` are shifted by the same amount, so that
``t_ns`` becomes the publish time, and sequence numbers continue across loops. ``max`` mode (or
``restamp = false``) publishes the recorded bytes unchanged, byte for byte.

Bad input never stops the replay: a message that does not decode as its topic's frame type, or
fails validation (a NaN, a wrong length), is skipped and counted (``invalid``), and damaged
chunks are skipped by the reader (``damaged_chunks``), each with a rate-limited warning.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from typing import Any

import msgspec

from protocol import codec
from protocol import frames as f
from protocol.recording import RecordedMessage, RecordingReader
from protocol.topics import UnknownTopic, is_known, spec, split_namespace
from services.runtime.node import Declaration, Node, Output

log = logging.getLogger("services.replay")

_U64 = 2**64 - 1  # the largest frame time or seq msgpack carries


class ReplayConfig(msgspec.Struct, forbid_unknown_fields=True):
    """``[services.<name>.config]`` of a replay service."""

    file: str
    topics: list[str] = []  # empty: every recorded topic except sys.*
    speed: float = 1.0
    max: bool = False
    loop: bool = False
    restamp: bool | None = None  # default: True in real time, False with max
    start_delay_s: float = 0.0
    batch: int = 256  # messages per loop turn in max mode


def selected_topics(reader: RecordingReader, wanted: list[str]) -> list[str]:
    """Topics of the recording to replay (``wanted`` or all non-system topics)."""
    present = [t.topic for t in reader.info().topics]
    if wanted:
        missing = [t for t in wanted if t not in present]
        if missing:
            raise ValueError(
                f"topics {missing} are not in {reader.path}; it has: {', '.join(present) or 'none'}"
            )
        return list(wanted)
    return [t for t in present if not split_namespace(t)[1].startswith("sys.") and is_known(t)]


def check_replayable(reader: RecordingReader, topics: list[str]) -> None:
    """ValueError unless at least one message on ``topics`` can be read (not all damaged)."""
    if not topics:
        raise ValueError(f"{reader.path} holds no replayable topics (only sys.* or unknown ones)")
    if next(reader.messages(topics), None) is None:
        damaged = f" ({reader.damaged_chunks} damaged chunks skipped)" if reader.damaged_chunks else ""
        raise ValueError(f"{reader.path} holds no readable messages on {', '.join(topics)}{damaged}")


class ReplayNode(Node):
    """Publishes a recording's messages at their recorded pace (or as fast as possible)."""

    Config = ReplayConfig

    def __init__(self, name: str, config: ReplayConfig, launch_text: str = "") -> None:
        super().__init__(name, config, launch_text)
        if config.speed <= 0:
            raise ValueError(f"replay speed must be positive, got {config.speed}")
        self.reader = RecordingReader(config.file)
        self.topics = selected_topics(self.reader, config.topics)
        self.restamp = (not config.max) if config.restamp is None else config.restamp
        self._iter: Iterator[RecordedMessage] | None = None
        self._pending: RecordedMessage | None = None
        self._t0_log = 0
        self._t0_wall = 0
        self._seq_offset: dict[str, int] = {}
        self._seq_max: dict[str, int] = {}
        self.loops = 0
        self.published = 0
        self.invalid = 0  # recorded messages skipped because they do not decode or validate

    @classmethod
    def declare(cls, config: Any) -> Declaration:
        with RecordingReader(config.file) as reader:
            topics = selected_topics(reader, config.topics)
            check_replayable(reader, topics)
        return Declaration(outputs=topics, nodrop=bool(config.max), tick_hz=0.0)

    def _restart(self, now_ns: int) -> None:
        self._iter = self.reader.messages(self.topics)
        self._pending = next(self._iter, None)
        if self._pending is None:
            raise ValueError(f"{self.reader.path} holds no messages on {self.topics}")
        self._t0_log = self._pending.log_time_ns
        self._t0_wall = now_ns

    def start(self, now_ns: int) -> None:
        self._restart(now_ns + int(self.config.start_delay_s * 1e9))
        log.info("replaying %s (%s) topics %s", self.reader.path, self.mode(), ", ".join(self.topics))

    def mode(self) -> str:
        return "max" if self.config.max else f"x{self.config.speed:g}"

    def _due(self, msg: RecordedMessage) -> int:
        return self._t0_wall + int((msg.log_time_ns - self._t0_log) / self.config.speed)

    def due_ns(self) -> int | None:
        if self._pending is None or self.exit_code is not None:
            return None
        if self.config.max:
            return 0  # always due
        return self._due(self._pending)

    def _decode(self, msg: RecordedMessage) -> f.Frame | None:
        """The message's frame, validated as its topic's type; None (counted) if it is bad."""
        try:
            frame_type = spec(msg.topic).frame
            return codec.decode_strict(msg.payload, frame_type)
        except (msgspec.DecodeError, msgspec.ValidationError, f.FrameError, UnknownTopic, ValueError) as exc:
            self.invalid += 1
            if self.invalid in (1, 10, 100) or self.invalid % 1000 == 0:
                log.warning(
                    "%s: skipping an invalid message on %s at log time %d (%s); %d skipped so far",
                    self.reader.path, msg.topic, msg.log_time_ns, exc, self.invalid,
                )
            return None

    def _output(self, msg: RecordedMessage, now_ns: int) -> Output | None:
        frame = self._decode(msg)
        if frame is None:
            return None
        if not self.restamp:
            return (msg.topic, msg.payload)
        shift = now_ns - frame.t_ns
        frame.t_ns = now_ns
        # A frame without a source time (a synthetic take starting at 0) counts as captured now.
        # The shifted time is kept in the u64 range: an absurd time recorded from a hostile frame
        # (issue 17 item 1) would otherwise fail to encode and crash-loop a looping replay; the
        # consumers cope with the absurd time itself.
        frame.src_t_ns = min(max(0, frame.src_t_ns + shift), _U64) if frame.src_t_ns else now_ns
        # Sequence numbers wrap in the u64 range (a recorded seq near 2**64 plus the loop offset).
        seq = (frame.seq + self._seq_offset.get(msg.topic, 0)) & _U64
        self._seq_max[msg.topic] = max(self._seq_max.get(msg.topic, -1), seq)
        frame.seq = seq
        return (msg.topic, frame)

    def on_tick(self, now_ns: int) -> list[Output]:
        out: list[Output] = []
        limit = self.config.batch if self.config.max else 10_000
        taken = 0  # messages taken this turn, invalid ones included (bounds the turn's work)
        while self._pending is not None and taken < limit:
            if not self.config.max and self._due(self._pending) > now_ns:
                break
            taken += 1
            o = self._output(self._pending, now_ns)
            if o is not None:
                out.append(o)
            assert self._iter is not None
            self._pending = next(self._iter, None)
        self.published += len(out)
        if self._pending is None:
            if self.config.loop:
                self.loops += 1
                # Sequence numbers continue across loops so joins by seq stay unambiguous.
                self._seq_offset = {t: m + 1 for t, m in self._seq_max.items()}
                self._restart(now_ns + 1)
            else:
                log.info("replay finished: %d messages", self.published)
                self.exit_code = 0
        return out

    def status(self) -> str:
        return "replaying" if self._pending is not None else "finished"

    def close(self, now_ns: int) -> None:
        self.reader.close()
