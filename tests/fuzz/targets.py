"""The four fuzz targets and their input generators.

Each target turns one generated input into an *outcome*: ``"accepted"`` (or, for recordings,
``"clean"``/``"prefix"``), ``"rejected:<reason>"`` (the documented error, or a decoder's counted
rejection), or a *crash*: any other exception escaping, or an accepted input whose output
breaks an invariant (NaN, out of range, an output frame its consumer would reject). Crashes are
collected with the offending input, never raised, so a long run reports all of them.

- ``frames``: every topic of the topic table, through each subscribing service's
  ``Runner.handle_inputs`` (the real service-side decode path) with a fake bus, the accepted
  frames going into the real nodes (mapping, classify, blend, servo with the test profile) and
  their outputs on down the pipeline (mapping/classify -> blend -> servo core ticks).
- ``profile``: ``load_profile`` on mutated copies of ``tests/data/puppetry/mammoth.puppet`` (and a
  smaller profile derived from it, for speed): only :class:`ProfileError` may escape.
- ``puppet``: ``load_puppet``/``parse_puppet`` on mutated ``hw/dynamixel/puppets/mammoth.toml``:
  only :class:`PuppetFileError`.
- ``recording``: :class:`RecordingReader` (``info()`` and every frame) on mutated copies of a small
  recording cut from ``launch/data/cmu131-walk.mcap``: only :class:`RecordingError`, or a clean
  read whose messages are original messages (a prefix of them for a plain truncation).
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import re
import shutil
import tempfile
import tomllib
import traceback
import warnings
import zipfile
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import msgspec
import numpy as np

from hw.dynamixel.puppet_file import PuppetFileError, load_puppet, parse_puppet
from protocol import frames as f
from protocol.codec import MAX_FRAME_BYTES, FrameDecoder, encode
from protocol.recording import RecordingError, RecordingReader, RecordingWriter
from protocol.topics import TOPICS
from puppetry.profile import Profile, ProfileError, load_profile
from tests.fuzz import mutate as mu

REPO = Path(__file__).resolve().parents[2]
PROFILE = REPO / "tests" / "data" / "puppetry" / "mammoth.puppet"
PUPPET = REPO / "hw" / "dynamixel" / "puppets" / "mammoth.toml"
WALK = REPO / "launch" / "data" / "cmu131-walk.mcap"

Rng = np.random.Generator


@dataclass
class Crash:
    """One input that made an exception escape or broke an output invariant."""

    target: str
    index: int
    strategy: str
    error: str
    where: str
    data: bytes = b""


@dataclass
class Stats:
    """Outcome counts of one target run."""

    target: str
    inputs: int = 0
    outcomes: Counter[str] = field(default_factory=Counter)
    strategies: Counter[str] = field(default_factory=Counter)
    extra: Counter[str] = field(default_factory=Counter)  # e.g. core-level refusals
    crashes: list[Crash] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def accepted(self) -> int:
        return sum(v for k, v in self.outcomes.items() if not k.startswith("rejected:"))

    @property
    def rejected(self) -> dict[str, int]:
        return {k.split(":", 1)[1]: v for k, v in sorted(self.outcomes.items()) if k.startswith("rejected:")}

    def merge(self, other: Stats) -> None:
        self.inputs += other.inputs
        self.outcomes.update(other.outcomes)
        self.strategies.update(other.strategies)
        self.extra.update(other.extra)
        self.crashes.extend(other.crashes)
        self.seconds += other.seconds


def _where(exc: BaseException) -> str:
    tb = traceback.extract_tb(exc.__traceback__)
    if not tb:
        return "?"
    last = tb[-1]
    return f"{Path(last.filename).name}:{last.lineno} ({last.name})"


def _classify(msg: str, table: tuple[tuple[str, str], ...]) -> str:
    for pattern, reason in table:
        if re.search(pattern, msg):
            return reason
    return "other"


class Violation(Exception):
    """An accepted input produced an output that breaks an invariant."""


class Target:
    """Base: ``generate(rng) -> (strategy, input)``, ``run_one(input) -> outcome``."""

    name = "?"

    def generate(self, rng: Rng) -> tuple[str, Any]:
        raise NotImplementedError

    def run_one(self, item: Any) -> str:
        raise NotImplementedError

    def to_bytes(self, item: Any) -> bytes:
        return item if isinstance(item, bytes) else repr(item).encode()

    def close(self) -> None:
        pass

    def run(self, n: int, seed: int, on_progress: Callable[[int], None] | None = None) -> Stats:
        """``n`` generated inputs from ``seed``; never raises for a crash (it is recorded)."""
        import time

        rng = np.random.default_rng(seed)
        st = Stats(self.name)
        t0 = time.perf_counter()
        warnings.simplefilter("ignore")  # numpy overflow warnings on extreme inputs are expected
        for i in range(n):
            strategy, item = self.generate(rng)
            st.strategies[strategy] += 1
            try:
                outcome = self.run_one(item)
            except Exception as exc:  # noqa: BLE001 - the point: record anything that escapes
                outcome = "crash"
                st.crashes.append(Crash(self.name, i, strategy, f"{type(exc).__name__}: {exc}"[:300],
                                        _where(exc), self.to_bytes(item)))
            st.outcomes[outcome] += 1
            st.inputs += 1
            if on_progress is not None and (i + 1) % 5000 == 0:
                on_progress(i + 1)
        st.seconds = time.perf_counter() - t0
        self.collect_extra(st)
        return st

    def collect_extra(self, st: Stats) -> None:
        pass


# -- frames ---------------------------------------------------------------------------------------


class _FakeBus:
    """What :class:`services.runtime.runner.Runner` needs of a bus: an inbox and an outbox."""

    def __init__(self) -> None:
        self.inbox: list[tuple[str, bytes]] = []
        self.out: list[tuple[str, bytes]] = []
        self.inputs = True

    def recv_all(self, max_messages: int = 10000) -> list[tuple[str, bytes]]:
        msgs, self.inbox = self.inbox, []
        return msgs

    def publish(self, topic: str, frame: f.Frame, *, block_ms: int = 0) -> bool:
        # Encoded like the real bus, so downstream sees exactly the wire bytes.
        self.out.append((topic, encode(frame)))
        return True

    def publish_raw(self, topic: str, payload: bytes, *, block_ms: int = 0) -> bool:
        self.out.append((topic, payload))
        return True

    def close(self) -> None:
        pass


class FramesTarget(Target):
    """Every topic through the services that subscribe to it, and on down the pipeline."""

    name = "frames"

    def __init__(self, profile_path: Path = PROFILE) -> None:
        from services.blend.node import BlendConfig, BlendNode
        from services.classify.node import ClassifyConfig, ClassifyNode
        from services.mapping.node import MappingConfig, MappingNode
        from services.runtime.config import NodeSpec
        from services.runtime.runner import Runner
        from services.servo.node import ServoNode, ServoServiceConfig

        # Rejections are counted; their (rate-limited) warnings would only slow the run down.
        logging.getLogger().setLevel(logging.CRITICAL)
        prof = load_profile(profile_path)
        self.profile = prof
        self.n = prof.num_dofs
        self.dof_set = prof.dof_set
        self.lower, self.upper = prof.dof_lower, prof.dof_upper
        p = str(profile_path)

        class _ServoNode(ServoNode):
            # ServoNode._estop talks to the servo bus; without one, apply it to the core only.
            def _estop(self, frame: f.EStop, now_ns: int) -> list[Any]:
                if frame.engage != self.core.estop_engaged:
                    self.core.engage_estop(frame.engage, now_ns)
                return []

        def runner(node: Any, name: str) -> tuple[Runner, _FakeBus]:
            bus = _FakeBus()
            return Runner(node, NodeSpec(name=name, type=name, run_dir=""), bus=bus), bus  # type: ignore[arg-type]

        self.mapping = runner(MappingNode("mapping", MappingConfig(profile=p)), "mapping")
        self.classify = runner(ClassifyNode("classify", ClassifyConfig(profile=p)), "classify")
        self.blend = runner(BlendNode("blend", BlendConfig(profile=p)), "blend")
        servo_node = _ServoNode("servo", ServoServiceConfig(puppet=str(PUPPET), profile=p))
        self.servo = runner(servo_node, "servo")
        self.servo_core = servo_node.core
        self.servo_core.start(0)
        self.puppet = servo_node.puppet
        # Everything else (the supervisor's heartbeats and logs, the stage's poses, the
        # recorder) decodes with a plain FrameDecoder, which namespaced topics also reach.
        self.sink = FrameDecoder(logging.getLogger("fuzz.sink"))
        self.routes: dict[str, list[tuple[Any, _FakeBus]]] = {
            "capture.skeleton": [self.mapping, self.classify],
            "mapping.direct": [self.blend],
            "classify.coupled": [self.blend],
            "creature.pose": [self.servo],
            "sys.estop": [self.servo],
        }
        self.decoders = [r.decoder for r, _ in (self.mapping, self.classify, self.blend, self.servo)]
        self.decoders.append(self.sink)
        self.now_ns = 1_000_000_000
        self.seq = 0
        self.topics = list(TOPICS)

    # -- generation

    def _floats(self, rng: Rng, n: int, lo: float = -3.0, hi: float = 3.0) -> list[float]:
        k = int(rng.integers(0, 10))
        if k < 6:
            return [float(x) for x in rng.uniform(lo, hi, n)]
        vals = [float(x) for x in rng.uniform(lo, hi, n)]
        for _ in range(int(rng.integers(1, 4))):  # a few extreme finite values
            if n:
                vals[int(rng.integers(0, n))] = float(rng.choice([1e308, -1e308, 5e-324, 1e30, -1e30, 1e6, -0.0]))
        if k == 9 and n:
            big = float(rng.choice([1e300, -1e300, 1e15]))
            vals = [big * float(s) for s in rng.choice([-1.0, 1.0], n)]
        return vals

    def _next_seq(self, rng: Rng) -> int:
        if rng.integers(0, 50) == 0:
            return int(rng.choice([0, 1, 2**63 - 1, self.seq - 5 if self.seq > 5 else 0]))
        self.seq += 1
        return self.seq

    def valid_frame(self, kind: type[f.Frame], rng: Rng) -> f.Frame:
        """A frame that validates, with random (sometimes extreme) contents."""
        seq = self._next_seq(rng)
        t = self.now_ns
        src = t - int(rng.integers(0, 50_000_000)) if rng.integers(0, 10) else int(rng.choice([0, 1, 2**63]))
        src = max(src, 0)
        n = self.n if rng.integers(0, 10) else int(rng.choice([0, 1, self.n - 1, self.n + 1, 4096]))
        dof_set = self.dof_set if rng.integers(0, 10) else str(rng.choice(["", "other-1234", "mammoth"]))
        common = {"seq": seq, "t_ns": t, "src_t_ns": src}
        if kind is f.Skeleton:
            pos = self._floats(rng, 45, -2.0, 2.0)
            conf = [float(x) for x in rng.choice([0.0, 0.2, 0.5, 1.0, 1.0, 1.0], 15)]
            flags = int(rng.integers(0, 32)) if rng.integers(0, 4) == 0 else f.SKEL_TRACKED
            return f.Skeleton(**common, performer=int(rng.integers(0, 3)), pos=pos, conf=conf, flags=flags)
        if kind is f.DirectPose:
            return f.DirectPose(**common, dof_set=dof_set, values=self._floats(rng, n), flags=int(rng.integers(0, 32)))
        if kind is f.CoupledPose:
            active = int(rng.integers(-1, 4))
            vals = self._floats(rng, n) if active >= 0 or rng.integers(0, 2) else []
            mask = [float(x) for x in rng.uniform(0, 1, n)] if vals or rng.integers(0, 2) else []
            if mask and rng.integers(0, 5) == 0:
                mask = self._floats(rng, len(mask), -5, 5)  # out-of-range mask: must be clipped
            return f.CoupledPose(**common, dof_set=dof_set, values=vals, active=active,
                                 weight=float(rng.uniform(0, 1)), mask=mask,
                                 frame_index=int(rng.integers(-1, 500)))
        if kind is f.CreaturePose:
            return f.CreaturePose(**common, dof_set=dof_set, values=self._floats(rng, n, -4, 4),
                                  flags=int(rng.integers(0, 4)), performer=int(rng.integers(0, 256)))
        if kind is f.ClassifierState:
            k = int(rng.integers(0, 5))
            return f.ClassifierState(**common, classes=["walk"] * k, fill=self._floats(rng, k, 0, 1),
                                     decision=int(rng.integers(-1, 4)), active=int(rng.integers(-1, 4)),
                                     weight=float(rng.uniform(0, 1)), frame_index=int(rng.integers(-1, 100)))
        if kind is f.ServoCommand:
            k = int(rng.integers(0, 13))
            return f.ServoCommand(**common, ids=list(range(k)), goal=[int(x) for x in rng.integers(-2**31, 2**31, k)])
        if kind is f.ServoState:
            k = int(rng.integers(0, 13))
            ints = lambda: [int(x) for x in rng.integers(-2**31, 2**31, k)]
            return f.ServoState(**common, ids=list(range(k)), position=ints(), load=ints(),
                                temperature_c=ints(), voltage_dv=ints(), hw_error=ints(),
                                state=str(rng.choice(["running", "hold", "fault", ""])),
                                bus_errors=int(rng.integers(0, 10)))
        if kind is f.EStop:
            return f.EStop(**common, engage=bool(rng.integers(0, 2)), origin="fuzz", reason="x" * int(rng.integers(0, 50)))
        if kind is f.Heartbeat:
            return f.Heartbeat(**common, service="svc", pid=int(rng.integers(0, 2**31)), loop_lag_ms=float(rng.uniform(0, 10)),
                               rate_hz=float(rng.uniform(0, 100)), latency_ms=float(rng.choice([-1.0, 1e308, 3.0])))
        return f.Log(**common, service="svc", level="info", message="m" * int(rng.integers(0, 200)))

    def generate(self, rng: Rng) -> tuple[str, Any]:
        self.now_ns += int(rng.choice([33_000_000, 33_000_000, 10_000_000, 1_000_000, 400_000_000, 4_000_000_000]))
        r = int(rng.integers(0, 100))
        if r < 2:
            topic = str(rng.choice(["p2/capture.skeleton", "nope", "", "capture.skeleton/", "a/b/sys.log"]))
        else:
            topic = self.topics[int(rng.integers(0, len(self.topics)))]
        base = TOPICS.get(topic.rpartition("/")[2])
        kind = base.frame if base is not None else f.FRAME_TYPES[int(rng.integers(0, len(f.FRAME_TYPES)))]
        s = int(rng.integers(0, 100))
        if s < 8:
            return "random-bytes", (topic, mu.random_bytes(rng, 300), self.now_ns)
        if s < 14:
            return "random-msgpack", (topic, msgspec.msgpack.encode(mu.random_value(rng)), self.now_ns)
        if s < 15:
            return "oversized", (topic, b"\x00" * (MAX_FRAME_BYTES + 1), self.now_ns)
        frame = self.valid_frame(kind, rng)
        data = encode(frame)
        if s < 45:
            return "valid", (topic, data, self.now_ns)
        if s < 50:  # a valid frame of another kind on this topic
            other = f.FRAME_TYPES[int(rng.integers(0, len(f.FRAME_TYPES)))]
            return "wrong-kind", (topic, encode(self.valid_frame(other, rng)), self.now_ns)
        if s < 75:
            tree = msgspec.to_builtins(frame)
            mutated, how = mu.mutate_tree(tree, rng)
            if isinstance(mutated, dict) and rng.integers(0, 4) == 0:
                # Numbers the generic tree mutator rarely picks: NaN/Inf/huge/negative in a vector.
                vec = [k for k, v in mutated.items() if isinstance(v, list)]
                if vec:
                    key = vec[int(rng.integers(0, len(vec)))]
                    bad = rng.choice(np.array(mu.EXTREME_FLOATS + tuple(float(i) for i in (-1, -(2**63))), dtype=object))
                    mutated[key] = list(mutated[key]) + [bad] if rng.integers(0, 2) else [bad] * 5000
                    how = "vector-extreme"
            try:
                payload = msgspec.msgpack.encode(mutated)
            except (OverflowError, TypeError):
                payload = data
            return f"tree-{how}", (topic, payload, self.now_ns)
        if s < 90:
            payload, how = mu.mutate_bytes(data, rng)
            return f"bytes-{how}", (topic, payload, self.now_ns)
        return "truncated", (topic, data[: int(rng.integers(0, len(data)))], self.now_ns)

    def to_bytes(self, item: Any) -> bytes:
        topic, payload, _ = item
        return topic.encode() + b"\n" + payload

    # -- running

    def _check_output(self, topic: str, payload: bytes) -> f.Frame:
        frame = FrameDecoder(logging.getLogger("fuzz.check")).decode(topic, payload)
        if frame is None:
            raise Violation(f"a service published a frame its consumers reject on {topic}")
        if isinstance(frame, (f.DirectPose, f.CreaturePose)) and (
            len(frame.values) != self.n or frame.dof_set != self.dof_set
        ):
            raise Violation(f"{topic}: {len(frame.values)} values for {frame.dof_set!r}")
        if isinstance(frame, f.CreaturePose):
            v = np.asarray(frame.values)
            if np.any(v < self.lower) or np.any(v > self.upper):
                raise Violation("creature.pose outside the DOF ranges")
        if isinstance(frame, f.CoupledPose):
            if frame.values and len(frame.values) != self.n:
                raise Violation("classify.coupled with a wrong number of values")
            if any(not 0.0 <= m <= 1.0 for m in frame.mask):
                raise Violation("classify.coupled mask outside 0..1")
        if isinstance(frame, f.ClassifierState) and any(not 0.0 <= x <= 1.0 for x in frame.fill):
            raise Violation("classify.state fill outside 0..1")
        return frame

    def _deliver(self, topic: str, payload: bytes, now_ns: int) -> None:
        """Run every subscriber of ``topic``; check and forward what they publish."""
        for runner, bus in self.routes.get(topic, []):
            bus.inbox.append((topic, payload))
            runner.handle_inputs(now_ns)
            outs, bus.out = bus.out, []
            for out_topic, out_payload in outs:
                self._check_output(out_topic, out_payload)
                self._deliver(out_topic, out_payload, now_ns)
        if topic == "creature.pose":
            res = self.servo_core.tick(now_ns)
            for g, s in zip(res.goals, self.puppet.servos):
                if not isinstance(g, int) or not s.min_ticks <= g <= s.max_ticks:
                    raise Violation(f"servo {s.id} goal {g!r} outside {s.min_ticks}..{s.max_ticks}")
        if topic not in self.routes:
            self.sink.decode(topic, payload)

    def run_one(self, item: Any) -> str:
        topic, payload, now_ns = item
        before = [(d.accepted, Counter(d.reasons)) for d in self.decoders]
        self._deliver(topic, payload, now_ns)
        # Then the blend's tick (its join timeout), once mapping and classify have both published.
        blend, bus = self.blend
        blend.publish(blend.node.on_tick(now_ns + 40_000_000), now_ns)
        outs, bus.out = bus.out, []
        for out_topic, out_payload in outs:
            self._check_output(out_topic, out_payload)
            self._deliver(out_topic, out_payload, now_ns)
        # The outcome of the input itself: the first decoder that saw it (outputs forwarded
        # down the pipeline are accepted by construction, checked in _check_output).
        for d, (acc, reasons) in zip(self.decoders, before):
            new = d.reasons - reasons
            if new:
                return "rejected:" + next(iter(new))
            if d.accepted > acc:
                return "accepted"
        return "rejected:malformed"  # an empty topic: the runner rejected it as a malformed message

    def collect_extra(self, st: Stats) -> None:
        c = self.servo_core.counters
        for k in ("accepted", "held", "wrong_rig", "non_finite", "out_of_range", "stale", "restarts"):
            st.extra[f"servo.{k}"] = getattr(c, k)
        b = self.blend[0].node.core
        for k in ("joined", "partial", "wrong_rig", "late"):
            st.extra[f"blend.{k}"] = getattr(b, k)


# -- profile --------------------------------------------------------------------------------------


def small_profile(src: Path, dst: Path, frames: int = 24, per_class: int = 6) -> Path:
    """A valid profile derived from ``src`` with short cycle clips and few support vectors.

    Same structure (every array, the same header), a tenth of the size, so the fuzzer gets
    through 100k loads in minutes; the full-size file is fuzzed too, less often.
    """
    p = load_profile(src)
    for c in p.cycles:
        c.human_features = c.human_features[:frames].copy()
        c.creature_values = c.creature_values[:frames].copy()
    cl = dict(p.classifier)
    ns = np.asarray(cl["n_support"])
    starts = np.concatenate([[0], np.cumsum(ns)[:-1]])
    keep = np.concatenate([np.arange(s, s + min(k, per_class)) for s, k in zip(starts, ns)]).astype(int)
    cl["support_vectors"] = np.asarray(cl["support_vectors"])[keep]
    cl["dual_coef"] = np.asarray(cl["dual_coef"])[:, keep]
    cl["n_support"] = np.minimum(ns, per_class).astype(ns.dtype)
    p.classifier = cl
    return p.save(dst)


def _rezip(entries: list[tuple[str, bytes]], rng: Rng) -> bytes:
    buf = io.BytesIO()
    # Mostly stored (fast to write and read back); deflated often enough to fuzz inflate too.
    comp = zipfile.ZIP_DEFLATED if rng.integers(0, 4) == 0 else zipfile.ZIP_STORED
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # duplicate names are one of the mutations
        with zipfile.ZipFile(buf, "w", compression=comp) as zf:
            for name, data in entries:
                zf.writestr(name, data)
    return buf.getvalue()


def _mutated_array(arr: np.ndarray, rng: Rng) -> np.ndarray:
    k = int(rng.integers(0, 9))
    if k == 0 and arr.size:
        out = arr.astype(np.float64).copy()
        out.flat[int(rng.integers(0, out.size))] = float(rng.choice([np.nan, np.inf, -np.inf]))
        return out
    if k == 1:
        return arr.reshape(-1)[: max(0, arr.size - 1)]
    if k == 2:
        return np.zeros((0,) + arr.shape[1:], arr.dtype)
    if k == 3:
        return np.asarray(arr.flat[0] if arr.size else 0)  # 0-d
    if k == 4:
        return arr.astype(rng.choice(np.array(["int8", "float32", "complex128", "bool", "uint64", "<U4"])))
    if k == 5:
        return np.concatenate([arr.reshape(-1), arr.reshape(-1)])
    if k == 6:
        return arr.reshape(-1, 1) if arr.size else arr
    if k == 7 and arr.size:
        out = arr.copy()
        out.flat[int(rng.integers(0, out.size))] = rng.choice([-1, 10**6, -(10**6)]) if np.issubdtype(arr.dtype, np.integer) else 1e308
        return out
    return rng.normal(size=arr.shape[::-1] if arr.ndim == 2 else arr.shape)


class ProfileTarget(Target):
    """``load_profile`` on mutated profile files: only ProfileError may escape."""

    name = "profile"
    REASONS: ClassVar[tuple[tuple[str, str], ...]] = (
        (r"not a profile file|not a creature-puppetry profile", "not-a-profile"),
        (r"header unreadable", "header-unreadable"),
        (r"newer than this build", "version"),
        (r"does not match its checksum", "checksum"),
        (r"missing from the file", "array-missing"),
        (r"has shape/dtype", "array-shape-dtype"),
        (r"not a plain numeric array", "array-not-numeric"),
        (r"implausibly large", "array-too-large"),
        (r"unreadable|corrupt", "zip-damaged"),
        (r"incomplete or malformed", "header-malformed"),
        (r"DOF set id", "dof-set-mismatch"),
        (r"NaN or Inf", "non-finite"),
        (r"shape|rows|columns|CSR|pointers|frame counts|no DOFs|lower limit|refers to|fps", "inconsistent"),
    )

    def __init__(self, workdir: Path, full_every: int = 50, usable_every: int = 10) -> None:
        self.dir = workdir
        self.path = workdir / "fuzz.puppet"
        small = small_profile(PROFILE, workdir / "small.puppet")
        load_profile(small)  # the seed itself must load
        self.bases = [small.read_bytes(), PROFILE.read_bytes()]
        self.entries = [self._entries(b) for b in self.bases]
        self.headers = [dict(e)["profile.json"] for e in self.entries]
        self.full_every = full_every
        self.unusable: Counter[str] = Counter()
        self.loaded = 0
        self.usable_every = usable_every

    @staticmethod
    def _entries(data: bytes) -> list[tuple[str, bytes]]:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            return [(i.filename, zf.read(i)) for i in zf.infolist()]

    def generate(self, rng: Rng) -> tuple[str, Any]:
        which = 1 if rng.integers(0, self.full_every) == 0 else 0
        data, entries = self.bases[which], self.entries[which]
        k = int(rng.integers(0, 100))
        if k < 15:
            out, how = mu.mutate_bytes(data, rng, max_ops=int(rng.choice([1, 2, 16])))
            return f"bytes-{how}", out
        if k < 20:
            return "truncated", data[: int(rng.integers(0, len(data)))]
        if k < 22:
            return "random-bytes", mu.random_bytes(rng, 2000)
        names = [n for n, _ in entries]
        header = json.loads(self.headers[which])  # a fresh copy, faster than deepcopy
        if k < 35:  # an entry's bytes replaced (the header's checksum no longer matches)
            i = int(rng.integers(0, len(entries)))
            name, old = entries[i]
            r = int(rng.integers(0, 5))
            new = (mu.random_bytes(rng, 600), entries[int(rng.integers(0, len(entries)))][1], b"",
                   mu.mutate_bytes(old, rng)[0], old[: int(rng.integers(0, len(old) + 1))])[r]
            out_entries = list(entries)
            out_entries[i] = (name, new)
            return "entry-replaced", _rezip(out_entries, rng)
        if k < 55:  # an array replaced by another valid .npy, and the header re-signed
            arrays = header["arrays"]
            key = list(arrays)[int(rng.integers(0, len(arrays)))]
            meta = arrays[key]
            old = np.load(io.BytesIO(dict(entries)[meta["file"]]), allow_pickle=False)
            new = _mutated_array(old, rng)
            buf = io.BytesIO()
            np.save(buf, new, allow_pickle=False)
            blob = buf.getvalue()
            meta["sha256"] = hashlib.sha256(blob).hexdigest()
            if rng.integers(0, 4):  # usually the header is made consistent too
                meta["shape"], meta["dtype"] = list(new.shape), str(new.dtype)
            out_entries = [(n, blob if n == meta["file"] else d) for n, d in entries]
            out_entries = [(n, json.dumps(header).encode() if n == "profile.json" else d) for n, d in out_entries]
            return "array-resigned", _rezip(out_entries, rng)
        if k < 85:  # profile.json edited with random JSON values
            mutated, how = mu.mutate_tree(header, rng, copy=False)
            text = json.dumps(mutated).encode()
            if rng.integers(0, 10) == 0:
                text = mu.mutate_bytes(text, rng)[0]
                how = "text"
            out_entries = [(n, text if n == "profile.json" else d) for n, d in entries]
            return f"json-{how}", _rezip(out_entries, rng)
        # entries dropped, duplicated or added
        out_entries = list(entries)
        r = int(rng.integers(0, 3))
        if r == 0:
            del out_entries[int(rng.integers(0, len(out_entries)))]
        elif r == 1:
            i = int(rng.integers(0, len(out_entries)))
            out_entries.append((out_entries[i][0], mu.random_bytes(rng, 100)))
        else:
            out_entries.append((str(rng.choice(["../evil", "arrays/x.npy", "profile.json/"] + names)), b"{}"))
        return "entries-changed", _rezip(out_entries, rng)

    def run_one(self, item: Any) -> str:
        self.path.write_bytes(item)
        try:
            prof = load_profile(self.path)
        except ProfileError as exc:
            return "rejected:" + _classify(str(exc), self.REASONS)
        if not isinstance(prof, Profile):
            raise Violation("load_profile returned something else")
        self.loaded += 1
        if self.loaded % self.usable_every:
            return "accepted"
        try:
            self._check_usable(prof)  # ~50 ms (the coupler's self-check): one in usable_every
        except ProfileError:
            # A core's own consistency check (e.g. the classifier's classes against the cycles):
            # the service then exits with "could not start" and this message, which is fine.
            return "rejected:core-refused"
        except Exception as exc:  # noqa: BLE001
            # Not a loader crash (load_profile returned), but a profile the loader should have
            # refused: the service would exit "could not start" with a raw ValueError. Counted
            # separately as a finding.
            self.unusable[f"{type(exc).__name__} at {_where(exc)}"] += 1
            return "accepted-unusable"
        return "accepted"

    def collect_extra(self, st: Stats) -> None:
        st.extra["accepted profiles checked on the cores"] = self.loaded // self.usable_every
        for k, v in self.unusable.items():
            st.extra[f"accepted-unusable: {k}"] = v

    @staticmethod
    def _check_usable(prof: Profile) -> None:
        """An accepted profile must build the mapping, classify and blend cores and map a
        frame to an in-range pose: the loader's validation is what the services rely on."""
        from puppetry.coupling import Coupler, QueueSettings
        from puppetry.direct_mapper import DirectMapper
        from services.blend.node import BlendConfig, BlendCore

        rest = np.asarray(prof.rest_pose, dtype=np.float64)
        y = DirectMapper(prof).step(rest)
        r = Coupler(prof, QueueSettings("paper", 2.0, 1.0, 0.5)).step(rest)
        blend = BlendCore(prof.dof_set, prof.dof_lower, prof.dof_upper, BlendConfig(profile="-"))
        out = blend.blender.step(y, r.y_coupled, r.mask, float(r.state.weight))
        if not np.all(np.isfinite(out)) or np.any(out < prof.dof_lower) or np.any(out > prof.dof_upper):
            raise Violation("an accepted profile maps its rest pose outside the DOF ranges")


