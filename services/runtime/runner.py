"""The runner: one service process's loop around a :class:`~services.runtime.node.Node`.

It does the wiring a node never sees: the bus, signal handling (a first SIGINT/SIGTERM asks
for an orderly stop, a second one or SIGUSR1 hurries it), latest-value input draining within
a per-turn budget (or a bounded read-ahead queue), the rate keeper and the node's own
schedule, the 1 Hz heartbeat, log forwarding to ``sys.log``, and a ``close()`` that always
runs. Tests drive it turn by turn (:meth:`Runner.begin`, :meth:`Runner.turn`, with
:meth:`Runner.wait` and :attr:`Runner.clock` replaced); :mod:`services.runtime.entry` runs it
as a process.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from protocol import frames as f
from protocol.codec import FrameDecoder
from protocol.version import PROTOCOL_VERSION
from services.runtime.bus import Bus, CurveKeys
from services.runtime.config import NodeSpec
from services.runtime.node import Node, Outputs, iter_outputs
from services.runtime.rate import RateKeeper

log = logging.getLogger("services.node")

#: How often the "input queue full" warning may repeat.
QUEUE_WARN_S = 5.0
#: Input still handled after a stop request (frames that arrived before it), at most this long.
FINAL_DRAIN_S = 1.0
#: A read-ahead queue's input is read in chunks of this many messages, the clock checked between.
QUEUE_READ_CHUNK = 500


class _Stats:
    """Per-second counters for the heartbeat."""

    def __init__(self) -> None:
        self.frames_in = 0
        self.frames_out = 0
        self.dropped = 0
        self.out_window = 0
        self.in_window = 0
        self.latencies_ms: list[float] = []

    def latency(self, now_ns: int, frame: f.Frame) -> None:
        if frame.src_t_ns and len(self.latencies_ms) < 10000:
            self.latencies_ms.append((now_ns - frame.src_t_ns) / 1e6)


class Runner:
    """Runs one node on the bus until it finishes or is told to stop."""

    def __init__(self, node: Node, spec: NodeSpec, bus: Bus | None = None) -> None:
        self.node = node
        self.spec = spec
        self.decl = node.declare(node.config)
        run_dir = Path(spec.run_dir) if spec.run_dir else None
        self.bus = bus or Bus(
            spec.name,
            run_dir,
            self.decl.inputs.keys(),
            transport=spec.transport,
            host=spec.host,
            port=spec.port,
            static_peers=spec.static_peers,
            recv_hwm=self.decl.recv_hwm,
            nodrop=self.decl.nodrop,
            curve=CurveKeys.load(spec.curve) if spec.curve is not None else None,
        )
        self.decoder = FrameDecoder(logging.getLogger(f"{spec.name}.decode"))
        self.stop_requested = False
        self.closing = False  # close() has begun: signals only hurry it from here on
        self.stats = _Stats()
        self.hb_seq = 0
        self.log_seq = 0
        self.bridge: Any = None
        #: The loop's clock (tests drive :meth:`turn` with a fake one).
        self.clock: Callable[[], int] = time.monotonic_ns
        #: Input taken off the socket but not handled yet: what a turn's budget left over (at
        #: most ``drain_max`` messages), or the read-ahead queue (``queue_max``).
        self.backlog: collections.deque[tuple[str, bytes]] = collections.deque()
        self.backlog_bytes = 0
        #: Messages dropped because the read-ahead queue was full.
        self.queue_drops = 0
        self._queue_warned_ns: int | None = None
        self._queue_drops_warned = 0
        self._latest = frozenset(t for t, p in self.decl.inputs.items() if p == "latest")
        #: The node's byte-level screen, when it has one (most nodes do not: no call per message).
        self._node_screen = node.screen if type(node).screen is not Node.screen else None
        self._hb: RateKeeper | None = None
        self._peers: RateKeeper | None = None
        self._tick: RateKeeper | None = None
        self._last_hb = 0
        self._pollers: dict[bool, Any] = {}  # with the input socket or not -> its zmq.Poller
        self._wake: int | None = None  # the node's wake_fd, asked once at begin
        self._woken = False

    def request_stop(self, *_: object) -> None:
        """Signal handler: the first signal asks for an orderly stop; a second one hurries it
        (:attr:`Node.hurry`), and, while the loop is stuck (a hung tick), raises SystemExit so
        ``close()`` still runs. Once ``close()`` has begun no signal interrupts it."""
        if self.stop_requested:
            self.node.hurry = True
            if not self.closing:
                raise SystemExit(1)
            return
        self.stop_requested = True

    def request_hurried_stop(self, *_: object) -> None:
        """SIGUSR1 handler (the supervisor after a second Ctrl-C): stop, hurried."""
        self.node.hurry = True
        if self.stop_requested and not self.closing:
            raise SystemExit(1)
        self.stop_requested = True

    # -- publishing ---------------------------------------------------------------------------

    def publish(self, outs: Outputs, now_ns: int) -> None:
        block = 2000 if self.decl.nodrop else 0
        for topic, item in iter_outputs(outs):
            if isinstance(item, (bytes, bytearray, memoryview)):
                ok = self.bus.publish_raw(topic, bytes(item), block_ms=block)
            else:
                if item.t_ns == 0:
                    item.t_ns = now_ns
                self.stats.latency(now_ns, item)
                ok = self.bus.publish(topic, item, block_ms=block)
            if ok:
                self.stats.frames_out += 1
                self.stats.out_window += 1

    def heartbeat(self, now_ns: int, lag_ms: float, window_s: float) -> None:
        lat = self.stats.latencies_ms
        hb = f.Heartbeat(
            seq=self.hb_seq,
            t_ns=now_ns,
            service=self.spec.name,
            pid=os.getpid(),
            state=self.node.status(),
            protocol_version=PROTOCOL_VERSION,
            frames_in=self.stats.frames_in,
            frames_out=self.stats.frames_out,
            rejected=self.decoder.rejected,
            dropped=self.stats.dropped,
            loop_lag_ms=max(0.0, lag_ms),
            # A sink (recorder) reports the rate it takes frames in; everything else its output.
            rate_hz=(self.stats.out_window if self.decl.outputs else self.stats.in_window)
            / window_s
            if window_s > 0
            else 0.0,
            latency_ms=statistics.median(lat) if lat else -1.0,
            refused=sum(getattr(self.node, "refusals", {}).values()),
        )
        self.hb_seq += 1
        self.stats.out_window = 0
        self.stats.in_window = 0
        self.stats.latencies_ms = []
        self.bus.publish("sys.heartbeat", hb)

    def forward_logs(self, now_ns: int) -> None:
        if self.bridge is None:
            return
        while self.bridge.pending:
            level, msg = self.bridge.pending.popleft()
            self.bus.publish(
                "sys.log",
                f.Log(seq=self.log_seq, t_ns=now_ns, service=self.spec.name, level=level, message=msg[:4000]),
            )
            self.log_seq += 1

    # -- input --------------------------------------------------------------------------------

    def handle_inputs(self, now_ns: int, deadline_ns: int | None = None) -> int:
        """Take input off the socket and hand it to the node, within this turn's budget.

        At most ``drain_max`` messages are read (with a read-ahead queue, in chunks of
        :data:`QUEUE_READ_CHUNK` until the deadline); handling stops once the clock reaches
        ``deadline_ns`` (default: ``drain_ms`` from now), after at least one message. What is
        left waits in :attr:`backlog` for the next turn. Latest-value topics keep only their
        newest frame, also over what the backlog still holds. Returns the messages handled.
        """
        decl = self.decl
        clock = self.clock
        t0 = clock()
        if deadline_ns is None:
            deadline_ns = now_ns + int(decl.drain_ms * 1e6)
        queued = decl.queue_max > 0
        room = decl.drain_max if queued else decl.drain_max - len(self.backlog)
        if queued:
            # A read-ahead queue reads a large budget (the recorder's is 5000 messages): in
            # chunks, stopping at the deadline, so a process starved of CPU (a nice recorder on
            # a busy machine) still gets round to its heartbeat.
            fresh = []
            while room > 0:
                batch = self.bus.recv_all(min(room, QUEUE_READ_CHUNK))
                fresh.extend(batch)
                room -= len(batch)
                if len(batch) < QUEUE_READ_CHUNK or now_ns + (clock() - t0) >= deadline_ns:
                    break
        else:
            fresh = self.bus.recv_all(room) if room > 0 else []
        if fresh:
            self.stats.frames_in += len(fresh)
            self.stats.in_window += len(fresh)
            if not queued:
                # (A read-ahead queue takes bytes as they come: what it drops when full costs
                # nothing more, and what it keeps is screened when it is decoded.)
                fresh = self._screen(fresh)
            if self._latest and fresh:
                fresh = self._keep_latest(fresh)
            if queued:
                fresh = self._admit(fresh, now_ns)
            self.backlog.extend(fresh)
            self.backlog_bytes += sum(len(p) for _, p in fresh)
        done = 0
        now = now_ns
        while self.backlog:
            topic, payload = self.backlog.popleft()
            self.backlog_bytes -= len(payload)
            self._dispatch(topic, payload, now)
            done += 1
            now = now_ns + (clock() - t0)  # on the caller's timeline (tests pass made-up times)
            if now >= deadline_ns:
                break
        return done

    def _screen(self, msgs: list[tuple[str, bytes]]) -> list[tuple[str, bytes]]:
        """Drop what the bytes alone show to be refused, counted with its reason and never
        decoded: the decoder's checks (size, not a msgpack map), then the node's own
        (:meth:`Node.screen`). Runs before latest-value selection, so garbage arriving after a
        good frame of a latest-value topic cannot displace it."""
        decoder = self.decoder
        node_screen = self._node_screen
        kept: list[tuple[str, bytes]] = []
        for m in msgs:
            topic, payload = m
            if not topic:
                kept.append(m)  # a malformed envelope: _dispatch counts it
            elif decoder.screen(topic, payload):
                if node_screen is not None:
                    reason = node_screen(topic, payload)
                    if reason is not None:
                        self.node.refuse(reason, topic, "refused from its bytes, not decoded")
                        continue
                kept.append(m)
        return kept

    def _keep_latest(self, msgs: list[tuple[str, bytes]]) -> list[tuple[str, bytes]]:
        """Latest-value semantics: of several frames of one topic waiting, keep the newest."""
        newest: dict[str, int] = {}
        for i, (t, _) in enumerate(msgs):
            if t in self._latest:
                newest[t] = i
        if not newest:
            return msgs
        replaced: set[str] = set()
        if self.backlog:
            # A frame of the topic still waiting (at most one: every batch is deduplicated)
            # takes the newest payload in its place in line; moving it to the back instead
            # would starve the topic behind a flood of others.
            for j, (t, old) in enumerate(self.backlog):
                if t in newest:
                    payload = msgs[newest[t]][1]
                    self.backlog[j] = (t, payload)
                    self.backlog_bytes += len(payload) - len(old)
                    replaced.add(t)
        kept = [m for i, m in enumerate(msgs) if m[0] not in newest or (newest[m[0]] == i and m[0] not in replaced)]
        self.stats.dropped += len(msgs) - len(kept)
        return kept

    def _admit(self, msgs: list[tuple[str, bytes]], now_ns: int) -> list[tuple[str, bytes]]:
        """What of ``msgs`` fits in the read-ahead queue; the rest is dropped and counted."""
        decl = self.decl
        count, size = len(self.backlog), self.backlog_bytes
        limit_bytes = decl.queue_max_bytes or (1 << 62)
        kept: list[tuple[str, bytes]] = []
        for m in msgs:
            n = len(m[1])
            if count >= decl.queue_max or size + n > limit_bytes:
                continue
            kept.append(m)
            count += 1
            size += n
        dropped = len(msgs) - len(kept)
        if dropped:
            self.queue_drops += dropped
            self.stats.dropped += dropped
            self._warn_queue_full(now_ns)
        return kept

    def _warn_queue_full(self, now_ns: int) -> None:
        last = self._queue_warned_ns
        if last is not None and now_ns - last < QUEUE_WARN_S * 1e9:
            return
        self._queue_warned_ns = now_ns
        new = self.queue_drops - self._queue_drops_warned
        self._queue_drops_warned = self.queue_drops
        log.warning(
            "input queue full (%d messages, %.1f MiB; limits %d, %.0f MiB): dropped %d messages%s "
            "[%d dropped so far]; the service cannot keep up with its input (a flood, or too little CPU)",
            len(self.backlog), self.backlog_bytes / 2**20, self.decl.queue_max,
            (self.decl.queue_max_bytes or 0) / 2**20, new,
            "" if last is None else f" in the last {(now_ns - last) / 1e9:.0f} s", self.queue_drops,
        )

    def _dispatch(self, topic: str, payload: bytes, now_ns: int) -> None:
        if not topic:
            self.decoder.reject("malformed", "?", "message without [topic, payload] parts")
            return
        frame = self.decoder.decode(topic, payload)
        if frame is None:
            return
        if frame.src_t_ns and not self.decl.outputs:
            self.stats.latency(now_ns, frame)
        if self.decl.raw_inputs:
            self.publish(self.node.on_raw(topic, payload, frame, now_ns), now_ns)
        else:
            self.publish(self.node.on_frame(topic, frame, now_ns), now_ns)

    # -- the loop -----------------------------------------------------------------------------

    def begin(self, now: int) -> None:
        """Start the node and its schedule (heartbeat, peer rescans, ticks) at ``now``."""
        self.publish(self.node.start(now), now)
        self._wake = self.node.wake_fd()
        hb_period = self.spec.heartbeat_s
        self._hb = RateKeeper(1.0 / hb_period, now - int(hb_period * 1e9))  # first one at once
        self._peers = RateKeeper(5.0, now)
        self._tick = RateKeeper(self.decl.tick_hz, now) if self.decl.tick_hz > 0 else None
        self._last_hb = now

    def next_due_ns(self) -> int:
        """When the node's schedule (a tick, its own ``due_ns``, the heartbeat) next falls due."""
        assert self._hb is not None
        due = self._hb.next_ns
        if self._tick is not None:
            due = min(due, self._tick.next_ns)
        node_due = self.node.due_ns()
        if node_due is not None:
            due = min(due, node_due)
        return due

    def wait(self, timeout_ns: int, poll: bool = True) -> None:
        """Wait up to ``timeout_ns`` for input (``poll``), or sleep that long (tests replace it
        to advance a fake clock)."""
        timeout_ms = max(0.0, timeout_ns / 1e6)
        # A paced node (poll=False) waits for its schedule, not for input: only its wake fd may
        # end that wait early.
        with_input = bool(self.bus.inputs and poll)
        if with_input or self._wake is not None:
            poller = self._pollers.get(with_input)
            if poller is None:
                import zmq

                poller = self._pollers[with_input] = zmq.Poller()
                if with_input:
                    poller.register(self.bus.sub, zmq.POLLIN)
                if self._wake is not None:
                    poller.register(self._wake, zmq.POLLIN)
            events = dict(poller.poll(int(timeout_ms)))  # what pyzmq does with a float
            if self._wake is not None and events.get(self._wake):
                self._woken = True
        elif timeout_ms > 0:
            time.sleep(timeout_ms / 1000.0)

    def turn(self) -> None:
        """One loop turn: wait for input or the next due time, handle input within the budget,
        then whatever of the schedule is due. The schedule is checked on a fresh clock after
        the input, and the input stops when it falls due, so input never holds it up by more
        than about one frame's handling."""
        hb, peers, tick = self._hb, self._peers, self._tick
        assert hb is not None and peers is not None
        clock = self.clock
        budget_ns = int(self.decl.drain_ms * 1e6)
        now = clock()
        due = self.next_due_ns()
        if self.decl.pace_input:
            self.wait(min(due, peers.next_ns) - now, poll=False)
            now = clock()
            self.handle_inputs(now, now + budget_ns)
        else:
            self.wait(0 if self.backlog else min(due, peers.next_ns) - now)
            now = clock()
            self.handle_inputs(now, min(now + budget_ns, self.next_due_ns()))
        now = clock()
        node_due = self.node.due_ns()
        woken, self._woken = self._woken, False
        if ((tick is not None and tick.due(now)) or (node_due is not None and node_due <= now)) or woken:
            self.publish(self.node.on_tick(now), now)
        if peers.due(now):
            self.bus.refresh_peers()
            self.bus.poll_subscriptions()
        if hb.due(now):
            lag = tick.reset_lag() if tick is not None else hb.reset_lag()
            self.heartbeat(now, lag, (now - self._last_hb) / 1e9)
            self._last_hb = now
            self.forward_logs(now)

    def run(self) -> int:
        """The service loop; returns the process exit code."""
        clock = self.clock
        expected = dict(self.spec.expect_subscribers)
        code = 0
        try:
            names = list(self.spec.expect_subscriber_names)
            if expected or names:
                missing = self.bus.wait_for_subscribers(
                    expected, self.spec.wait_subscribers_s, lambda: self.stop_requested, names
                )
                if missing:
                    log.warning(
                        "started without all expected subscribers (missing %s); "
                        "their first frames may be lost",
                        ", ".join(f"{t} x{n}" for t, n in sorted(missing.items())),
                    )
            self.begin(clock())
            while not self.stop_requested and self.node.exit_code is None:
                self.turn()
            if self.stop_requested:
                # Frames that arrived before the stop signal are still processed (for a bounded
                # time: a flood must not hold the stop up).
                end = clock() + int(FINAL_DRAIN_S * 1e9)
                while clock() < end and self.handle_inputs(clock(), end):
                    pass
            if self.node.exit_code is not None:
                code = self.node.exit_code
        except Exception:
            log.exception("service failed")
            code = 1
        finally:
            self.closing = True
            now = clock()
            try:
                self.publish(self.node.close(now), now)
            except Exception:
                log.exception("close() failed")
                code = code or 1
            if self.queue_drops:
                log.warning("input queue: %d messages dropped in all (queue full)", self.queue_drops)
            with contextlib.suppress(Exception):  # shutting down anyway
                self.heartbeat(now, 0.0, 1.0)
                self.forward_logs(now)
            self.bus.close()
        return code
