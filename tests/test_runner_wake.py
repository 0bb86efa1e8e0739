"""A node's ``wake_fd`` (the webcam's "result ready" pipe): the loop runs ``on_tick`` as soon as
the descriptor turns readable, not at the next tick, and never for a descriptor that is not.

The loop here is the real :class:`Runner` with its real ZeroMQ poller on a real pipe; only the
bus is a stand-in (``StubBus``: no inputs, publishes recorded)."""

from __future__ import annotations

import os
import time
from typing import Any

from services.runtime.config import NodeSpec
from services.runtime.node import Declaration, Node
from services.runtime.runner import Runner
from tests.helpers import StubBus


class Woken(Node):
    """No tick schedule of its own: only its wake fd makes it tick."""

    @classmethod
    def declare(cls, config: Any) -> Declaration:
        return Declaration(outputs=["capture.skeleton"], tick_hz=0.0)

    def start(self, now_ns: int) -> None:
        self.r, self.w = os.pipe()
        os.set_blocking(self.r, False)
        self.ticks: list[bytes] = []

    def wake_fd(self) -> int | None:
        return self.r

    def on_tick(self, now_ns: int) -> None:
        try:
            self.ticks.append(os.read(self.r, 4096))  # drained: level-triggered
        except BlockingIOError:
            self.ticks.append(b"")


def test_a_readable_wake_fd_runs_on_tick_at_once_and_only_then() -> None:
    node = Woken("woken", None)
    runner = Runner(node, NodeSpec(name="woken", type="relay", run_dir="", heartbeat_s=0.05),
                    bus=StubBus())  # type: ignore[arg-type]
    runner.begin(time.monotonic_ns())
    runner.turn()  # the first heartbeat; nothing to wake for
    assert node.ticks == []
    for k in range(3):
        os.write(node.w, b"x" * (k + 1))
        runner.turn()
        assert node.ticks[-1] == b"x" * (k + 1), node.ticks  # woken, and it drained the pipe
    n = len(node.ticks)
    for _ in range(3):
        runner.turn()  # nothing written (the pipe was drained): each turn ends at its schedule
    assert len(node.ticks) == n
    os.close(node.r)
    os.close(node.w)
