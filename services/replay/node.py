"""The replay service: a recording's frames back onto the bus.

Pacing (real time, a speed factor, or ``max``: as fast as the consumers take it, the publisher
socket applying back-pressure instead of dropping, so a recorder downstream gets every frame),
restamping and loops are :class:`protocol.playback.Playback`'s; this node publishes what it
returns. By default a real-time replay acts as a live capture (restamped, so downstream latency
is meaningful), while ``max`` (or ``restamp = false``) publishes the recorded bytes unchanged.

Bad input never stops the replay: a message that does not decode or validate is skipped and
counted (``invalid``), and damaged chunks are skipped by the reader (``damaged_chunks``), each
with a rate-limited warning.
"""

from __future__ import annotations

import logging
from typing import Any

import msgspec

from protocol.playback import Playback, check_replayable, selected_topics
from protocol.recording import RecordingReader
from services.runtime.node import Declaration, Node, Output

log = logging.getLogger("services.replay")

__all__ = ["ReplayConfig", "ReplayNode", "check_replayable", "selected_topics"]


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
        self.playback = Playback(
            self.reader, self.topics, speed=config.speed, max_rate=config.max, loop=config.loop,
            restamp=self.restamp, batch=config.batch,
        )

    @property
    def loops(self) -> int:
        return self.playback.loops

    @property
    def published(self) -> int:
        return self.playback.played

    @property
    def invalid(self) -> int:
        return self.playback.invalid

    @classmethod
    def declare(cls, config: Any) -> Declaration:
        with RecordingReader(config.file) as reader:
            topics = selected_topics(reader, config.topics)
            check_replayable(reader, topics)
        return Declaration(outputs=topics, nodrop=bool(config.max), tick_hz=0.0)

    def start(self, now_ns: int) -> None:
        self.playback.start(now_ns + int(self.config.start_delay_s * 1e9))
        log.info("replaying %s (%s) topics %s", self.reader.path, self.mode(), ", ".join(self.topics))

    def mode(self) -> str:
        return self.playback.mode()

    def due_ns(self) -> int | None:
        if self.exit_code is not None:
            return None
        return self.playback.due_ns()

    def on_tick(self, now_ns: int) -> list[Output]:
        out: list[Output] = list(self.playback.step(now_ns))
        if self.playback.finished:
            log.info("replay finished: %d messages", self.published)
            self.exit_code = 0
        return out

    def status(self) -> str:
        return "finished" if self.playback.finished else "replaying"

    def close(self, now_ns: int) -> None:
        self.reader.close()
