"""The bus: how a service publishes frames and finds its peers.

Design (documented in the README):

- Every process that publishes binds one XPUB socket: ``ipc://<run_dir>/<name>.sock`` by
  default (loopback by construction), or ``tcp://<host>:<port>`` when the launch file asks.
- It announces the endpoint in ``<run_dir>/peers/<name>.json``. Every subscriber connects one
  SUB socket to every announced endpoint (rescanning the directory a few times a second), plus
  any static endpoints from the launch file (other machines). No broker, so one hop is one hop:
  latency matches raw PUB/SUB.
- Wire format: two-part messages ``[topic, msgpack payload]``. Subscriptions match prefixes in
  ZeroMQ, so the exact topic is checked after receive.
- Slow joiners: the XPUB sees each subscription (XPUB_VERBOSE), so a publisher can wait until the
  subscribers its launch file expects for each topic are really subscribed before it sends the
  first data frame (:meth:`Bus.wait_for_subscribers`).
- Latest-value semantics live in the node loop (drain, keep newest); sockets keep a bounded HWM
  and never block a publisher on a slow subscriber, unless ``nodrop`` is asked for (replay
  ``--max``: as fast as consumers take it).
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections import Counter
from collections.abc import Iterable
from pathlib import Path

import msgspec
import zmq

from protocol import codec
from protocol import frames as f

log = logging.getLogger("services.bus")

#: Longest ipc:// path ZeroMQ accepts (sun_path is 108 bytes with the terminator).
_MAX_IPC_PATH = 100


class Announcement(msgspec.Struct):
    """A peer file: who publishes where."""

    name: str
    endpoint: str
    pid: int


def announce(run_dir: Path, name: str, endpoint: str) -> Path:
    """Write (atomically) the peer file for ``name``."""
    peers = run_dir / "peers"
    peers.mkdir(parents=True, exist_ok=True)
    path = peers / f"{name}.json"
    tmp = peers / f".{name}.{os.getpid()}.tmp"
    tmp.write_bytes(msgspec.json.encode(Announcement(name, endpoint, os.getpid())))
    os.replace(tmp, path)
    return path


def read_peers(run_dir: Path) -> list[Announcement]:
    """Every peer announced in ``run_dir`` (unreadable files are skipped)."""
    out: list[Announcement] = []
    peers = run_dir / "peers"
    if not peers.is_dir():
        return out
    for p in sorted(peers.glob("*.json")):
        try:
            out.append(msgspec.json.decode(p.read_bytes(), type=Announcement))
        except (OSError, msgspec.DecodeError, msgspec.ValidationError):
            continue
    return out


class Bus:
    """One process's connection to the bus: an XPUB to publish, a SUB to receive.

    Parameters
    ----------
    name: the process name (peer file name; never connects to itself).
    run_dir: the stack's run directory, or ``None`` for static endpoints only.
    inputs: topics to subscribe to (exact names; may be empty).
    publish: whether to bind an XPUB at all (pure subscribers like ``topic echo`` don't).
    """

    def __init__(
        self,
        name: str,
        run_dir: Path | None,
        inputs: Iterable[str] = (),
        *,
        publish: bool = True,
        transport: str = "ipc",
        host: str = "127.0.0.1",
        port: int = 0,
        static_peers: Iterable[str] = (),
        recv_hwm: int = 1000,
        send_hwm: int = 1000,
        nodrop: bool = False,
        context: zmq.Context | None = None,
    ) -> None:
        self.name = name
        self.run_dir = run_dir
        self.inputs: set[str] = set(inputs)
        self.ctx = context or zmq.Context.instance()
        self.connected: set[str] = set()
        self._peer_pids: dict[str, int] = {}
        self.sub_counts: Counter[str] = Counter()
        self.sent = 0
        self.send_dropped = 0
        self._peer_file: Path | None = None
        self.endpoint: str | None = None
        self.pub: zmq.Socket | None = None
        if publish:
            self.pub = self.ctx.socket(zmq.XPUB)
            self.pub.setsockopt(zmq.LINGER, 0)
            self.pub.setsockopt(zmq.SNDHWM, send_hwm)
            self.pub.setsockopt(zmq.XPUB_VERBOSE, 1)
            if nodrop:
                self.pub.setsockopt(zmq.XPUB_NODROP, 1)
            self.endpoint = self._bind(transport, host, port)
            if run_dir is not None:
                self._peer_file = announce(run_dir, name, self.endpoint)
        self.sub = self.ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.LINGER, 0)
        self.sub.setsockopt(zmq.RCVHWM, recv_hwm)
        # Reconnect quickly when a peer restarts, capped so a dead peer costs little.
        self.sub.setsockopt(zmq.RECONNECT_IVL, 50)
        self.sub.setsockopt(zmq.RECONNECT_IVL_MAX, 500)
        for topic in self.inputs:
            self.sub.setsockopt(zmq.SUBSCRIBE, topic.encode())
        for ep in static_peers:
            self.connect(ep)
        self.refresh_peers()

    # -- endpoints ------------------------------------------------------------------------------

    def _bind(self, transport: str, host: str, port: int) -> str:
        assert self.pub is not None
        if transport == "ipc" and self.run_dir is not None:
            path = self.run_dir / f"{self.name}.sock"
            if len(str(path)) <= _MAX_IPC_PATH:
                self.run_dir.mkdir(parents=True, exist_ok=True)
                if path.exists():
                    path.unlink()  # a stale socket from a killed predecessor
                ep = f"ipc://{path}"
                self.pub.bind(ep)
                return ep
            log.info("run dir path too long for ipc://; using tcp on %s", host)
        elif transport not in ("ipc", "tcp"):
            raise ValueError(f"unknown bus transport {transport!r}: use 'ipc' or 'tcp'")
        self.pub.bind(f"tcp://{host}:{port if port else '*'}")
        return self.pub.getsockopt(zmq.LAST_ENDPOINT).decode()

    def connect(self, endpoint: str) -> None:
        """Connect the SUB socket to ``endpoint`` (idempotent)."""
        if endpoint in self.connected or endpoint == self.endpoint:
            return
        self.sub.connect(endpoint)
        self.connected.add(endpoint)

    def refresh_peers(self) -> int:
        """Connect to newly announced peers; returns how many were (re)connected.

        A restarted peer binds the same ``ipc://`` path again; ZeroMQ would find it on its next
        reconnect attempt, which backs off up to ``RECONNECT_IVL_MAX``. A changed pid in the peer
        file means a new process, so reconnecting at once is safe and saves that wait.
        """
        if self.run_dir is None or not self.inputs:
            return 0
        added = 0
        for peer in read_peers(self.run_dir):
            if peer.name == self.name:
                continue
            old = self._peer_pids.get(peer.endpoint)
            self._peer_pids[peer.endpoint] = peer.pid
            if peer.endpoint in self.connected and old is not None and old != peer.pid:
                try:
                    self.sub.disconnect(peer.endpoint)
                except zmq.ZMQError:
                    pass
                self.connected.discard(peer.endpoint)
            if peer.endpoint not in self.connected:
                self.connect(peer.endpoint)
                added += 1
        return added

    def subscribe(self, topic: str) -> None:
        """Add an input topic at run time."""
        if topic not in self.inputs:
            self.inputs.add(topic)
            self.sub.setsockopt(zmq.SUBSCRIBE, topic.encode())
            self.refresh_peers()

    # -- publishing -----------------------------------------------------------------------------

    def publish(self, topic: str, frame: f.Frame, *, block_ms: int = 0) -> bool:
        """Encode and send ``frame`` on ``topic``; see :meth:`publish_raw`."""
        return self.publish_raw(topic, codec.encode(frame), block_ms=block_ms)

    def publish_raw(self, topic: str, payload: bytes, *, block_ms: int = 0) -> bool:
        """Send pre-encoded bytes. Never blocks unless ``block_ms`` > 0 (nodrop back-pressure).

        Returns False if the frame was not sent (HWM reached on a nodrop socket).
        """
        if self.pub is None:
            raise RuntimeError(f"{self.name}: this bus endpoint does not publish")
        deadline = time.monotonic() + block_ms / 1000.0
        backoff_s = 0.0001
        while True:
            try:
                self.pub.send_multipart((topic.encode(), payload), flags=zmq.NOBLOCK, copy=False)
                self.sent += 1
                return True
            except zmq.Again:
                now = time.monotonic()
                if now >= deadline:
                    self.send_dropped += 1
                    return False
                # An XPUB always reports POLLOUT (libzmq's distributor has no per-pipe
                # writability), so poll(POLLOUT) returns at once and the wait would busy-spin,
                # starving the very consumers it waits for. Back off briefly instead.
                time.sleep(min(backoff_s, deadline - now))
                backoff_s = min(backoff_s * 2.0, 0.002)
                self.poll_subscriptions()

    def poll_subscriptions(self) -> None:
        """Read pending subscription messages from the XPUB and update ``sub_counts``."""
        if self.pub is None:
            return
        while True:
            try:
                msg = self.pub.recv(flags=zmq.NOBLOCK)
            except zmq.Again:
                return
            if not msg:
                continue
            topic = msg[1:].decode(errors="replace")
            if msg[0] == 1:
                self.sub_counts[topic] += 1
            elif msg[0] == 0 and self.sub_counts[topic] > 0:
                self.sub_counts[topic] -= 1

    def missing_subscribers(self, expected: dict[str, int]) -> dict[str, int]:
        """Topics still short of their expected subscriber count -> how many are missing."""
        self.poll_subscriptions()
        return {t: n - self.sub_counts[t] for t, n in expected.items() if self.sub_counts[t] < n}

    def wait_for_subscribers(
        self, expected: dict[str, int], timeout_s: float, should_stop: "callable[[], bool] | None" = None  # type: ignore[valid-type]
    ) -> dict[str, int]:
        """Wait until every topic has its expected subscribers; returns what is still missing."""
        deadline = time.monotonic() + timeout_s
        missing = self.missing_subscribers(expected)
        while missing and time.monotonic() < deadline:
            if should_stop is not None and should_stop():
                break
            assert self.pub is not None
            self.pub.poll(50, zmq.POLLIN)
            self.refresh_peers()  # our own inputs' publishers may be waiting on us in turn
            missing = self.missing_subscribers(expected)
        return missing

    # -- receiving ------------------------------------------------------------------------------

    def recv_all(self, max_messages: int = 10000) -> list[tuple[str, bytes]]:
        """Every message waiting on the SUB socket (exact-topic filtered), oldest first."""
        out: list[tuple[str, bytes]] = []
        while len(out) < max_messages:
            try:
                parts = self.sub.recv_multipart(flags=zmq.NOBLOCK)
            except zmq.Again:
                break
            if len(parts) != 2:
                out.append(("", b""))  # malformed envelope: the caller counts it
                continue
            topic = parts[0].decode(errors="replace")
            if topic in self.inputs:
                out.append((topic, parts[1]))
        return out

    def close(self, linger_ms: int = 500) -> None:
        """Close sockets and withdraw the peer announcement."""
        if self._peer_file is not None:
            try:
                ann = msgspec.json.decode(self._peer_file.read_bytes(), type=Announcement)
                if ann.pid == os.getpid():
                    self._peer_file.unlink()
            except (OSError, msgspec.DecodeError, msgspec.ValidationError):
                pass
            self._peer_file = None
        if self.pub is not None:
            # Give frames already queued (a replay's last ones) a moment to leave.
            self.pub.close(linger_ms)
        self.sub.close(0)
