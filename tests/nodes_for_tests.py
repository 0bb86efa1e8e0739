"""Small node types for supervisor tests (registered as ``test.*`` by tests/conftest.py).

- ``test.ticker`` publishes valid ``Skeleton`` frames with ``seq`` counting up from 0, and can be
  told to crash (an exception: exit code 1) after N frames, to hang (block inside a tick, so it
  stops heartbeating) after N ticks, or to finish (exit code 0) after its frames.
- ``test.sink`` subscribes to ``capture.skeleton`` (every frame, not latest-only) and appends
  each received ``seq`` to a file, flushing each line; it can finish after N frames.
- ``test.relay`` republishes each input frame on another topic, and can stop publishing after N
  frames while it goes on receiving and heartbeating (a stalled service).

Both can append ``start NAME T_NS`` / ``close NAME T_NS`` lines (CLOCK_MONOTONIC, comparable
across processes) to an events file, so tests can check start and stop order.
"""

from __future__ import annotations

import os
import signal
import time
from typing import IO

import msgspec

from protocol import frames as f
from services.runtime.node import Declaration, InputPolicy, Node, Outputs


def _event(path: str, what: str, name: str, now_ns: int) -> None:
    """Append one line; O_APPEND keeps lines from several processes whole."""
    if not path:
        return
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        os.write(fd, f"{what} {name} {now_ns}\n".encode())
    finally:
        os.close(fd)


def skeleton(seq: int, now_ns: int) -> f.Skeleton:
    """A valid skeleton frame (15 joints at the origin, full confidence)."""
    return f.Skeleton(
        seq=seq,
        src_t_ns=now_ns,
        source="test",
        pos=[0.0] * (3 * f.NUM_JOINTS),
        conf=[1.0] * f.NUM_JOINTS,
        flags=f.SKEL_TRACKED,
    )


class TickerConfig(msgspec.Struct, forbid_unknown_fields=True):
    """``test.ticker`` options."""

    rate_hz: float = 50.0
    topic: str = "capture.skeleton"
    count: int = 0  # frames to publish; 0 = no limit
    finish: bool = False  # exit 0 once ``count`` frames are out
    crash_after: int = -1  # raise (exit code 1) once this many frames are out; -1 = never
    exit_with: int = -1  # with crash_after: exit with this code instead of raising
    hang_after_ticks: int = -1  # block forever in this tick; -1 = never
    events: str = ""  # events file (start/close lines); "" = none


class TickerNode(Node):
    """Publishes numbered skeleton frames at ``rate_hz``."""

    Config = TickerConfig

    def __init__(self, name: str, config: TickerConfig, launch_text: str = "") -> None:
        super().__init__(name, config, launch_text)
        self.cfg = config
        self.seq = 0
        self.ticks = 0

    @classmethod
    def declare(cls, config: TickerConfig) -> Declaration:
        if config.rate_hz <= 0:
            raise ValueError("rate_hz must be positive")
        return Declaration(outputs=[config.topic], tick_hz=config.rate_hz)

    def start(self, now_ns: int) -> Outputs:
        _event(self.cfg.events, "start", self.name, now_ns)
        return None

    def on_tick(self, now_ns: int) -> Outputs:
        cfg = self.cfg
        if cfg.hang_after_ticks >= 0 and self.ticks >= cfg.hang_after_ticks:
            # A hung service: no more heartbeats. Restore SIGTERM's default so the parent-death
            # signal still ends it if the supervisor is killed (tests must leave no orphans);
            # SIGINT stays with the runtime, so an orderly stop has to escalate to SIGKILL.
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            while True:
                time.sleep(3600)
        self.ticks += 1
        if cfg.crash_after >= 0 and self.seq >= cfg.crash_after and cfg.exit_with >= 0:
            self.exit_code = cfg.exit_with
            return None
        if cfg.crash_after >= 0 and self.seq >= cfg.crash_after:
            raise RuntimeError(f"test crash after {self.seq} frames")
        if cfg.count and self.seq >= cfg.count:
            if cfg.finish:
                self.exit_code = 0
            return None
        frame = skeleton(self.seq, now_ns)
        self.seq += 1
        return [(cfg.topic, frame)]

    def close(self, now_ns: int) -> Outputs:
        _event(self.cfg.events, "close", self.name, now_ns)
        return None


class SinkConfig(msgspec.Struct, forbid_unknown_fields=True):
    """``test.sink`` options."""

    file: str = ""  # seqs received, one per line; "" = don't write
    topic: str = "capture.skeleton"
    count: int = 0  # exit 0 after this many frames; 0 = run until stopped
    events: str = ""


class SinkNode(Node):
    """Records the ``seq`` of every frame it receives."""

    Config = SinkConfig

    def __init__(self, name: str, config: SinkConfig, launch_text: str = "") -> None:
        super().__init__(name, config, launch_text)
        self.cfg = config
        self.received = 0
        self._fh: IO[str] | None = None

    @classmethod
    def declare(cls, config: SinkConfig) -> Declaration:
        # "all": the test counts frames, so latest-value dropping must not hide losses.
        return Declaration(inputs={config.topic: "all"})

    def start(self, now_ns: int) -> Outputs:
        _event(self.cfg.events, "start", self.name, now_ns)
        if self.cfg.file:
            self._fh = open(self.cfg.file, "a", encoding="utf-8")  # noqa: SIM115 - closed in close()
        return None

    def on_frame(self, topic: str, frame: f.Frame, now_ns: int) -> Outputs:
        if self._fh is not None:
            self._fh.write(f"{frame.seq}\n")
            self._fh.flush()
        self.received += 1
        if self.cfg.count and self.received >= self.cfg.count:
            self.exit_code = 0
        return None

    def close(self, now_ns: int) -> Outputs:
        if self._fh is not None:
            self._fh.close()
            self._fh = None
        _event(self.cfg.events, "close", self.name, now_ns)
        return None


class RelayConfig(msgspec.Struct, forbid_unknown_fields=True):
    """``test.relay`` options."""

    topic: str = "capture.skeleton"
    out: str = "r/capture.skeleton"
    stall_after: int = -1  # publish nothing more after this many frames; -1 = never
    also: str = ""  # a second input, taken in but never relayed (like a blend's coupled input)


class RelayNode(Node):
    """Republishes its input; with ``stall_after`` it stalls (alive, heartbeating, silent)."""

    Config = RelayConfig

    def __init__(self, name: str, config: RelayConfig, launch_text: str = "") -> None:
        super().__init__(name, config, launch_text)
        self.cfg = config
        self.received = 0

    @classmethod
    def declare(cls, config: RelayConfig) -> Declaration:
        inputs: dict[str, InputPolicy] = {config.topic: "all"}
        if config.also:
            inputs[config.also] = "all"
        return Declaration(inputs=inputs, outputs=[config.out])

    def on_frame(self, topic: str, frame: f.Frame, now_ns: int) -> Outputs:
        if topic != self.cfg.topic:
            return None
        self.received += 1
        if 0 <= self.cfg.stall_after < self.received:
            return None
        return [(self.cfg.out, skeleton(self.received - 1, now_ns))]