# -- puppet file ----------------------------------------------------------------------------------

_TOML_LITERALS = ['"x"', '""', "1", "0", "-1", "1.5", "nan", "inf", "-inf", "true", "false", "[1, 2]",
                  "[]", "{a = 1}", "{}", "1979-05-27T07:32:00Z", "07:32:00", "1979-05-27", "1e400",
                  "99999999999999999999", "0x7fffffffffffffff", "9223372036854775807", "4096", "252",
                  '"head_pitch"', '"XL430-W250"', '"hold"', "[[1], ['a']]"]
_TOML_CHARS = list("[]{}=\"'#.,\n \t0123456789-+eE_abcxyz\\") + ["é", "\u0000", "\ufeff", "[[servo]]\n"]


class PuppetTarget(Target):
    """``load_puppet`` on mutated TOML text, ``parse_puppet`` on mutated parsed documents."""

    name = "puppet"
    REASONS: ClassVar[tuple[tuple[str, str], ...]] = (
        (r"not valid TOML", "toml-syntax"),
        (r"not UTF-8|encoding|decode", "encoding"),
        (r"unknown key", "unknown-key"),
        (r"missing key", "missing-key"),
        (r"must be a table", "not-a-table"),
        (r"must be a number", "not-a-number"),
        (r"must be an integer", "not-an-integer"),
        (r"must be finite", "non-finite"),
        (r"must be >=|must be >|must be <=|must lie within|must be below|at least 3 loop", "out-of-range"),
        (r"duplicate id", "duplicate-id"),
        (r"unknown model", "unknown-model"),
        (r"unknown DOF", "unknown-dof"),
        (r"creature", "creature"),
        (r"baud|protocol", "bus"),
        (r"direction", "direction"),
        (r"estop|recovery", "policy"),
        (r"port must", "port"),
        (r"\[\[servo\]\] table is needed", "no-servos"),
    )

    def __init__(self, workdir: Path) -> None:
        from puppetry.creatures import load_creature

        self.path = workdir / "fuzz.toml"
        self.text = PUPPET.read_text(encoding="utf-8")
        self.lines = self.text.splitlines(keepends=True)
        self.doc = tomllib.loads(self.text)
        self.dof_names = list(load_creature("mammoth").dof_names)
        load_puppet(PUPPET, self.dof_names)

    def _text_mutation(self, rng: Rng) -> tuple[str, str]:
        lines = list(self.lines)
        how = ""
        for _ in range(int(rng.integers(1, 5))):
            op = int(rng.integers(0, 7))
            i = int(rng.integers(0, len(lines))) if lines else 0
            if op == 0 and lines:
                del lines[i]
                name = "delete-line"
            elif op == 1 and lines:
                lines.insert(int(rng.integers(0, len(lines) + 1)), lines[i])  # duplicated key/table
                name = "duplicate-line"
            elif op == 2 and len(lines) > 1:
                j = int(rng.integers(0, len(lines)))
                lines[i], lines[j] = lines[j], lines[i]
                name = "swap-lines"
            elif op == 3 and lines and "=" in lines[i]:
                key = lines[i].split("=", 1)[0]
                lines[i] = f"{key}= {_TOML_LITERALS[int(rng.integers(0, len(_TOML_LITERALS)))]}\n"
                name = "type-swap"
            elif op == 4 and lines:
                s = lines[i]
                c = int(rng.integers(0, len(s) + 1))
                ch = _TOML_CHARS[int(rng.integers(0, len(_TOML_CHARS)))]
                lines[i] = s[:c] + ch + s[c + int(rng.integers(0, 3)) :]
                name = "char-edit"
            elif op == 5:
                key = str(rng.choice(["id", "dof", "scale", "bogus", "creature", "baud", "rate_hz", "estop"]))
                lines.insert(i, f"{key} = {_TOML_LITERALS[int(rng.integers(0, len(_TOML_LITERALS)))]}\n")
                name = "insert-key"
            else:
                lines = lines[: int(rng.integers(0, len(lines) + 1))]
                name = "truncate"
            how = how or name
        return "".join(lines), how

    def generate(self, rng: Rng) -> tuple[str, Any]:
        k = int(rng.integers(0, 100))
        names = self.dof_names if rng.integers(0, 20) else None  # sometimes via the creature
        if k < 45:
            text, how = self._text_mutation(rng)
            return f"text-{how}", ("text", text.encode("utf-8", "surrogatepass"), names)
        if k < 50:
            raw, how = mu.mutate_bytes(self.text.encode(), rng)  # may not be UTF-8 any more
            return f"bytes-{how}", ("text", raw, names)
        doc, how = mu.mutate_tree(self.doc, rng, toml=True, max_ops=int(rng.choice([1, 1, 2, 4])))
        return f"doc-{how}", ("doc", doc, names)

    def to_bytes(self, item: Any) -> bytes:
        kind, payload, _ = item
        return payload if kind == "text" else repr(payload).encode()

    def run_one(self, item: Any) -> str:
        kind, payload, names = item
        try:
            if kind == "text":
                self.path.write_bytes(payload)
                puppet = load_puppet(self.path, names)
            else:
                puppet = parse_puppet(payload, "<fuzz>", names)
        except PuppetFileError as exc:
            return "rejected:" + _classify(str(exc).split(": ", 2)[-1] if kind == "doc" else str(exc), self.REASONS)
        self._check_usable(puppet)
        return "accepted"

    def _check_usable(self, puppet: Any) -> None:
        """An accepted puppet must drive a servo core: goals within every servo's limits."""
        from puppetry.rig.dofs import dof_set_id
        from services.servo.core import ServoCore

        lo = np.full(len(self.dof_names), -1.0)
        core = ServoCore(puppet, self.dof_names, dof_set_id("mammoth", self.dof_names), lo, -lo)
        core.start(0)
        core.on_pose(f.CreaturePose(seq=1, t_ns=1, dof_set=core.dof_set, values=[0.5] * len(self.dof_names)), 1)
        res = core.tick(10_000_000)
        for g, s in zip(res.goals, puppet.servos):
            if not s.min_ticks <= g <= s.max_ticks:
                raise Violation(f"accepted puppet drives servo {s.id} to {g} outside its limits")


