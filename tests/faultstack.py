"""A whole puppetry stack under the supervisor, watched from the test process (fault and soak tests).

:func:`pipeline_launch` writes the launch text: replay (looping the process-replay input at real
time) -> mapping, classify, blend -> recorder, optionally the servo service on the fake bus and
the browser stage. :class:`Watcher` is a bus subscriber in the test process: it records, per
topic, every frame's arrival time and ``seq``, and every heartbeat by service and pid, so a test
can say "the new process's first heartbeat came at t" or "creature.pose frames arrived after t".
Every wait is bounded (:meth:`Watcher.wait`), pumping the bus while it waits.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zmq

from protocol import frames as f
from protocol.codec import FrameDecoder
from services.runtime.bus import Bus

REPO = Path(__file__).resolve().parent.parent
DATA = REPO / "tests" / "data" / "puppetry"
PROFILE = DATA / "mammoth.puppet"
TAKE = DATA / "input.mcap"  # 31 s of a naive user's mammoth performance at 30 Hz
PUPPET = REPO / "hw" / "dynamixel" / "puppets" / "mammoth.toml"


def service_table(
    name: str, type_: str, config: dict[str, Any], *, after: Iterable[str] = (), extra: str = ""
) -> str:
    """One ``[services.NAME]`` table (config values: str, int, float, bool, dict of those)."""

    def lit(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {lit(x)}" for k, x in v.items()) + " }"
        return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'

    lines = [f"[services.{name}]", f'type = "{type_}"']
    deps = list(after)
    if deps:
        lines.append("after = [" + ", ".join(f'"{d}"' for d in deps) + "]")
    if extra:
        lines.append(extra.strip())
    lines.append(f"[services.{name}.config]")
    lines += [f"{k} = {lit(v)}" for k, v in config.items()]
    return "\n".join(lines) + "\n"


def pipeline_launch(
    out_dir: Path | None,
    *,
    name: str = "faults",
    heartbeat_s: float = 0.2,
    heartbeat_timeout_s: float = 1.0,
    start_timeout_s: float = 15.0,
    stop_timeout_s: float = 6.0,
    wait_subscribers_s: float = 3.0,
    servos: dict[str, dict[str, Any]] | None = None,
    stage: bool = False,
    service_extra: str = "",
    recorder_flush_s: float = 0.2,
    recording: Path | None = None,
    take: Path = TAKE,
    replay: dict[str, Any] | None = None,
    replay_extra: str | None = None,
    configs: dict[str, dict[str, Any]] | None = None,
    capture: bool = False,
) -> str:
    """The launch text of the full pipeline; recordings go to ``out_dir/rec-{time}.mcap``.

    ``out_dir`` None leaves the recorder out; ``recording`` names its file exactly instead.
    ``servos`` maps servo service names to their ``fakebus_options`` (each gets its own fake bus
    with the default mammoth puppet's 12 servos). ``service_extra`` is added to every service
    table (restart policy keys), ``replay_extra`` (default: ``service_extra``) to the replay's.
    ``recorder_flush_s`` bounds what a killed recorder loses (the demo runs the default, 0.5 s).
    The replay plays ``take`` in a loop unless ``replay`` (extra replay config) says otherwise;
    ``configs`` adds config keys to the mapping, classify and blend services by name.
    ``capture`` plays the take through a capture service named ``capture`` (``source =
    "replay"``, as launch/demo.toml does: conditioned once there) instead of a bare replay
    service; ``replay`` then holds its replay options (``speed``, ``loop``, ``topics``).
    """
    text = f"""
[launch]
name = "{name}"
heartbeat_s = {heartbeat_s}
heartbeat_timeout_s = {heartbeat_timeout_s}
start_timeout_s = {start_timeout_s}
stop_timeout_s = {stop_timeout_s}
wait_subscribers_s = {wait_subscribers_s}

"""
    consumers = ["mapping", "classify", "blend"]
    if out_dir is not None or recording is not None:
        output = recording if recording is not None else out_dir / "rec-{time}.mcap"  # type: ignore[operator]
        text += service_table(
            "recorder", "recorder", {"output": str(output), "flush_interval_s": recorder_flush_s},
            extra=service_extra,
        )
        consumers.insert(0, "recorder")
    for svc in ("mapping", "classify", "blend"):
        cfg_svc = {"profile": str(PROFILE), **(configs or {}).get(svc, {})}
        text += service_table(svc, svc, cfg_svc, extra=service_extra)
    for svc, opts in (servos or {}).items():
        cfg: dict[str, Any] = {"puppet": str(PUPPET), "profile": str(PROFILE), "fakebus": 12}
        if opts:
            cfg["fakebus_options"] = opts
        text += service_table(svc, "servo", cfg, extra=service_extra)
        consumers.append(svc)
    if stage:
        text += service_table("stage", "stage", {"profile": str(PROFILE), "port": 0}, extra=service_extra)
        consumers.append("stage")
    # The replay starts once every consumer is up, so its first frame reaches all of them.
    if capture:
        opts = {"path": str(take), "loop": True, **(replay or {})}
        return text + service_table(
            "capture", "capture", {"source": "replay", "replay": opts}, after=consumers,
            extra=service_extra if replay_extra is None else replay_extra,
        )
    text += service_table(
        "replay", "replay", {"file": str(take), "loop": True, **(replay or {})}, after=consumers,
        extra=service_extra if replay_extra is None else replay_extra,
    )
    return text


@dataclass
class Arrivals:
    """Frames of one topic as the watcher received them."""

    t_ns: list[int] = field(default_factory=list)  # arrival (CLOCK_MONOTONIC)
    seq: list[int] = field(default_factory=list)
    frames: list[f.Frame] = field(default_factory=list)

    def count_after(self, t_ns: int) -> int:
        """Frames that arrived after ``t_ns``."""
        return sum(1 for t in self.t_ns if t > t_ns)


class Watcher:
    """A subscriber on a stack's bus in the test process.

    ``keep`` names topics whose decoded frames are kept (others: arrival times and seqs only).
    ``static_peers`` instead of a run directory watches only those endpoints (one service).
    """

    def __init__(
        self,
        run_dir: Path | None,
        topics: Iterable[str],
        *,
        keep: Iterable[str] = (),
        static_peers: Iterable[str] = (),
        name: str = "_watch",
    ) -> None:
        self.bus = Bus(
            name, run_dir, topics, publish=False, static_peers=static_peers, recv_hwm=100_000
        )
        self.keep = set(keep)
        self.decoder = FrameDecoder()
        self.topics: dict[str, Arrivals] = defaultdict(Arrivals)
        #: (service, pid) -> arrival of its first heartbeat
        self.first_hb: dict[tuple[str, int], int] = {}
        #: service -> its newest heartbeat
        self.last_hb: dict[str, f.Heartbeat] = {}
        self._poller = zmq.Poller()
        self._poller.register(self.bus.sub, zmq.POLLIN)
        self._next_refresh = 0

    def pump(self, timeout_ms: float = 0.0) -> None:
        """Take in everything waiting (waiting up to ``timeout_ms`` for the first message)."""
        now = time.monotonic_ns()
        if now >= self._next_refresh:
            # A restarted publisher announces a new pid: reconnect at once (see Bus.refresh_peers).
            self.bus.refresh_peers()
            self._next_refresh = now + 100_000_000
        if timeout_ms > 0:
            self._poller.poll(int(timeout_ms))
        for topic, payload in self.bus.recv_all():
            t = time.monotonic_ns()
            frame = self.decoder.decode(topic, payload) if topic else None
            if frame is None:
                continue
            if isinstance(frame, f.Heartbeat):
                self.first_hb.setdefault((frame.service, frame.pid), t)
                self.last_hb[frame.service] = frame
            arr = self.topics[topic]
            arr.t_ns.append(t)
            arr.seq.append(frame.seq)
            if topic in self.keep:
                arr.frames.append(frame)

    def wait(self, cond: Callable[[], Any], timeout_s: float, what: str | Callable[[], str]) -> Any:
        """Pump until ``cond()`` is truthy (returned); AssertionError after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            self.pump(10.0)
            value = cond()
            if value:
                return value
            if time.monotonic() > deadline:
                msg = what() if callable(what) else what
                raise AssertionError(f"timed out after {timeout_s} s waiting for {msg}")

    def close(self) -> None:
        """Close the sockets."""
        self.bus.close()
