"""A subscriber client for tools on a running stack: the latest frame per topic (openpilot's
``SubMaster`` is the model).

``puppet topic``, ``puppet rest capture`` and ``puppet design record`` each used to poll the
bus, decode, and refresh the peer list by hand. :class:`SubMaster` does it once:

- :meth:`SubMaster.update` waits (bounded) for messages, drains every waiting one, decodes and
  validates it (:class:`protocol.codec.FrameDecoder`: a bad frame is counted in ``rejected``,
  never raised) and returns the valid frames, oldest first, each with its arrival time;
- it keeps, per topic, the latest valid frame (``sm[topic]``), the number of messages received
  (``count``, valid or not, as a rate counts them) and their recent arrival times, from which
  :meth:`freq` and :meth:`alive` answer "is it there, is it at rate" against the topic table's
  nominal rate;
- it reads the run directory's announcements again every ``refresh_s`` (a capture that starts
  or restarts after the tool is found without the tool doing anything).

Services do not use it: their runner (:mod:`services.runtime.node`) owns the loop, the drain to
newest and the counters. A tool that also publishes (``design record`` plays clips) passes
``publish=True`` and publishes on :attr:`SubMaster.bus`.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Self

import zmq

from protocol import frames as f
from protocol.codec import FrameDecoder
from protocol.topics import UnknownTopic, spec
from services.runtime.bus import Bus

#: Default seconds between reads of the run directory's peer announcements.
REFRESH_S = 0.25
#: A topic is alive when its last message is at most this many nominal periods old ...
ALIVE_PERIODS = 5.0
#: ... and never less than this many seconds (slow and event-driven topics).
ALIVE_MIN_S = 1.0


@dataclass(frozen=True)
class Received:
    """One valid frame as it arrived."""

    topic: str
    frame: f.Frame
    rx_ns: int  # monotonic arrival time (when the poll returned)


class SubMaster:
    """Subscribes to ``topics`` on the stack in ``run_dir`` (see the module docstring)."""

    def __init__(
        self,
        name: str,
        run_dir: Path,
        topics: Iterable[str],
        *,
        publish: bool = False,
        recv_hwm: int = 10_000,
        window: int = 300,
        refresh_s: float = REFRESH_S,
    ) -> None:
        self.topics = list(dict.fromkeys(topics))
        self.bus = Bus(name, run_dir, self.topics, publish=publish, recv_hwm=recv_hwm)
        self.decoder = FrameDecoder()
        self.refresh_s = refresh_s
        #: The latest valid frame of each topic that had one.
        self.latest: dict[str, f.Frame] = {}
        #: Messages received per topic (valid or not).
        self.count: dict[str, int] = dict.fromkeys(self.topics, 0)
        #: Topics with a valid frame in the last :meth:`update`.
        self.updated: set[str] = set()
        self._arrivals: dict[str, deque[int]] = {t: deque(maxlen=max(2, window)) for t in self.topics}
        self._last_refresh = -math.inf

    # -- receiving

    def refresh(self, force: bool = False) -> int:
        """Connect to newly announced publishers if ``refresh_s`` has passed (or ``force``)."""
        now = time.monotonic()
        if not force and now - self._last_refresh < self.refresh_s:
            return 0
        self._last_refresh = now
        return self.bus.refresh_peers()

    def update(self, timeout_s: float = 0.0) -> list[Received]:
        """Wait up to ``timeout_s`` for a message, then take every waiting one; the valid
        frames, oldest first (empty when nothing arrived)."""
        self.refresh()
        self.updated = set()
        if not self.bus.sub.poll(max(0, math.ceil(timeout_s * 1000)), zmq.POLLIN):
            return []
        rx = time.monotonic_ns()
        out: list[Received] = []
        for topic, payload in self.bus.recv_all():
            if topic in self.count:
                self.count[topic] += 1
                self._arrivals[topic].append(rx)
            frame = self.decoder.decode(topic, payload)
            if frame is None:
                continue
            self.latest[topic] = frame
            self.updated.add(topic)
            out.append(Received(topic, frame, rx))
        return out

    def collect(self, until_ns: int) -> list[Received]:
        """Every valid frame that arrives until the monotonic time ``until_ns``."""
        out: list[Received] = []
        while (left_ns := until_ns - time.monotonic_ns()) > 0:
            out.extend(self.update(min(left_ns / 1e9, self.refresh_s)))
        return out

    def drain(self) -> int:
        """Discard the messages waiting now (that queued up while nobody read); how many."""
        n = 0
        while batch := self.bus.recv_all():
            n += len(batch)
        return n

    # -- checks

    def __getitem__(self, topic: str) -> f.Frame:
        return self.latest[topic]

    def arrivals(self, topic: str) -> list[int]:
        """Monotonic arrival times (ns) of the topic's recent messages, oldest first."""
        return list(self._arrivals[topic])

    def freq(self, topic: str) -> float:
        """Measured rate of the topic (Hz) over its recent messages; 0 with fewer than two."""
        a = self._arrivals[topic]
        if len(a) < 2 or a[-1] <= a[0]:
            return 0.0
        return (len(a) - 1) / ((a[-1] - a[0]) / 1e9)

    def alive(self, topic: str, now_ns: int | None = None) -> bool:
        """Whether the topic's last message is recent: at most :data:`ALIVE_PERIODS` nominal
        periods (the topic table's rate) and at least :data:`ALIVE_MIN_S` seconds old."""
        a = self._arrivals[topic]
        if not a:
            return False
        try:
            rate = spec(topic).rate_hz
        except UnknownTopic:
            rate = 0.0
        limit_s = max(ALIVE_MIN_S, ALIVE_PERIODS / rate) if rate > 0 else ALIVE_MIN_S
        now = time.monotonic_ns() if now_ns is None else now_ns
        return (now - a[-1]) / 1e9 <= limit_s

    @property
    def rejected(self) -> int:
        """Messages dropped because they did not decode or validate."""
        return int(self.decoder.rejected)

    def close(self) -> None:
        self.bus.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["Received", "SubMaster"]
