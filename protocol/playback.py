"""Playing a recording back in time: pacing, restamping and sequence numbers across loops.

One pure piece (it takes ``now_ns``; no sockets, no clock reads) shared by the replay service
(:mod:`services.replay.node`, which publishes what it returns) and the replay skeleton source
(:mod:`hw.sources.replay`, which hands the skeletons to the capture service).

Modes:

- real time (``speed`` 1.0, or a factor): each message is due when its recorded log time,
  relative to the first message and divided by ``speed``, has elapsed since :meth:`start`;
- ``max``: always due, ``batch`` messages a step (the caller applies back-pressure).

Restamping (``restamp``): each frame's ``t_ns`` becomes the step's ``now_ns`` and its
``src_t_ns`` shifts by the same amount, so a replay acts as a live capture and downstream
latency is meaningful; sequence numbers continue across loops. Without restamping the recorded
bytes are returned unchanged, byte for byte.

Bad input never stops a playback: a message that does not decode as its topic's frame type, or
fails validation (a NaN, a wrong length), is skipped and counted (:attr:`Playback.invalid`),
with a rate-limited warning; damaged chunks are skipped by the reader.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator

import msgspec

from protocol import codec
from protocol import frames as f
from protocol.recording import RecordedMessage, RecordingReader
from protocol.topics import UnknownTopic, is_known, spec, split_namespace

log = logging.getLogger("protocol.playback")

_U64 = 2**64 - 1  # the largest frame time or seq msgpack carries
#: What one step returns per message: the topic and the restamped frame, or the recorded bytes.
Played = tuple[str, "f.Frame | bytes"]


def selected_topics(reader: RecordingReader, wanted: list[str]) -> list[str]:
    """Topics of the recording to play (``wanted`` or all known non-system topics)."""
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


class Playback:
    """A recording's messages on ``topics``, due at their recorded pace (module docstring)."""

    def __init__(
        self,
        reader: RecordingReader,
        topics: list[str],
        *,
        speed: float = 1.0,
        max_rate: bool = False,
        loop: bool = False,
        restamp: bool = True,
        batch: int = 256,
    ) -> None:
        if not speed > 0:
            raise ValueError(f"replay speed must be positive, got {speed}")
        self.reader = reader
        self.topics = topics
        self.speed = float(speed)
        self.max_rate = max_rate
        self.loop = loop
        self.restamp = restamp
        self.batch = batch
        self._iter: Iterator[RecordedMessage] | None = None
        self._pending: RecordedMessage | None = None
        self._t0_log = 0
        self._t0_wall = 0
        self._seq_offset: dict[str, int] = {}
        self._seq_max: dict[str, int] = {}
        self.loops = 0
        self.played = 0
        self.invalid = 0  # recorded messages skipped because they do not decode or validate

    def start(self, now_ns: int) -> None:
        """Start (or restart) at the first message; it is due at ``now_ns``."""
        self._iter = self.reader.messages(self.topics)
        self._pending = next(self._iter, None)
        if self._pending is None:
            raise ValueError(f"{self.reader.path} holds no messages on {self.topics}")
        self._t0_log = self._pending.log_time_ns
        self._t0_wall = now_ns

    @property
    def finished(self) -> bool:
        """Every message played (never, with ``loop``)."""
        return self._iter is not None and self._pending is None

    def mode(self) -> str:
        return "max" if self.max_rate else f"x{self.speed:g}"

    def _due(self, msg: RecordedMessage) -> int:
        return self._t0_wall + int((msg.log_time_ns - self._t0_log) / self.speed)

    def due_ns(self) -> int | None:
        """When the next message is due (0 in max mode); None when finished or not started."""
        if self._pending is None:
            return None
        return 0 if self.max_rate else self._due(self._pending)

    def _decode(self, msg: RecordedMessage) -> f.Frame | None:
        """The message's frame, validated as its topic's type; None (counted) if it is bad."""
        try:
            return codec.decode_strict(msg.payload, spec(msg.topic).frame)
        except (msgspec.DecodeError, msgspec.ValidationError, f.FrameError, UnknownTopic, ValueError) as exc:
            self.invalid += 1
            if self.invalid in (1, 10, 100) or self.invalid % 1000 == 0:
                log.warning(
                    "%s: skipping an invalid message on %s at log time %d (%s); %d skipped so far",
                    self.reader.path, msg.topic, msg.log_time_ns, exc, self.invalid,
                )
            return None

    def _output(self, msg: RecordedMessage, now_ns: int) -> Played | None:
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

    def step(self, now_ns: int) -> list[Played]:
        """The messages due by ``now_ns`` (at most ``batch`` in max mode, 10,000 otherwise)."""
        out: list[Played] = []
        limit = self.batch if self.max_rate else 10_000
        taken = 0  # messages taken this step, invalid ones included (bounds the step's work)
        while self._pending is not None and taken < limit:
            if not self.max_rate and self._due(self._pending) > now_ns:
                break
            taken += 1
            o = self._output(self._pending, now_ns)
            if o is not None:
                out.append(o)
            assert self._iter is not None
            self._pending = next(self._iter, None)
        self.played += len(out)
        if self._pending is None and self.loop:
            self.loops += 1
            # Sequence numbers continue across loops so joins by seq stay unambiguous.
            self._seq_offset = {t: m + 1 for t, m in self._seq_max.items()}
            self.start(now_ns + 1)
        return out
