"""The capture service: a skeleton source onto the bus, one clean stream per performer.

``source`` picks the adapter (:mod:`hw.sources`): ``openni2`` (NiTE2 user tracker), ``osc``
(NI mate / OSCeleton), ``webcam`` (an RGB camera or a video file through MediaPipe pose, in a
worker process of its own), ``file`` (BVH or skeleton CSV in real time) or ``replay`` (a
recording's skeletons, through the replay service's logic). Each has its own option table
(``[services.capture.config.osc]`` and so on).

Per stream the service:

- **selects** who it follows. One stream (default): ``performer = "closest"`` follows the tracked
  user nearest the sensor (torso depth) *when the stream acquires*, and stays with that user
  while they are tracked -- switching to whoever steps closer would make the creature jump
  between people; ``"first"`` the earliest-seen user; a number, that source user id only.
  Several streams (``namespace_per_performer``): each tracked user gets its own stream
  ``<ns>/capture.skeleton`` (``ns`` from ``namespaces``, default ``p<id>``). With
  ``assign = "slot"`` (default) stream ids 1..``performers`` are handed out in order of arrival,
  and a user arriving while a stream is lost takes that stream first: trackers give a person who
  walked out and back a new id, and the person should get their creature back. With
  ``assign = "source"`` the stream id is the source's user id (OSCeleton user, NiTE id).
- **conditions** every frame with :class:`puppetry.conditioning.JointConditioner` (missing and
  low-confidence joints extrapolated, then held and flagged ``SKEL_EXTRAPOLATED``/``SKEL_STALE``),
  so no NaN is ever published. This is the one place a frame is conditioned (issue 15): every
  frame carries ``age_s``, per joint the time since it was observed (0 = observed, > 0 = the
  position is the conditioner's estimate), and mapping and classify take the positions as given.
- **loss**: a user the source reports lost, or silent for ``lost_timeout_s``, turns its stream
  lost: frames flagged ``SKEL_LOST`` holding the last published pose with confidence 0, at
  ``lost_rate_hz``, so every consumer keeps seeing its performer's stream and holds.
- **re-acquisition**: the conditioner alone would resume at the new positions in one frame (it
  fills missing joints, it does not smooth found ones; checked in the tests), so the stream
  crossfades linearly from the held pose to the tracked one over ``reacquire_blend_s``.

A source that cannot open because a library, NiTE or the device is missing
(:class:`hw.sources.base.SourceUnavailable`) makes the service log what is missing and exit with
:data:`hw.sources.base.EXIT_SOURCE_UNAVAILABLE` (4), before publishing anything: it never
fabricates frames. Streams that never saw a tracked user publish nothing.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np

from hw.sources.base import EXIT_SOURCE_UNAVAILABLE, RawSkeleton, SkeletonSource, SourceUnavailable
from hw.sources.file import FileOptions
from hw.sources.openni2 import OpenNI2Options
from hw.sources.replay import ReplayOptions
from hw.sources.webcam import WebcamOptions
from protocol import frames as f
from protocol.topics import with_namespace
from puppetry.conditioning import ConditionerConfig, JointConditioner
from puppetry.human import INDEX, NUM_JOINTS
from services.runtime.node import Declaration, Node, Output

log = logging.getLogger("services.capture")

SOURCES = ("openni2", "osc", "webcam", "file", "replay")
TOPIC = "capture.skeleton"


class OscConfig(msgspec.Struct, forbid_unknown_fields=True):
    """Mirror of :class:`hw.sources.osc.OscOptions`, so configs validate without python-osc."""

    host: str = "127.0.0.1"
    port: int = 7110
    joint_map: dict[str, str] = {}
    units: str = "m"
    convention: str = "openni"
    scale: list[float] = msgspec.field(default_factory=lambda: [1.0, 1.0, 1.0])
    offset: list[float] = msgspec.field(default_factory=lambda: [0.0, 0.0, 0.0])
    rate_hz: float = 30.0
    default_conf: float = 1.0


class CaptureConfig(msgspec.Struct, forbid_unknown_fields=True):
    """``[services.<name>.config]`` of a capture service."""

    source: str
    performer: str = "closest"  # one stream: "closest", "first" or a source user id
    performer_id: int = 0  # one stream: the Skeleton.performer it publishes
    namespace: str = ""  # one stream: topic namespace ("" = capture.skeleton)
    namespace_per_performer: bool = False
    performers: int = 2  # several streams: how many (ids 1..N unless namespaces lists them)
    namespaces: dict[str, str] = {}  # several streams: performer id -> namespace (default p<id>)
    assign: str = "slot"  # several streams: "slot" (arrival order) or "source" (source user id)
    tick_hz: float = 60.0  # loop rate; scheduled sources (file, replay) are also served on time
    lost_timeout_s: float = 0.5  # a tracked user silent this long is lost
    lost_rate_hz: float = 2.0  # rate of SKEL_LOST frames while lost
    reacquire_blend_s: float = 0.3  # crossfade from the held pose on re-acquisition
    min_conf: float = 0.3
    max_extrapolate_s: float = 0.5
    velocity_decay_s: float = 0.15
    max_speed_mps: float = 5.0
    openni2: OpenNI2Options = msgspec.field(default_factory=OpenNI2Options)
    osc: OscConfig = msgspec.field(default_factory=OscConfig)
    file: FileOptions = msgspec.field(default_factory=FileOptions)
    replay: ReplayOptions = msgspec.field(default_factory=ReplayOptions)
    webcam: WebcamOptions = msgspec.field(default_factory=WebcamOptions)

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"capture source must be one of {', '.join(SOURCES)}, got {self.source!r}")
        if self.assign not in ("slot", "source"):
            raise ValueError(f"capture assign must be 'slot' or 'source', got {self.assign!r}")
        if self.performer not in ("closest", "first") and not self.performer.isdigit():
            raise ValueError(f"capture performer must be 'closest', 'first' or a user id, got {self.performer!r}")
        for k in self.namespaces:
            if not k.isdigit() or not 0 <= int(k) <= 255:
                raise ValueError(f"capture namespaces keys are performer ids 0..255, got {k!r}")
        if self.performers < 1 or self.performers > 255:
            raise ValueError("capture performers must lie in 1..255")
        if self.tick_hz <= 0 or self.lost_rate_hz <= 0:
            raise ValueError("capture tick_hz and lost_rate_hz must be positive")


def stream_ids(cfg: CaptureConfig) -> list[int]:
    """Performer ids of the streams (several-streams mode)."""
    if cfg.namespaces:
        return sorted(int(k) for k in cfg.namespaces)
    return list(range(1, cfg.performers + 1))


def stream_topic(cfg: CaptureConfig, sid: int) -> str:
    """The topic of stream ``sid``."""
    if not cfg.namespace_per_performer:
        return with_namespace(cfg.namespace, TOPIC)
    return with_namespace(cfg.namespaces.get(str(sid), f"p{sid}"), TOPIC)


def make_source(cfg: CaptureConfig) -> SkeletonSource:
    """The configured source, not yet opened (optional dependencies imported here)."""
    if cfg.source == "openni2":
        from hw.sources.openni2 import OpenNI2Source

        return OpenNI2Source(cfg.openni2)
    if cfg.source == "osc":
        from hw.sources.osc import OscOptions, OscSource

        return OscSource(msgspec.convert(msgspec.to_builtins(cfg.osc), OscOptions))
    if cfg.source == "webcam":
        from hw.sources.webcam import WebcamSource

        return WebcamSource(cfg.webcam)
    if cfg.source == "file":
        from hw.sources.file import FileSource

        return FileSource(cfg.file)
    from hw.sources.replay import ReplaySource

    return ReplaySource(cfg.replay)


def distance(raw: RawSkeleton) -> float:
    """How far a user is from the sensor: torso depth, else the median depth of valid joints."""
    v = raw.valid
    t = INDEX["torso"]
    if v[t]:
        return float(raw.positions[t, 2])
    if np.any(v):
        return float(np.median(raw.positions[v, 2]))
    return float("inf")


@dataclass
class Stream:
    """One output stream: its conditioner, sequence and loss/blend state."""

    sid: int
    topic: str
    performer: int
    cond: JointConditioner
    seq: int = 0
    user: int | None = None  # the source user it follows
    state: str = "idle"  # idle (never tracked), tracked, lost
    last_pos: np.ndarray | None = None
    last_age: np.ndarray | None = None  # age_s of the last tracked frame
    last_input_ns: int = 0
    last_lost_pub_ns: int = 0
    blend_from: np.ndarray | None = None
    blend_t0_ns: int = 0
    lost_since_ns: int = 0
    published: int = 0
    lost_frames: int = 0
    reacquired: int = 0


@dataclass
class UserSeen:
    """What the selector knows about one source user."""

    last_ns: int
    dist: float
    tracked: bool
    first_ns: int


@dataclass
class CaptureCore:
    """Selection, conditioning, loss and re-acquisition: the pure part of the service.

    ``step(now_ns, raws)`` takes the source's records and returns the frames to publish.
    """

    cfg: CaptureConfig
    streams: dict[int, Stream] = field(default_factory=dict)
    users: dict[int, UserSeen] = field(default_factory=dict)

    def __post_init__(self) -> None:
        c = self.cfg
        cc = ConditionerConfig(
            min_conf=c.min_conf,
            max_extrapolate_s=c.max_extrapolate_s,
            velocity_decay_s=c.velocity_decay_s,
            max_speed_mps=c.max_speed_mps,
        )
        ids = stream_ids(c) if c.namespace_per_performer else [0]
        for sid in ids:
            perf = sid if c.namespace_per_performer else c.performer_id
            self.streams[sid] = Stream(sid, stream_topic(c, sid), perf, JointConditioner(cc))

    @property
    def topics(self) -> list[str]:
        """Every output topic."""
        return [s.topic for s in self.streams.values()]

    # -- selection -----------------------------------------------------------------------------

    def _stream_for(self, uid: int, now_ns: int) -> Stream | None:
        """The stream ``uid``'s records go to (binding it if it may take one), or None."""
        for s in self.streams.values():
            if s.user == uid:
                return s
        c = self.cfg
        if not c.namespace_per_performer:
            s = self.streams[0]
            if s.user is not None and s.state == "tracked":
                return None  # the stream follows someone else, who is still tracked
            if c.performer.isdigit():
                ok = uid == int(c.performer)
            else:
                ok = uid == self._choose(now_ns)
            if ok:
                s.user = uid
                return s
            return None
        if c.assign == "source":
            own = self.streams.get(uid)
            if own is not None and (own.user is None or own.state != "tracked"):
                own.user = uid
                return own
            return None
        # Slot: a lost stream first (the person who walked out and back), then an unused one.
        lost = [s for s in self.streams.values() if s.state == "lost"]
        idle = [s for s in self.streams.values() if s.state == "idle" and s.user is None]
        for group in (sorted(lost, key=lambda s: s.lost_since_ns), sorted(idle, key=lambda s: s.sid)):
            if group:
                group[0].user = uid
                return group[0]
        return None

    def _choose(self, now_ns: int) -> int | None:
        """The user a single stream should take up now."""
        # Users seen tracked in the last 0.2 s: sources deliver users in separate polls (OSC
        # frames complete one by one), so "closest" compares everyone currently in view.
        window = 200_000_000
        cands = [(u, seen) for u, seen in self.users.items() if seen.tracked and now_ns - seen.last_ns <= window]
        if not cands:
            return None
        if self.cfg.performer == "first":
            return min(cands, key=lambda c: (c[1].first_ns, c[0]))[0]
        return min(cands, key=lambda c: (c[1].dist, c[0]))[0]

    # -- frames ----------------------------------------------------------------------------------

    def _frame(
        self, s: Stream, now_ns: int, src_ns: int, pos: np.ndarray, conf: np.ndarray, flags: int, source: str,
        age: np.ndarray,
    ) -> Output:
        fr = f.Skeleton(
            seq=s.seq,
            t_ns=now_ns,
            src_t_ns=max(0, int(src_ns)),
            performer=s.performer,
            source=source[:128],
            pos=[float(v) for v in pos.reshape(-1)],
            conf=[float(v) for v in np.clip(conf, 0.0, 1.0)],
            flags=flags,
            age_s=age.tolist(),
        )
        s.seq += 1
        s.published += 1
        return (s.topic, fr)

    def _lost_frame(self, s: Stream, now_ns: int) -> Output:
        assert s.last_pos is not None
        s.last_lost_pub_ns = now_ns
        s.lost_frames += 1
        # Every joint is an estimate now (the held pose), older by the time since the last input.
        held_s = max(0.0, (now_ns - s.last_input_ns) / 1e9)
        age = (s.last_age if s.last_age is not None else np.zeros(NUM_JOINTS)) + held_s
        return self._frame(s, now_ns, now_ns, s.last_pos, np.zeros(NUM_JOINTS), f.SKEL_LOST, f"{self.cfg.source}:lost", age)

    def _go_lost(self, s: Stream, now_ns: int, out: list[Output]) -> None:
        if s.state != "tracked":
            return
        s.state = "lost"
        s.lost_since_ns = now_ns
        s.blend_from = None
        if s.user is not None and s.user in self.users:
            self.users[s.user].tracked = False
        s.user = None if self.cfg.namespace_per_performer or not self.cfg.performer.isdigit() else s.user
        if s.last_pos is not None:
            out.append(self._lost_frame(s, now_ns))

    def _tracked(self, s: Stream, raw: RawSkeleton, now_ns: int, out: list[Output]) -> None:
        pos, conf, flags = s.cond.step(raw.t_ns / 1e9, raw.positions, raw.conf)
        if flags & f.SKEL_LOST:  # tracked, but not one usable joint: as good as lost
            self._go_lost(s, now_ns, out)
            return
        if s.state == "lost" and s.last_pos is not None and self.cfg.reacquire_blend_s > 0:
            s.blend_from = s.last_pos.copy()
            s.blend_t0_ns = raw.t_ns
            s.reacquired += 1
        if s.blend_from is not None:
            a = (raw.t_ns - s.blend_t0_ns) / (self.cfg.reacquire_blend_s * 1e9)
            a = min(1.0, max(0.0, a))
            pos = (1.0 - a) * s.blend_from + a * pos
            if a >= 1.0:
                s.blend_from = None
        s.state = "tracked"
        s.last_input_ns = now_ns
        s.last_pos = pos
        s.last_age = age = s.cond.ages(raw.t_ns / 1e9)
        out.append(self._frame(s, now_ns, raw.t_ns, pos, conf, flags, raw.source or self.cfg.source, age))

    def step(self, now_ns: int, raws: list[RawSkeleton]) -> list[Output]:
        """Records in, frames out (see the module docstring)."""
        out: list[Output] = []
        for raw in raws:
            seen = self.users.get(raw.performer)
            d = distance(raw) if raw.tracked else float("inf")
            if seen is None:
                seen = self.users[raw.performer] = UserSeen(now_ns, d, raw.tracked, now_ns)
            seen.last_ns, seen.tracked = now_ns, raw.tracked and bool(np.any(raw.valid))
            if raw.tracked:
                seen.dist = d
        for raw in raws:
            if not raw.tracked:
                for s in self.streams.values():
                    if s.user == raw.performer:
                        self._go_lost(s, now_ns, out)
                continue
            target = self._stream_for(raw.performer, now_ns)
            if target is not None:
                self._tracked(target, raw, now_ns, out)
        timeout = int(self.cfg.lost_timeout_s * 1e9)
        lost_period = int(1e9 / self.cfg.lost_rate_hz)
        for s in self.streams.values():
            if s.state == "tracked" and now_ns - s.last_input_ns > timeout:
                self._go_lost(s, now_ns, out)
            elif s.state == "lost" and s.last_pos is not None and now_ns - s.last_lost_pub_ns >= lost_period:
                out.append(self._lost_frame(s, now_ns))
        # Forget users long gone, so the table stays small over a long show.
        for uid in [u for u, seen in self.users.items() if now_ns - seen.last_ns > 60 * 10**9]:
            del self.users[uid]
        return out

    def summary(self) -> str:
        """One word for the heartbeat."""
        states = {s.state for s in self.streams.values()}
        if "tracked" in states:
            return "tracking"
        return "lost" if "lost" in states else "searching"


