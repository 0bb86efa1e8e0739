"""The recorder service: every recorded topic of the topic table into one MCAP file.

It keeps the exact bytes that arrived (after validating them: a frame that does not decode is
counted and not written, so a recording always replays). The file is written in chunks that
reach the disk at least every ``flush_interval_s``, so a recorder killed with SIGKILL leaves a
file readable up to its last complete chunk.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import msgspec

from protocol import frames as f
from protocol.recording import RecordingWriter
from protocol.topics import TOPICS, with_namespace
from services.runtime.node import Declaration, Node

log = logging.getLogger("services.recorder")

#: The recorder's input bounds: messages waiting in its socket (per publisher), and its
#: read-ahead queue in messages and payload bytes. A show's whole stack sends a few hundred
#: messages a second, so the queue holds tens of seconds of it.
RECV_HWM = 10_000
QUEUE_MAX = 20_000
QUEUE_MAX_BYTES = 16 * 2**20


class RecorderConfig(msgspec.Struct, forbid_unknown_fields=True):
    """``[services.<name>.config]`` of a recorder."""

    output: str = "recordings/{launch}-{time}.mcap"
    topics: list[str] = []  # empty: every topic the table marks as recorded
    namespaces: list[str] = msgspec.field(default_factory=lambda: [""])  # e.g. ["", "p2"]
    flush_interval_s: float = 0.5
    # Start a new file after this long (0 = never). Bounds a long show's recorder memory (the
    # MCAP writer keeps one index entry per chunk until the file is closed) and the size of
    # any one file; each file is complete and indexed on its own.
    split_s: float = 300.0


def recorded_topics(config: RecorderConfig) -> list[str]:
    """The exact topic names the recorder subscribes to."""
    bases = config.topics or [t.name for t in TOPICS.values() if t.recorded]
    return [with_namespace(ns, b) for ns in config.namespaces for b in bases]


def output_path(template: str, launch: str) -> Path:
    """Expand ``{time}`` and ``{launch}`` in the output template."""
    return Path(template.format(time=time.strftime("%Y%m%d-%H%M%S"), launch=launch or "puppet"))


def unused_path(path: Path) -> Path:
    """``path``, or ``path`` with ``-1``, ``-2``, ... before its suffix if that file exists.

    A recorder restarted by the supervisor (within a second, so ``{time}`` expands to the same
    name; or a template without ``{time}``) must not truncate the file its killed predecessor
    left: that file is the recording up to the crash.
    """
    candidate = path
    n = 0
    while candidate.exists():
        n += 1
        candidate = path.with_name(f"{path.stem}-{n}{path.suffix}")
    return candidate


class RecorderNode(Node):
    """Writes every frame it receives, as received."""

    Config = RecorderConfig

    def __init__(self, name: str, config: RecorderConfig, launch_text: str = "") -> None:
        super().__init__(name, config, launch_text)
        self.path = output_path(config.output, self.run_name or name)
        self.writer: RecordingWriter | None = None
        self.files: list[Path] = []
        self.opened_ns = 0

    def start(self, now_ns: int) -> None:
        self._open(now_ns)

    def _open(self, now_ns: int) -> None:
        self.path = unused_path(output_path(self.config.output, self.run_name or self.name))
        self.path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"recorder": self.name}
        if self.launch_text:
            meta["launch"] = self.launch_text
        if self.files:
            meta["continues"] = self.files[-1].name
        self.writer = RecordingWriter(self.path, meta, flush_interval_s=self.config.flush_interval_s)
        self.opened_ns = now_ns
        self.files.append(self.path)
        log.info("recording to %s", self.path)

    @classmethod
    def declare(cls, config: Any) -> Declaration:
        return Declaration(
            inputs={t: "all" for t in recorded_topics(config)},
            raw_inputs=True,
            # Input is read ahead into a bounded queue (issue 17 item 10: a flood took a
            # recorder with a 100k-message socket queue from 26 to 115 MB, for good): a burst
            # the writer cannot take at once waits there, and what does not fit is dropped and
            # counted (the heartbeat's ``dropped``, a warning at most every 5 s).
            recv_hwm=RECV_HWM,
            drain_max=5000,
            queue_max=QUEUE_MAX,
            queue_max_bytes=QUEUE_MAX_BYTES,
            tick_hz=2.0,  # lets the writer push out a chunk on time even when traffic is low
        )

    def on_raw(self, topic: str, payload: bytes, frame: f.Frame, now_ns: int) -> None:
        assert self.writer is not None
        self.writer.write(topic, payload, log_time_ns=now_ns, publish_time_ns=frame.t_ns, sequence=frame.seq)

    def on_tick(self, now_ns: int) -> None:
        if self.writer is None:
            return
        if self.config.split_s > 0 and now_ns - self.opened_ns >= self.config.split_s * 1e9:
            self.writer.close()
            log.info("wrote %s (%d messages); continuing in a new file", self.path, self.writer.messages_written)
            self._open(now_ns)
            return
        self.writer.flush()

    def status(self) -> str:
        return "recording"

    def close(self, now_ns: int) -> None:
        if self.writer is None:
            return
        self.writer.close()
        log.info("wrote %s (%d messages)", self.path, self.writer.messages_written)