# -- recording ------------------------------------------------------------------------------------


def small_recording(dst: Path, frames: int = 40) -> Path:
    """A few chunks of real skeleton frames from the bundled walk plus a frame of other topics."""
    with RecordingReader(WALK) as r:
        skel = [fr for _, _, fr in r.frames(["capture.skeleton"])][:frames]
    with RecordingWriter(dst, {"source": "fuzz seed"}, chunk_size=3000) as w:
        for i, fr in enumerate(skel):
            w.write_frame("capture.skeleton", fr)
            if i % 10 == 0:
                t = fr.t_ns
                w.write_frame("sys.heartbeat", f.Heartbeat(seq=i, t_ns=t, service="fuzz"))
                w.write_frame("creature.pose", f.CreaturePose(seq=i, t_ns=t, dof_set="x", values=[0.1] * 20))
                w.write_frame("sys.log", f.Log(seq=i, t_ns=t, message="hello"))
    return dst


class RecordingTarget(Target):
    """RecordingReader on mutated recordings: RecordingError, or a read of original messages."""

    name = "recording"
    REASONS: ClassVar[tuple[tuple[str, str], ...]] = (
        (r"is empty", "empty"),
        (r"not an MCAP file", "not-mcap"),
        (r"not a valid MCAP file", "no-header"),
        (r"truncated before its metadata", "cut-before-metadata"),
        (r"not a creature-puppetry recording", "no-metadata"),
        (r"protocol_version|protocol version", "version"),
        (r"damaged at byte", "damaged"),
        (r"does not decode", "bad-payload"),
    )

    def __init__(self, workdir: Path) -> None:
        self.path = workdir / "fuzz.mcap"
        src = small_recording(workdir / "small.mcap")
        self.data = src.read_bytes()
        with RecordingReader(src) as r:
            self.original = [(m.topic, m.log_time_ns, m.payload) for m in r.messages()]
            assert not r.truncated
        self.original_set = set(self.original)

    def generate(self, rng: Rng) -> tuple[str, Any]:
        k = int(rng.integers(0, 100))
        d = self.data
        if k < 25:
            return "truncated", ("truncated", d[: int(rng.integers(0, len(d) + 1))])
        if k < 55:
            out, how = mu.mutate_bytes(d, rng, max_ops=int(rng.choice([1, 1, 2, 8])))
            return f"bytes-{how}", ("mutated", out)
        if k < 70:  # garbage inserted somewhere
            i = int(rng.integers(0, len(d) + 1))
            return "garbage-inserted", ("mutated", d[:i] + mu.random_bytes(rng, 400) + d[i:])
        if k < 80:  # a zero-filled tail (power loss) or a tail cut and re-appended
            i = int(rng.integers(0, len(d)))
            tail = bytes(int(rng.integers(1, 4096))) if rng.integers(0, 2) else d[i:]
            return "tail", ("mutated", d[:i] + tail)
        if k < 90:  # one region overwritten by another
            i, j = (int(x) for x in rng.integers(0, len(d), 2))
            n = int(rng.integers(1, 512))
            return "region-copied", ("mutated", d[:i] + d[j : j + n] + d[i + n :])
        if k < 95:
            return "flips-many", ("mutated", mu.mutate_bytes(d, rng, max_ops=64)[0])
        return "random-bytes", ("mutated", b"\x89MCAP0\r\n" * int(rng.integers(0, 2)) + mu.random_bytes(rng, 2000))

    def to_bytes(self, item: Any) -> bytes:
        return item[1]

    def run_one(self, item: Any) -> str:
        kind, data = item
        self.path.write_bytes(data)
        try:
            with RecordingReader(self.path) as r:
                r.info()
                msgs = [(m.topic, m.log_time_ns, m.payload) for m in r.messages()]
                n_frames = sum(1 for _ in r.frames())
                truncated = r.truncated
        except RecordingError as exc:
            return "rejected:" + _classify(str(exc), self.REASONS)
        known = sum(1 for m in msgs if m[0] in TOPICS)  # frames() skips unknown topics
        if n_frames != known:
            raise Violation(f"frames() gave {n_frames} of {known} messages")
        if kind == "truncated":
            if msgs != self.original[: len(msgs)]:
                raise Violation("a truncated recording read back messages that are not a prefix")
        elif any(m not in self.original_set for m in msgs):
            raise Violation("a damaged recording read back a message that was never written")
        if truncated:
            return "prefix"
        return "clean" if len(msgs) == len(self.original) else "clean-partial"