class CaptureNode(Node):
    """A skeleton source published as one conditioned stream per performer."""

    Config = CaptureConfig

    def __init__(self, name: str, config: CaptureConfig, launch_text: str = "", source: SkeletonSource | None = None) -> None:
        super().__init__(name, config, launch_text)
        self.core = CaptureCore(config)
        self.source = source if source is not None else make_source(config)
        self.unavailable: SourceUnavailable | None = None
        try:
            # Opened here, not in start(): a missing sensor is reported before the service waits
            # for its subscribers, and a bad file fails as a configuration error.
            self.source.open()
        except SourceUnavailable as exc:
            self.unavailable = exc  # logged by start(), printed by `puppet capture`

    @classmethod
    def declare(cls, config: Any) -> Declaration:
        # A replay source's take is checked by `puppet launch` before anything starts
        # (services.supervisor.preflight) and opened by __init__ (a configuration error), not here: the
        # declaration (outputs) does not depend on it, so `--graph` works before the take exists.
        core = CaptureCore(config)
        return Declaration(outputs=core.topics, tick_hz=config.tick_hz)

    def start(self, now_ns: int) -> None:
        if self.unavailable is not None:
            log.error("%s", self.unavailable)
            self.exit_code = EXIT_SOURCE_UNAVAILABLE
            return
        log.info("capturing from %s onto %s", self.source.name, ", ".join(self.core.topics))
        set_run_dir = getattr(self.source, "set_run_dir", None)
        if set_run_dir is not None and self.run_dir:
            set_run_dir(self.run_dir, self.config.namespace)  # the webcam's camera view for the stage

    def due_ns(self) -> int | None:
        if self.exit_code is not None or self.unavailable is not None:
            return None
        return self.source.due_ns()

    def wake_fd(self) -> int | None:
        """The source's own (the webcam: readable when the pose worker has a result), if any."""
        if self.unavailable is not None:
            return None  # on_tick never polls an unavailable source, so it would never drain
        wake = getattr(self.source, "wake_fd", None)
        return wake() if wake is not None else None

    def on_tick(self, now_ns: int) -> list[Output]:
        if self.unavailable is not None:
            return []
        out = self.core.step(now_ns, self.source.poll(now_ns))
        if self.source.finished:
            log.info("source %s finished", self.source.name)
            self.exit_code = 0
        return out

    def status(self) -> str:
        return "unavailable" if self.unavailable is not None else self.core.summary()

    def close(self, now_ns: int) -> None:
        self.source.close()
