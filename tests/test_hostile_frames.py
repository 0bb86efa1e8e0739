"""One valid frame with hostile values must not stop the show (issue 17 item 1).

A frame that is valid by the schema (it decodes and validates) but says something absurd (a
capture time of 2**63-1, ``seq`` 0 in the middle of a stream, a publish time years ahead, a huge
coordinate) is injected anywhere in the pipeline: capture.skeleton (into mapping and classify),
mapping.direct or classify.coupled (into the blend), creature.pose (into the servo). The pure
cores run on a virtual clock (``now_ns`` passed in, no sleeps), fed by the recorded input at
30 Hz and the servo ticking at 100 Hz; within 1 s of the injection the output must be back:
the blend emits (nearly) every frame again and the servo follows fresh poses ("running").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hw.dynamixel.puppet_file import load_puppet
from protocol import codec
from protocol import frames as f
from puppetry.profile import load_profile
from services.servo.core import ServoCore
from tests import process_replay as pr

FRAME_NS = 33_333_333
TICK_NS = 10_000_000
T0 = 1_000_000_000_000  # the stack's clock when the run starts (1000 s of uptime)
U64 = 2**64 - 1
INPUT = pr.load_input()[:200]
PROFILE = load_profile(pr.PROFILE)


def _puppet() -> Any:
    return load_puppet(Path(__file__).resolve().parents[1] / "hw" / "dynamixel" / "puppets" / "mammoth.toml")


@dataclass
class Pipeline:
    """mapping + classify -> blend -> servo, as the services wire them, on a virtual clock."""

    mapping: Any
    classify: Any
    blend: Any
    servo: ServoCore
    poses: list[int] = field(default_factory=list)  # local times the blend emitted a pose
    fresh: list[int] = field(default_factory=list)  # local times the servo accepted a fresh pose
    states: list[tuple[int, str]] = field(default_factory=list)
    seq: int = 0

    @classmethod
    def make(cls) -> Pipeline:
        m, c, b = pr.make_cores(pr.PROFILE)
        servo = ServoCore(_puppet(), list(PROFILE.dof_names), PROFILE.dof_set,
                          np.asarray(PROFILE.dof_lower), np.asarray(PROFILE.dof_upper))
        return cls(m, c, b, servo)

    def to_servo(self, pose: f.CreaturePose, now: int) -> None:
        if pose.t_ns == 0:
            pose.t_ns = now  # the runner stamps the publish time
        held = self.servo.counters.held
        if self.servo.on_pose(pose, now) and self.servo.counters.held == held:
            self.fresh.append(now)

    def to_blend(self, topic: str, frame: f.Frame, now: int) -> None:
        if topic == "mapping.direct":
            assert isinstance(frame, f.DirectPose)
            out = self.blend.add_direct(frame, now)
        else:
            assert isinstance(frame, f.CoupledPose)
            out = self.blend.add_coupled(frame, now)
        for p in out:
            self.poses.append(now)
            self.to_servo(p, now)

    def skeleton(self, sk: f.Skeleton, now: int) -> None:
        d = self.mapping.step(sk)
        r = self.classify.step(sk)
        for fr in (d, r[0] if r else None):
            if fr is not None:
                assert all(math.isfinite(v) for v in fr.values), "a non-finite value left a service"
                fr.t_ns = now
        if d is not None:
            self.to_blend("mapping.direct", d, now)
        if r is not None:
            self.to_blend("classify.coupled", r[0], now)

    def run(self, t_from: int, t_to: int, inject: tuple[str, f.Frame] | None = None, at: int = -1) -> None:
        """Frames every 33 ms and servo ticks every 10 ms from ``t_from`` to ``t_to``."""
        next_frame, now = t_from, t_from
        while now < t_to:
            if now >= next_frame:
                if inject is not None and now >= at:
                    topic, frame = inject
                    inject = None
                    self.deliver(topic, frame, now)
                sk = msgspec.structs.replace(INPUT[self.seq % len(INPUT)], seq=self.seq, t_ns=now, src_t_ns=now)
                self.seq += 1
                self.skeleton(sk, now)
                next_frame += FRAME_NS
            for p in self.blend.flush(now):
                self.poses.append(now)
                self.to_servo(p, now)
            self.servo.tick(now)
            self.states.append((now, self.servo.state))
            now += TICK_NS

    def deliver(self, topic: str, frame: f.Frame, now: int) -> None:
        if topic == "capture.skeleton":
            assert isinstance(frame, f.Skeleton)
            self.skeleton(frame, now)
        elif topic == "creature.pose":
            assert isinstance(frame, f.CreaturePose)
            self.to_servo(frame, now)
        else:
            self.to_blend(topic, frame, now)


# -- hostile but valid frames -------------------------------------------------------------------

_time = st.one_of(
    st.sampled_from(["zero", "max63", "max64", "ahead5s", "behind5s", "ahead0.4s", "now"]),
    st.integers(0, U64),
)
_seq = st.one_of(st.sampled_from([0, 1, 2**63 - 1, U64]), st.integers(0, U64))
_float = st.one_of(st.floats(allow_nan=False, allow_infinity=False), st.floats(-3.0, 3.0))


def _t(spec: object, now: int) -> int:
    named = {"zero": 0, "max63": 2**63 - 1, "max64": U64, "ahead5s": now + 5 * 10**9,
             "behind5s": now - 5 * 10**9, "ahead0.4s": now + 400_000_000, "now": now}
    return named[spec] if isinstance(spec, str) else int(spec)  # type: ignore[call-overload]


@st.composite
def hostile(draw: st.DrawFn) -> tuple[str, dict[str, Any]]:
    topic = draw(st.sampled_from(["capture.skeleton", "mapping.direct", "classify.coupled", "creature.pose"]))
    n = len(PROFILE.dof_names)
    common = {"seq": draw(_seq), "t_ns": draw(_time), "src_t_ns": draw(_time)}
    right_rig = draw(st.booleans())
    dof_set = PROFILE.dof_set if right_rig else draw(st.text(max_size=20))
    if topic == "capture.skeleton":
        body = {"performer": draw(st.integers(0, 255)), "flags": draw(st.integers(0, U64)),
                "pos": draw(st.lists(_float, min_size=45, max_size=45)),
                "conf": draw(st.lists(st.floats(0.0, 1.0), min_size=15, max_size=15))}
    else:
        k = n if draw(st.booleans()) else draw(st.integers(0, 40))
        body = {"dof_set": dof_set, "values": draw(st.lists(_float, min_size=k, max_size=k))}
        if topic == "classify.coupled":
            body |= {"active": draw(st.integers(-1, 5)), "weight": draw(st.floats(0.0, 1.0)),
                     "mask": draw(st.lists(_float, min_size=k, max_size=k)), "frame_index": draw(st.integers(-1, 10**6))}
        else:
            body["flags"] = draw(st.integers(0, U64))
    return topic, common | body


def _build(topic: str, fields: dict[str, Any], now: int) -> f.Frame | None:
    """The frame as a subscriber would get it: encoded and decoded by the validating codec
    (None if the schema does not allow it: then it is not a valid frame)."""
    fields = dict(fields)
    for k in ("t_ns", "src_t_ns"):
        fields[k] = _t(fields[k], now)
    if any(not 0 <= fields[k] <= U64 for k in ("t_ns", "src_t_ns")):
        return None
    cls = {"capture.skeleton": f.Skeleton, "mapping.direct": f.DirectPose,
           "classify.coupled": f.CoupledPose, "creature.pose": f.CreaturePose}[topic]
    raw = msgspec.msgpack.encode({"kind": cls.__struct_config__.tag, **fields})
    return codec.FrameDecoder().decode(topic, raw)


def _recovered(p: Pipeline, at: int) -> None:
    """Within 1 s of ``at`` the output is back: in the second after that, the blend emits at
    least 27 of about 30 poses and the servo accepts 27 fresh ones and ends it "running"."""
    lo, hi = at + 1_000_000_000, at + 2_000_000_000
    emitted = sum(1 for t in p.poses if lo <= t < hi)
    fresh = sum(1 for t in p.fresh if lo <= t < hi)
    state = [s for t, s in p.states if t < hi][-1]
    assert emitted >= 27, f"the blend emitted {emitted} poses in the second after recovery"
    assert fresh >= 27, f"the servo accepted {fresh} fresh poses in the second after recovery ({p.servo.counters})"
    assert state == "running", f"servo {state} ({p.servo.counters})"


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(inj=hostile(), when=st.integers(5, 40))
def test_one_valid_hostile_frame_anywhere_the_output_recovers_within_1s(inj: tuple[str, dict[str, Any]], when: int) -> None:
    topic, fields = inj
    p = Pipeline.make()
    at = T0 + when * FRAME_NS + FRAME_NS // 2
    frame = _build(topic, fields, at)
    if frame is None:
        return  # not valid by the schema: the decoder's business (fuzzed elsewhere)
    p.run(T0, at + 2_000_000_000, inject=(topic, frame), at=at)
    _recovered(p, at)


@given(st.just(None))
@settings(max_examples=1, deadline=None)
def test_the_reported_frames(_: None) -> None:
    """The two frames of the report, each on its own: ``seq=0, src_t_ns=2**63-1`` (and
    ``now + 5 s``) on capture.skeleton, ``t_ns = 2**63`` on creature.pose."""
    for topic, fields in [
        ("capture.skeleton", {"seq": 0, "src_t_ns": "max63"}),
        ("capture.skeleton", {"seq": 0, "src_t_ns": "ahead5s"}),
        ("creature.pose", {"seq": 0, "t_ns": 2**63}),
        ("creature.pose", {"seq": 10**6, "t_ns": 2**63}),
    ]:
        p = Pipeline.make()
        at = T0 + 20 * FRAME_NS + FRAME_NS // 2
        base: dict[str, Any] = {"t_ns": "now", "src_t_ns": "now"}
        if topic == "capture.skeleton":
            sk = INPUT[20]
            base |= {"performer": 0, "flags": sk.flags, "pos": list(sk.pos), "conf": list(sk.conf)}
        else:
            base |= {"dof_set": PROFILE.dof_set, "values": [0.0] * len(PROFILE.dof_names), "flags": 0}
        frame = _build(topic, base | fields, at)
        assert frame is not None
        p.run(T0, at + 2_000_000_000, inject=(topic, frame), at=at)
        _recovered(p, at)


# -- recorder and replay keep absurd times in range --------------------------------------------


def _hostile_skeletons() -> list[f.Skeleton]:
    sk = INPUT[0]
    return [
        msgspec.structs.replace(sk, seq=0, t_ns=T0, src_t_ns=T0),
        msgspec.structs.replace(sk, seq=U64, t_ns=T0 + FRAME_NS, src_t_ns=U64),  # the hostile one
        msgspec.structs.replace(sk, seq=1, t_ns=U64, src_t_ns=0),
        msgspec.structs.replace(sk, seq=2, t_ns=T0 + 3 * FRAME_NS, src_t_ns=T0 + 3 * FRAME_NS),
    ]


def test_recorder_records_and_a_looping_replay_replays_absurd_times(tmp_path: Path) -> None:
    """A recorder takes a frame with seq/t_ns/src_t_ns at 2**64-1 (it records what came in), and
    a looping replay of that file keeps publishing: times shifted to now stay in the u64 range
    and seq wraps, instead of an encode error that crash-loops the replay."""
    from services.recorder.node import RecorderConfig, RecorderNode
    from services.replay.node import ReplayConfig, ReplayNode

    rec_path = tmp_path / "hostile.mcap"
    rec = RecorderNode("rec", RecorderConfig(output=str(rec_path), split_s=0.0))
    rec.start(T0)
    for sk in _hostile_skeletons():
        rec.on_raw("capture.skeleton", codec.encode(sk), sk, T0)
    rec.close(T0)
    rep = ReplayNode("rep", ReplayConfig(file=str(rec_path), loop=True, speed=1000.0))
    rep.start(T0)
    sent = 0
    now = T0
    for _ in range(200):  # several loops
        now += FRAME_NS
        for topic, frame in rep.on_tick(now) or []:
            assert isinstance(frame, f.Frame)
            assert codec.FrameDecoder().decode(topic, codec.encode(frame)) is not None
            sent += 1
    assert rep.loops >= 3 and sent >= 12


# -- the same on a running stack ------------------------------------------------------------------


def test_running_stack_keeps_publishing_after_a_hostile_skeleton(monkeypatch: pytest.MonkeyPatch) -> None:
    """replay -> mapping, classify -> blend as processes; one ``seq=0, src_t_ns=2**63-1``
    skeleton injected on the bus; creature.pose keeps flowing and the blend counts the refusal.
    Waits are on counts with generous bounds, never fixed sleeps."""
    import shutil
    import tempfile
    import time

    from services.runtime.bus import Bus
    from tests.faultstack import Watcher, pipeline_launch
    from tests.test_supervisor import Stack

    base = Path(tempfile.mkdtemp(prefix="ph-", dir="/tmp"))
    monkeypatch.setenv("PUPPET_RUN_BASE", str(base / "run"))
    stack = Stack(base, "hostile", pipeline_launch(None, name="hostile", heartbeat_s=0.25, heartbeat_timeout_s=3.0))
    watch = Watcher(stack.run_dir, ["creature.pose", "sys.heartbeat"])
    inject: Bus | None = None
    try:
        poses = watch.topics["creature.pose"]
        watch.wait(lambda: len(poses.t_ns) >= 30, 60.0, lambda: f"creature poses\n{stack.stderr()[-3000:]}")
        inject = Bus("_inject", stack.run_dir, [])
        missing = inject.wait_for_subscribers({"capture.skeleton": 2}, 20.0, names=["mapping", "classify"])
        assert not missing, missing
        sk = msgspec.structs.replace(INPUT[0], seq=0, t_ns=time.monotonic_ns(), src_t_ns=2**63 - 1)
        t_inject = time.monotonic_ns()
        inject.publish("capture.skeleton", sk)
        # Pumped until 3 s after the injection (bounded): then the second and third seconds after it
        # must hold nearly all their poses (30 Hz), from the same blend process (no restart: the
        # supervisor's stall rule would only bring it back after 5 s).
        t1, t3 = t_inject + 1_000_000_000, t_inject + 3_000_000_000
        watch.wait(lambda: time.monotonic_ns() > t3, 30.0, "3 s after the injection")
        flowing = sum(1 for t in poses.t_ns if t1 < t <= t3)
        assert flowing >= 45, f"{flowing} creature poses in the 2 s from 1 s after the injection"
        watch.wait(lambda: (hb := watch.last_hb.get("blend")) is not None and hb.refused >= 1, 10.0,
                   "the blend's heartbeat to count the refused frames")
        st = stack.status()
        assert st is not None and st["services"]["blend"]["restarts"] == 0, st
    finally:
        if inject is not None:
            inject.close()
        watch.close()
        stack.cleanup()
        shutil.rmtree(base, ignore_errors=True)


def test_a_late_delivery_does_not_make_the_next_frames_look_early() -> None:
    """The time rule compares lags (local time - frame time) with the smallest seen, so a frame
    delivered 0.6 s late (a stalled loop), with nothing after it for a while (dropped), does not
    get the prompt frames after that refused."""
    p = Pipeline.make()
    now = T0
    poses = []
    for k in range(50):
        if 21 <= k <= 35:
            continue  # lost after the late one (latest-value drops, a pause upstream)
        t = T0 + k * FRAME_NS
        now = max(now, t + 2_000_000 + (600_000_000 if k == 20 else 0))  # pose 20 arrives 0.6 s late
        pose = f.CreaturePose(seq=k, t_ns=t, src_t_ns=t, dof_set=PROFILE.dof_set, values=[0.0] * len(PROFILE.dof_names))
        poses.append(p.servo.on_pose(pose, now))
        d = f.DirectPose(seq=k, t_ns=t, src_t_ns=t, dof_set=PROFILE.dof_set, values=[0.0] * len(PROFILE.dof_names))
        p.blend.add_direct(d, now)
        p.blend.flush(now + p.blend.timeout_ns)
    assert all(poses) and p.servo.counters.implausible == 0, p.servo.counters
    assert p.blend.implausible == 0 and p.blend.late == 0
