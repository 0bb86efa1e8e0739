"""Input budgets under a flood (issue 17 item 10), on a fake clock: no sockets, no sleeps.

A stand-in bus supplies an endless flood and charges fake time for every message read; the
node (or the decoder) charges fake time for every frame handled. The runner's loop
(:meth:`Runner.turn`) is then driven on that clock, so "a due tick is not delayed by queued
garbage" is a statement about the loop's logic, not about how busy the test machine is.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from protocol import codec
from protocol import frames as f
from services.runtime.config import NodeSpec
from services.runtime.node import Declaration, Node
from services.runtime.runner import Runner
from tests.faultstack import PUPPET
from tests.helpers import StubBus, skeleton

READ_NS = 1_000  # fake cost of taking one message off the socket
MS = 1_000_000


class FakeClock:
    def __init__(self, t: int = 10**12) -> None:
        self.t = t

    def __call__(self) -> int:
        return self.t

    def advance(self, ns: float) -> None:
        self.t += max(0, int(ns))


class FloodBus(StubBus):
    """An endless flood: every read returns as many messages as asked for."""

    def __init__(self, clock: FakeClock, inputs: Any, messages: list[tuple[str, bytes]]) -> None:
        super().__init__()
        self.clock = clock
        self.inputs = frozenset(inputs)
        self.messages = messages
        self.k = 0
        self.reads: list[int] = []

    def stamp(self) -> int:
        return self.clock()

    def recv_all(self, max_messages: int = 10000) -> list[tuple[str, bytes]]:
        self.reads.append(max_messages)
        self.clock.advance(READ_NS * max_messages)
        out = [self.messages[(self.k + i) % len(self.messages)] for i in range(max_messages)]
        self.k += max_messages
        return out

    def times(self, topic: str) -> list[int]:
        return [t for top, _, t in self.published if top == topic]


class Costly(Node):
    """Every input frame costs ``FRAME_NS`` (valid, but the work is wasted: a flood)."""

    FRAME_NS = 200_000
    clock: FakeClock

    @classmethod
    def declare(cls, config: Any) -> Declaration:
        return Declaration(inputs={"capture.skeleton": "all"}, outputs=["mapping.direct"], tick_hz=100.0)

    def on_frame(self, topic: str, frame: f.Frame, now_ns: int) -> None:
        self.clock.advance(self.FRAME_NS)

    def on_tick(self, now_ns: int) -> None:
        self.ticks.append(now_ns)


def drive(runner: Runner, clock: FakeClock, seconds: float) -> None:
    runner.clock = clock
    runner.wait = lambda timeout_ns, poll=True: clock.advance(timeout_ns)  # type: ignore[method-assign]
    runner.begin(clock())
    end = clock() + int(seconds * 1e9)
    while clock() < end:
        runner.turn()


def gaps(ts: list[int]) -> list[int]:
    return [b - a for a, b in itertools.pairwise(ts)]


@pytest.mark.parametrize("garbage", ["valid", "undecodable"])
def test_a_flood_does_not_delay_a_due_tick_or_heartbeat(garbage: str) -> None:
    clock = FakeClock()
    node = Costly("costly", None)
    node.clock = clock
    node.ticks = []  # type: ignore[attr-defined]
    payload = codec.encode(skeleton(1)) if garbage == "valid" else b"\xc1junk"
    bus = FloodBus(clock, ["capture.skeleton"], [("capture.skeleton", payload)])
    runner = Runner(node, NodeSpec(name="costly", type="relay", run_dir="", heartbeat_s=1.0), bus=bus)  # type: ignore[arg-type]
    if garbage == "undecodable":
        decode = runner.decoder.decode

        def costly_decode(topic: str, data: bytes) -> Any:
            clock.advance(Costly.FRAME_NS)
            return decode(topic, data)

        runner.decoder.decode = costly_decode  # type: ignore[method-assign]
    drive(runner, clock, 3.0)
    decl = runner.decl
    # Work per turn is bounded: at most drain_max messages read, the backlog never over it.
    assert max(bus.reads) <= decl.drain_max
    assert len(runner.backlog) <= decl.drain_max
    # One turn may overrun a due time by reading one budget and handling one frame, no more.
    bound = decl.drain_max * READ_NS + Costly.FRAME_NS + 10_000
    ticks = node.ticks  # type: ignore[attr-defined]
    assert len(ticks) >= 295  # 100 Hz for 3 s
    assert max(gaps(ticks)) <= 10 * MS + bound
    hbs = bus.times("sys.heartbeat")
    assert len(hbs) >= 3
    assert max(gaps(hbs)) <= 1000 * MS + bound
    # The flood was taken in all the while, and counted.
    handled = runner.decoder.accepted + runner.decoder.rejected
    assert handled > 5000
    if garbage == "undecodable":
        assert runner.decoder.rejected == handled


def test_handle_inputs_stops_at_its_deadline_and_keeps_the_rest_for_the_next_turn() -> None:
    clock = FakeClock()
    node = Costly("costly", None)
    node.clock = clock
    bus = FloodBus(clock, ["capture.skeleton"], [("capture.skeleton", codec.encode(skeleton(1)))])
    runner = Runner(node, NodeSpec(name="costly", type="relay", run_dir=""), bus=bus)  # type: ignore[arg-type]
    runner.clock = clock
    now = clock()
    done = runner.handle_inputs(now, now + 2 * MS)
    # 1000 read (1 ms of fake time), then 200 us a frame until the deadline 2 ms after now.
    assert bus.reads == [1000]
    assert done == 5
    assert len(runner.backlog) == 995
    # The next turn handles the backlog first and reads only what fits beside it.
    now = clock()
    runner.handle_inputs(now, now)  # a due tick: one frame, then it stops
    assert bus.reads == [1000, 5] and len(runner.backlog) == 999
    assert runner.stats.frames_in == 1005


# -- the servo --------------------------------------------------------------------------------


class FakeServoBus:
    """The servo bus as the tick uses it; remembers when goals were written (fake clock)."""

    is_open = True

    def __init__(self, clock: FakeClock) -> None:
        self.clock = clock
        self.writes: list[int] = []
        self.stats = SimpleNamespace(errors=0, last_error="", as_dict=dict)

    def write_goals(self, goals: dict[int, int]) -> bool:
        self.clock.advance(300_000)  # a sync write on the wire
        self.writes.append(self.clock())
        return True

    def read_telemetry(self, ids: Any) -> Any:
        self.clock.advance(1_000_000)
        return SimpleNamespace(readings={}, missing=[])

    def broadcast_watchdog(self, ms: int) -> None:
        pass


def test_servo_goal_writes_keep_their_schedule_under_a_flood(monkeypatch: pytest.MonkeyPatch) -> None:
    from services.servo.node import ServoNode, ServoServiceConfig

    clock = FakeClock(time.monotonic_ns())
    monkeypatch.setattr(time, "monotonic_ns", clock)  # the servo stamps its writes with it
    node = ServoNode("servo", ServoServiceConfig(puppet=str(PUPPET)))
    hw = FakeServoBus(clock)
    node.bus = hw  # type: ignore[assignment]
    node.start = lambda now_ns: []  # type: ignore[method-assign]  # brought up by hand, below
    node.core.start(clock(), node.core.limiter.pos.copy())
    node._last_write_ns = clock()
    rogue = f.CreaturePose(seq=1, t_ns=5, dof_set="rogue", values=[0.0] * 12)
    flood = [("creature.pose", codec.encode(rogue)), ("sys.estop", b"\xc1junk"), ("sys.estop", b"\x92\x01")]
    bus = FloodBus(clock, ["creature.pose", "sys.estop"], flood)
    runner = Runner(node, NodeSpec(name="servo", type="servo", run_dir="", heartbeat_s=1.0), bus=bus)  # type: ignore[arg-type]
    decode = runner.decoder.decode

    def costly_decode(topic: str, data: bytes) -> Any:
        clock.advance(20_000)  # 20 us a frame (were they all decoded: 32 a turn, 0.64 ms)
        return decode(topic, data)

    runner.decoder.decode = costly_decode  # type: ignore[method-assign]
    drive(runner, clock, 2.0)
    decl = runner.decl
    assert decl.pace_input and decl.drain_max == 32
    assert max(bus.reads) <= decl.drain_max
    period = 10 * MS  # mammoth.toml: 100 Hz
    # A write is late by at most one input budget (drain_ms) plus one frame and its own tick.
    bound = int(decl.drain_ms * MS) + decl.drain_max * READ_NS + 20_000 + 1_300_000
    assert len(hw.writes) >= 195
    assert max(gaps(hw.writes)) <= period + bound
    assert max(gaps(bus.times("sys.heartbeat"))) <= 1000 * MS + bound
    assert runner.decoder.rejected > 1000  # the undecodable e-stops, counted
    # The rogue's poses: refused from their bytes (no DOF-set id of this rig), never decoded.
    assert node.refusals["wrong_rig"] == node.core.counters.wrong_rig > 1000


# -- the recorder -----------------------------------------------------------------------------


def test_recorder_queue_is_bounded_and_counts_its_drops(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    from services.recorder.node import QUEUE_MAX, QUEUE_MAX_BYTES, RecorderConfig, RecorderNode

    cfg = RecorderConfig(output=str(tmp_path / "r.mcap"), topics=["capture.skeleton"])
    real = RecorderNode.declare(cfg)
    assert real.queue_max == QUEUE_MAX > 0 and real.queue_max_bytes == QUEUE_MAX_BYTES > 0
    assert real.recv_hwm <= 10_000 and QUEUE_MAX_BYTES <= 32 * 2**20

    clock = FakeClock()
    node = RecorderNode("rec", cfg)
    payload = codec.encode(skeleton(3, 7))
    bus = FloodBus(clock, ["capture.skeleton"], [("capture.skeleton", payload)])
    runner = Runner(node, NodeSpec(name="rec", type="recorder", run_dir=""), bus=bus)  # type: ignore[arg-type]
    runner.clock = clock
    # Small bounds, so the test is quick: 300 messages, or fewer if their bytes reach the limit.
    max_bytes = 200 * len(payload)
    runner.decl = dataclasses.replace(runner.decl, queue_max=300, queue_max_bytes=max_bytes, drain_ms=1.0)
    on_raw = node.on_raw

    def slow_write(*args: Any) -> None:
        clock.advance(100_000)  # the writer takes 10 frames a millisecond
        on_raw(*args)

    node.on_raw = slow_write  # type: ignore[method-assign]
    node.start(clock())
    caplog.set_level(logging.WARNING, logger="services.node")
    handled = 0
    for _ in range(50):
        handled += runner.handle_inputs(clock())
        assert len(runner.backlog) <= 200  # the byte limit is the tighter one here
        assert runner.backlog_bytes <= max_bytes
    received = runner.stats.frames_in
    # Read in chunks, each turn's reading stopping at its deadline (1 ms: two chunks of 500 us
    # of fake read time), not the whole drain_max (5000: 5 ms) at once.
    from services.runtime.runner import QUEUE_READ_CHUNK

    assert received == sum(bus.reads) == 50 * 2 * QUEUE_READ_CHUNK < 50 * runner.decl.drain_max
    assert max(bus.reads) == QUEUE_READ_CHUNK
    assert runner.queue_drops == received - handled - len(runner.backlog) > 0
    assert runner.stats.dropped == runner.queue_drops
    full = [r for r in caplog.records if "input queue full" in r.getMessage()]
    assert len(full) == 1  # rate-limited: the fake clock moved less than 5 s
    clock.advance(6e9)
    handled += runner.handle_inputs(clock())
    full = [r for r in caplog.records if "input queue full" in r.getMessage()]
    assert len(full) == 2 and "dropped so far" in full[-1].getMessage()
    runner.heartbeat(clock(), 0.0, 1.0)
    hb = next(fr for top, fr, _ in bus.published if top == "sys.heartbeat")
    assert isinstance(hb, f.Heartbeat) and hb.dropped == runner.queue_drops
    node.close(clock())
    assert node.writer is not None and node.writer.messages_written == handled