# -- registry -------------------------------------------------------------------------------------

TARGETS = ("frames", "puppet", "recording", "profile")  # fastest first


def make_target(name: str, workdir: Path) -> Target:
    """A ready target by name, using ``workdir`` for its seed and scratch files."""
    if name == "frames":
        return FramesTarget()
    if name == "profile":
        return ProfileTarget(workdir)
    if name == "puppet":
        return PuppetTarget(workdir)
    if name == "recording":
        return RecordingTarget(workdir)
    raise KeyError(f"unknown fuzz target {name!r}; targets: {', '.join(TARGETS)}")


def scratch_dir() -> Path:
    """A fresh scratch directory, in RAM where the machine has /dev/shm (100k file writes)."""
    base = "/dev/shm" if Path("/dev/shm").is_dir() else None
    return Path(tempfile.mkdtemp(prefix="puppet-fuzz-", dir=base))


def run_target(name: str, n: int, seed: int) -> Stats:
    """Run ``n`` inputs of target ``name`` from ``seed`` in a scratch directory."""
    d = scratch_dir()
    try:
        target = make_target(name, d)
        return target.run(n, seed)
    finally:
        shutil.rmtree(d, ignore_errors=True)


__all__ = ["TARGETS", "Crash", "Stats", "Target", "make_target", "run_target", "scratch_dir",
           "small_profile", "small_recording"]
