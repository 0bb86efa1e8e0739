"""Capture sources and the capture service.

OpenNI2 runs against the real Debian ``libopenni2-0`` (the test setup installs it); NiTE2 is
proprietary and in no registry, so its frame conversion is tested with fakes of its API objects
(the one allowed fake). OSC goes over loopback with real packets from python-osc; files are the
shared CMU BVH and a skeleton CSV written here; two performers run end to end through a capture
service process and the bus.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import numpy as np
import pytest
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder
from pythonosc.udp_client import SimpleUDPClient

from hw.sources.base import EXIT_SOURCE_UNAVAILABLE, DeviceClock, RawSkeleton
from hw.sources.file import FileOptions, FileSource
from hw.sources.openni2 import ConvertState, OpenNI2Source, convert_frame
from hw.sources.osc import OscOptions, OscSource
from hw.sources.replay import ReplayOptions, ReplaySource
from protocol import codec
from protocol import frames as f
from protocol.recording import write_frames
from puppetry.conditioning import JointConditioner
from puppetry.human import INDEX, JOINTS, NUM_JOINTS
from services.capture.node import CaptureConfig, CaptureCore, CaptureNode
from services.runtime.bus import Bus
from services.runtime.config import NodeSpec, validate_config
from tests.helpers import short_run_dir, wait_for

REPO = Path(__file__).resolve().parent.parent
BVH = Path("/work/shared/data/cmu-131/131_01.bvh")
S = 1_000_000_000
MULTIARCH_LIB = Path("/usr/lib/x86_64-linux-gnu/libOpenNI2.so.0")


def cfg(**kw: object) -> CaptureConfig:
    return validate_config("capture", CaptureConfig, {"source": "osc", **kw})


def clean_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("OPENNI2_REDIST", "NITE2_REDIST"))}
    env["PYTHONPATH"] = str(REPO)
    env.update(extra)
    return env


# -- a standing pose in OpenNI millimetres (x to the sensor's right) ------------------------------

#: Joint offsets (metres, stack convention: performer's right = +x) of a person standing upright.
BODY = {
    "head": (0.0, 0.65, 0.0), "neck": (0.0, 0.45, 0.0), "torso": (0.0, 0.2, 0.0),
    "left_shoulder": (-0.18, 0.45, 0.0), "right_shoulder": (0.18, 0.45, 0.0),
    "left_elbow": (-0.2, 0.15, 0.0), "right_elbow": (0.2, 0.15, 0.0),
    "left_hand": (-0.22, -0.1, 0.0), "right_hand": (0.22, -0.1, 0.0),
    "left_hip": (-0.1, 0.0, 0.0), "right_hip": (0.1, 0.0, 0.0),
    "left_knee": (-0.1, -0.45, 0.0), "right_knee": (0.1, -0.45, 0.0),
    "left_foot": (-0.1, -0.9, 0.0), "right_foot": (0.1, -0.9, 0.0),
}


def pose_m(x: float, z: float) -> np.ndarray:
    """(15,3) stack-convention metres of a person standing at (x, 0, z)."""
    return np.array([BODY[j] for j in JOINTS]) + np.array([x, 0.0, z])


# -- fakes of the NiTE API objects (the only fake: NiTE is proprietary) ----------------------------


@dataclass
class FakePoint:
    x: float
    y: float
    z: float


@dataclass
class FakeJoint:
    position: FakePoint
    positionConfidence: float


@dataclass
class FakeSkeleton:
    state: int
    joints: list[FakeJoint]


@dataclass
class FakeUser:
    id: int
    state: int  # NiTE user state: 1 new, 2 visible, 3 lost
    skeleton: FakeSkeleton

    def is_new(self) -> bool:
        return self.state == 1

    def is_visible(self) -> bool:
        return self.state == 2

    def is_lost(self) -> bool:
        return self.state == 3


@dataclass
class FakeFrame:
    users: list[FakeUser]
    timestamp: int = 0  # microseconds
    closed: bool = False

    def close(self) -> None:
        self.closed = True


def nite_user(uid: int, pos_m: np.ndarray | None, state: int = 2, skel: int = 2, conf: float = 1.0,
              conf_per_joint: dict[str, float] | None = None) -> FakeUser:
    """A NiTE user whose joints sit at ``pos_m`` (stack metres) expressed as NiTE reports them."""
    joints = []
    for j, name in enumerate(JOINTS):
        if pos_m is None:
            joints.append(FakeJoint(FakePoint(0.0, 0.0, 0.0), 0.0))
            continue
        x, y, z = pos_m[j]
        c = (conf_per_joint or {}).get(name, conf)
        joints.append(FakeJoint(FakePoint(-x * 1000.0, y * 1000.0, z * 1000.0), c))  # OpenNI mm
    return FakeUser(uid, state, FakeSkeleton(skel, joints))


@dataclass
class FakeTracker:
    frames: list[FakeFrame]
    started: list[int] = field(default_factory=list)

    def read_frame(self) -> FakeFrame:
        return self.frames.pop(0)

    def start_skeleton_tracking(self, uid: int) -> None:
        self.started.append(uid)


# -- OpenNI2 against the real library ----------------------------------------------------------------


def test_debian_libopenni2_initialises_from_the_multiarch_folder(tmp_path: Path) -> None:
    assert MULTIARCH_LIB.is_file(), "the test setup must install Debian's libopenni2-0"
    script = (
        "import json\n"
        "from openni import openni2\n"
        "own = ''\n"
        "try:\n"
        "    openni2.initialize()\n"
        "except Exception as e:\n"
        "    own = str(e)\n"
        "from hw.sources.openni2 import initialize_openni2\n"
        "mod, path = initialize_openni2()\n"
        "v = mod.get_version()\n"
        "print(json.dumps({'own': own, 'path': path, 'init': mod.is_initialized(),\n"
        "                  'version': [v.major, v.minor], 'uris': mod.Device.enumerate_uris()}))\n"
    )
    r = subprocess.run([sys.executable, "-c", script], check=False, capture_output=True, text=True, timeout=30,
                       cwd=tmp_path, env=clean_env())
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    # The package's own search misses Debian's folder and versioned name; ours finds it.
    assert "/usr/lib/libOpenNI2.so: file does not exist" in out["own"]
    assert out["path"] == str(MULTIARCH_LIB)
    assert out["init"] is True and out["version"] == [2, 2]
    assert out["uris"] == []  # no sensor on a CI machine


def test_no_device_exits_4_with_what_is_missing_and_no_frames(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "services.cli.capture_cmd", "--source", "openni2", "--print"],
                       check=False, capture_output=True, text=True, timeout=30, cwd=tmp_path, env=clean_env())
    assert r.returncode == EXIT_SOURCE_UNAVAILABLE == 4
    assert r.stdout == ""  # not one frame printed
    err = r.stderr
    assert "no depth sensor" in err and str(MULTIARCH_LIB) in err and "no devices found" in err
    assert "NiTE2 is missing (NITE2_REDIST is not set)" in err
    assert str(tmp_path / "libNiTE2.so") in err  # where it looked
    assert "NITE2_REDIST" in err.split("fix:")[-1]


def test_missing_library_message_lists_every_path_and_the_variables(tmp_path: Path) -> None:
    redist = tmp_path / "redist"
    redist.mkdir()
    script = (
        "import hw.sources.openni2 as o\n"
        "o.MULTIARCH_DIRS = ()  # as on a machine without libopenni2-0\n"
        "try:\n"
        "    o.OpenNI2Source().open()\n"
        "except o.SourceUnavailable as e:\n"
        "    print(sorted(e.missing)); print(e)\n"
    )
    r = subprocess.run([sys.executable, "-c", script], check=False, capture_output=True, text=True, timeout=30,
                       cwd=tmp_path, env=clean_env(OPENNI2_REDIST=str(redist)))
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0] == "['nite2', 'openni2']"
    text = r.stdout
    for p in (redist / "libOpenNI2.so", tmp_path / "libOpenNI2.so", "/lib/libOpenNI2.so",
              "/usr/lib/libOpenNI2.so", "/usr/local/lib/libOpenNI2.so"):
        assert str(p) in text
    assert "set OPENNI2_REDIST" in text and "NITE2_REDIST" in text
    assert "OPENNI2_REDIST is not set" not in text  # it was set, to a folder without the library


def test_service_process_exits_4_and_publishes_nothing(tmp_path: Path) -> None:
    with short_run_dir() as d:
        sink = Bus("sink", d, ["capture.skeleton"], publish=False)
        spec = NodeSpec(name="cap", type="capture", run_dir=str(d), config={"source": "openni2"})
        spec_path = d / "cap.json"
        spec_path.write_bytes(msgspec.json.encode(spec))
        r = subprocess.run([sys.executable, "-m", "services.node", str(spec_path)], capture_output=True,
                           text=True, timeout=30, cwd=tmp_path, env=clean_env(), check=False)
        sink.refresh_peers()
        got = sink.recv_all()
        sink.close()
    assert r.returncode == 4, r.stderr
    assert "no depth sensor" in r.stderr and "NITE2_REDIST" in r.stderr
    assert got == []


# -- NiTE frame conversion (fake API objects) --------------------------------------------------------


def test_nite_conversion_units_convention_confidence_and_timestamps() -> None:
    p = pose_m(0.3, 2.0)
    frame = FakeFrame([nite_user(1, p, conf_per_joint={"left_hand": 0.5, "right_foot": 0.0})], timestamp=5_000_000)
    state = ConvertState()
    started: list[int] = []
    recs = convert_frame(frame, host_ns=100 * S, state=state, start_tracking=started.append)
    assert len(recs) == 1
    r = recs[0]
    assert r.performer == 1 and r.tracked and r.source == "openni2:user1"
    ok = np.arange(NUM_JOINTS) != INDEX["right_foot"]
    np.testing.assert_allclose(r.positions[ok], p[ok], atol=1e-6)  # mm -> m, x negated back
    # The performer's right hand is at larger x than the left, as the stack convention says.
    assert r.positions[INDEX["right_hand"], 0] > r.positions[INDEX["left_hand"], 0]
    assert np.all(np.isnan(r.positions[INDEX["right_foot"]])) and r.conf[INDEX["right_foot"]] == 0
    assert r.conf[INDEX["left_hand"]] == 0.5 and r.conf[INDEX["head"]] == 1.0
    assert r.t_ns == 100 * S  # first frame anchors the device clock
    # 33 ms of device time later, delivered 5 ms late: the device's spacing is kept.
    recs = convert_frame(FakeFrame([nite_user(1, p)], timestamp=5_033_000), 100 * S + 38_000_000, state)
    assert recs[0].t_ns == 100 * S + 33_000_000
    assert started == []  # a user already tracked (not new) is not restarted


def test_nite_new_calibrating_tracked_and_lost_users() -> None:
    p = pose_m(0.0, 2.5)
    tracker = FakeTracker([
        FakeFrame([nite_user(4, p, state=1, skel=0)]),  # new: ask NiTE to track it
        FakeFrame([nite_user(4, p, state=2, skel=1)]),  # calibrating: no skeleton yet
        FakeFrame([nite_user(4, p, state=2, skel=2)]),  # tracked
        FakeFrame([nite_user(4, None, state=3, skel=0)]),  # lost
        FakeFrame([]),
    ])
    src = OpenNI2Source(tracker=tracker)
    src.open()
    assert src.poll(1 * S) == [] and tracker.started == [4]
    assert src.poll(2 * S) == []
    tracked = src.poll(3 * S)
    assert len(tracked) == 1 and tracked[0].tracked and tracked[0].valid.all()
    lost = src.poll(4 * S)
    assert len(lost) == 1 and not lost[0].tracked and lost[0].performer == 4
    assert src.poll(5 * S) == []  # reported once
    # A user that vanishes from the frame without a LOST state is reported lost too.
    state = ConvertState()
    convert_frame(FakeFrame([nite_user(2, p)]), 1, state)
    gone = convert_frame(FakeFrame([]), 2, state)
    assert [(g.performer, g.tracked) for g in gone] == [(2, False)]


def test_closest_user_is_followed_and_kept_until_lost() -> None:
    core = CaptureCore(cfg(reacquire_blend_s=0.3))
    near, far = pose_m(0.5, 1.8), pose_m(-0.5, 3.0)
    frames = [FakeFrame([nite_user(1, far), nite_user(2, near)], timestamp=0)]
    # User 1 then walks closer than user 2: the stream stays with user 2 while it is tracked.
    frames += [FakeFrame([nite_user(1, pose_m(-0.5, 1.2)), nite_user(2, near)]) for _ in range(3)]
    frames += [FakeFrame([nite_user(1, pose_m(-0.5, 1.2)), nite_user(2, None, state=3, skel=0)])]
    frames += [FakeFrame([nite_user(1, pose_m(-0.5, 1.2))]) for _ in range(12)]
    src = OpenNI2Source(tracker=FakeTracker(frames))
    src.open()
    outs: list[f.Skeleton] = []
    for i in range(len(frames)):
        outs += [fr for _, fr in core.step(i * 33_333_333, src.poll(i * 33_333_333))]  # type: ignore[misc]
    torso = INDEX["torso"]
    tracked = [o for o in outs if o.flags & f.SKEL_TRACKED]
    first4 = tracked[:4]
    assert all(abs(o.pos[3 * torso] - 0.5) < 1e-9 for o in first4)  # user 2 (x = +0.5)
    lost = [o for o in outs if o.flags & f.SKEL_LOST]
    assert len(lost) == 1 and lost[0].conf == [0.0] * 15
    assert lost[0].pos == first4[-1].pos  # holds the last pose
    after = tracked[4:]
    xs = [o.pos[3 * torso] for o in after]
    assert xs[0] == pytest.approx(0.5)  # no jump: the first frame of user 1 is the held pose
    assert all(b <= a + 1e-9 for a, b in itertools.pairwise(xs))  # crossfades towards user 1 ...
    assert xs[-1] == pytest.approx(-0.5)  # ... and arrives
    assert [o.seq for o in outs] == list(range(len(outs)))
    assert all(o.performer == 0 and o.source.startswith("openni2:user") for o in tracked)


def test_a_given_user_id_only() -> None:
    core = CaptureCore(cfg(performer="7"))
    raws = [RawSkeleton(3, 1, pose_m(0, 1.5), np.ones(15)), RawSkeleton(7, 1, pose_m(1, 3), np.ones(15))]
    outs = core.step(1, raws)
    assert len(outs) == 1 and outs[0][1].pos[3 * INDEX["torso"]] == pytest.approx(1.0)  # type: ignore[union-attr]


def test_loss_holds_at_a_low_rate_and_reacquisition_has_no_jump() -> None:
    c = cfg(lost_timeout_s=0.5, lost_rate_hz=2.0, reacquire_blend_s=0.3)
    core = CaptureCore(c)
    dt = 33_333_333
    p0, p1 = pose_m(0.0, 2.0), pose_m(1.0, 2.5)
    out: list[f.Skeleton] = []
    t = 0
    for _ in range(10):
        out += [fr for _, fr in core.step(t, [RawSkeleton(1, t, p0, np.ones(15))])]  # type: ignore[misc]
        t += dt
    # Silence for 3 s (the tracker said nothing): lost after 0.5 s, then 2 frames a second.
    end = t + 3 * S
    while t < end:
        out += [fr for _, fr in core.step(t, [])]  # type: ignore[misc]
        t += dt
    lost = [o for o in out if o.flags & f.SKEL_LOST]
    assert len(lost) == 5  # 1 at the loss (0.5 s) + 2 Hz over the remaining 2.5 s
    assert all(o.pos == out[9].pos and max(o.conf) == 0.0 for o in lost)
    assert not any(o.flags & f.SKEL_TRACKED for o in lost)
    # The conditioner alone resumes at the new position at once (it fills gaps, it does not
    # smooth found joints): that is why the service crossfades.
    jc = JointConditioner()
    jc.step(0.0, p0, np.ones(15))
    np.testing.assert_allclose(jc.step(3.0, p1, np.ones(15))[0], p1)
    back: list[f.Skeleton] = []
    for _ in range(15):
        back += [fr for _, fr in core.step(t, [RawSkeleton(1, t, p1, np.ones(15))])]  # type: ignore[misc]
        t += dt
    pos = np.array([b.pos for b in back]).reshape(len(back), 15, 3)
    np.testing.assert_allclose(pos[0], p0)  # resumes from the held pose
    steps = np.abs(np.diff(pos[:, INDEX["torso"], 0]))
    assert steps.max() < 0.2  # ~1 m over 0.3 s at 30 Hz: about 0.11 m per frame, never a jump
    np.testing.assert_allclose(pos[-1], p1, atol=1e-9)
    assert core.streams[0].reacquired == 1


def test_missing_and_low_confidence_joints_are_filled_and_flagged() -> None:
    core = CaptureCore(cfg())
    p = pose_m(0.0, 2.0)
    core.step(0, [RawSkeleton(1, 0, p, np.ones(15))])
    q = p.copy()
    q[INDEX["left_hand"]] = np.nan
    conf = np.ones(15)
    conf[INDEX["right_hand"]] = 0.1  # below min_conf
    (_, fr), = core.step(33_000_000, [RawSkeleton(1, 33_000_000, q, conf)])
    assert isinstance(fr, f.Skeleton)
    assert all(np.isfinite(fr.pos)) and fr.flags & f.SKEL_EXTRAPOLATED and fr.flags & f.SKEL_TRACKED
    assert fr.conf[INDEX["left_hand"]] == 0 and fr.conf[INDEX["right_hand"]] == 0
    np.testing.assert_allclose(fr.pos[3 * INDEX["left_hand"]: 3 * INDEX["left_hand"] + 3], p[INDEX["left_hand"]])


def test_several_performers_get_their_own_streams_and_lost_slots_are_refilled() -> None:
    core = CaptureCore(cfg(namespace_per_performer=True, performers=2, namespaces={"1": "left", "2": "right"}))
    assert core.topics == ["left/capture.skeleton", "right/capture.skeleton"]
    a, b = pose_m(-1.0, 2.0), pose_m(1.0, 2.0)
    out = core.step(0, [RawSkeleton(5, 0, a, np.ones(15)), RawSkeleton(9, 0, b, np.ones(15))])
    assert [(t, fr.performer) for t, fr in out] == [("left/capture.skeleton", 1), ("right/capture.skeleton", 2)]  # type: ignore[union-attr]
    out = core.step(10, [RawSkeleton.lost(5, 10), RawSkeleton(9, 10, b, np.ones(15))])
    assert [(t, fr.flags & f.SKEL_LOST) for t, fr in out] == [("left/capture.skeleton", f.SKEL_LOST), ("right/capture.skeleton", 0)]  # type: ignore[union-attr]
    # A third person (or the first one with a new tracker id) takes the lost stream, not a new one.
    out = core.step(20, [RawSkeleton(11, 20, a, np.ones(15)), RawSkeleton(9, 20, b, np.ones(15))])
    assert sorted(t for t, _ in out) == ["left/capture.skeleton", "right/capture.skeleton"]
    # With every stream taken, a further user is ignored.
    out = core.step(30, [RawSkeleton(11, 30, a, np.ones(15)), RawSkeleton(9, 30, b, np.ones(15)),
                         RawSkeleton(12, 30, a, np.ones(15))])
    assert len(out) == 2


def test_device_clock_never_runs_ahead_and_reanchors() -> None:
    dc = DeviceClock()
    assert dc.to_host(1_000, 50_000) == 50_000
    assert dc.to_host(2_000, 60_000) == 51_000  # delivered late: the device spacing wins
    assert dc.to_host(3_000, 51_500) == 51_500  # a faster delivery tightens the offset
    assert dc.to_host(500, 70_000) == 70_000  # device clock went back: re-anchor


# -- OSC over loopback ---------------------------------------------------------------------------------


@pytest.fixture
def osc() -> Iterator[tuple[OscSource, SimpleUDPClient]]:
    src = OscSource(OscOptions(port=0, units="mm", rate_hz=30.0))
    src.open()
    client = SimpleUDPClient("127.0.0.1", src.port)
    yield src, client
    src.close()


def receive(src: OscSource, n: int, now_ns: int = 0, timeout_s: float = 5.0) -> list[RawSkeleton]:
    """Poll until ``n`` records arrived (UDP on loopback is quick but not instantaneous)."""
    got: list[RawSkeleton] = []

    def enough() -> bool:
        got.extend(src.poll(now_ns))
        return len(got) >= n

    wait_for(enough, timeout_s, f"{n} OSC frames")
    return got


def oscelton_frame(client: SimpleUDPClient, user: int, p_m: np.ndarray, conf: float | None = None) -> None:
    names = {"left_shoulder": "l_shoulder", "right_shoulder": "r_shoulder", "left_elbow": "l_elbow",
             "right_elbow": "r_elbow", "left_hand": "l_hand", "right_hand": "r_hand", "left_hip": "l_hip",
             "right_hip": "r_hip", "left_knee": "l_knee", "right_knee": "r_knee", "left_foot": "l_foot",
             "right_foot": "r_foot"}
    for j, name in enumerate(JOINTS):
        x, y, z = p_m[j] * 1000.0
        args: list[object] = [names.get(name, name), user, float(-x), float(y), float(z)]  # OpenNI mm
        if conf is not None:
            args.append(conf)
        client.send_message("/joint", args)


def test_oscelton_joints_users_units_and_lost_user(osc: tuple[OscSource, SimpleUDPClient]) -> None:
    src, client = osc
    client.send_message("/new_user", [1])
    client.send_message("/new_skel", [1])
    oscelton_frame(client, 1, pose_m(0.4, 2.2), conf=0.75)
    oscelton_frame(client, 2, pose_m(-0.4, 2.6))
    recs = receive(src, 2)
    by = {r.performer: r for r in recs}
    np.testing.assert_allclose(by[1].positions, pose_m(0.4, 2.2), atol=1e-4)  # mm, OpenNI x
    np.testing.assert_allclose(by[2].positions, pose_m(-0.4, 2.6), atol=1e-4)
    assert np.all(by[1].conf == 0.75) and np.all(by[2].conf == 1.0)
    assert src.users == {1, 2}
    client.send_message("/lost_user", [1])
    lost = receive(src, 1)
    assert [(r.performer, r.tracked) for r in lost] == [(1, False)] and src.users == {2}


def test_nimate_basic_names_user_suffix_sync_and_partial_frames(osc: tuple[OscSource, SimpleUDPClient]) -> None:
    src, client = osc
    p = pose_m(0.2, 2.0)
    names = {j: "_".join(w.capitalize() for w in j.split("_")) for j in JOINTS}  # Left_Hand ...
    # NI mate's own addresses carry no leading slash; one bundle per frame, sync at the end.
    bundle = OscBundleBuilder(IMMEDIATELY)
    for j, name in enumerate(JOINTS[:10]):  # ten joints only: the sync ends the frame early
        m = OscMessageBuilder(f"{names[name]}_2")
        for v in (-p[j, 0] * 1000, p[j, 1] * 1000, p[j, 2] * 1000, 0.0, 0.0, 0.0, 1.0):  # + orientation
            m.add_arg(float(v))
        bundle.add_content(m.build())
    bundle.add_content(OscMessageBuilder("/NI_mate_sync").build())
    client.send(bundle.build())
    (r,) = receive(src, 1)
    assert src.malformed == 0
    assert r.performer == 2 and r.valid.sum() == 10
    np.testing.assert_allclose(r.positions[:10], p[:10], atol=1e-4)
    assert np.all(np.isnan(r.positions[10:]))
    # Without a sync, a partial frame goes out one nominal period after its first joint.
    client.send_message("Head", [0.0, 1600.0, 2000.0])
    early: list[RawSkeleton] = []
    wait_for(lambda: early.extend(src.poll(0)) or src.messages >= 12, 5.0, "head message")
    assert early == []
    (late,) = src.poll(34_000_000)
    assert late.performer == 1 and late.valid.sum() == 1
    np.testing.assert_allclose(late.positions[INDEX["head"]], (0.0, 1.6, 2.0))


def test_joint_map_units_and_convention_options() -> None:
    opts = OscOptions(port=0, units="cm", convention="stack",
                      joint_map={"Kopf": "head", "HandL": "left_hand"})
    src = OscSource(opts)
    src.open()
    try:
        client = SimpleUDPClient("127.0.0.1", src.port)
        client.send_message("/joint", ["Kopf", 3, 10.0, 170.0, 250.0])
        client.send_message("/joint", ["HandL", 3, -30.0, 90.0, 240.0])
        client.send_message("/joint", ["Kopf", 3, 11.0, 170.0, 250.0])  # repeat: the next frame began
        client.send_message("/joint", ["Nose", 3, 0.0, 0.0, 0.0])  # unknown: ignored, counted
        got: list[RawSkeleton] = []
        wait_for(lambda: got.extend(src.poll(0)) or src.messages >= 4, 5.0, "osc messages")
        (r,) = got
        np.testing.assert_allclose(r.positions[INDEX["head"]], (0.1, 1.7, 2.5))  # cm, x kept
        np.testing.assert_allclose(r.positions[INDEX["left_hand"]], (-0.3, 0.9, 2.4))
        assert src.unknown_names == {"Nose": 1}
    finally:
        src.close()
    with pytest.raises(ValueError, match="stack joints"):
        OscOptions(joint_map={"x": "tail"})


# -- files and recordings ----------------------------------------------------------------------------


def test_bvh_file_plays_in_real_time_once_and_looping() -> None:
    src = FileSource(FileOptions(path=str(BVH)))
    src.open()
    n = len(src.perf)  # type: ignore[arg-type]
    assert src.nominal_hz == 30.0 and n > 100
    t0 = 10 * S
    first = src.poll(t0)
    assert len(first) == 1 and first[0].t_ns == t0
    one_s = src.poll(t0 + S)
    assert len(one_s) == 30  # frames 1..30 are due within the first second at 30 Hz
    assert [r.t_ns for r in one_s][:2] == [t0 + 33_333_333, t0 + 66_666_667]
    assert src.due_ns() == t0 + 1_033_333_333
    rest = src.poll(t0 + 3600 * S)
    assert len(first) + len(one_s) + len(rest) == n and src.finished and src.due_ns() is None
    loop = FileSource(FileOptions(path=str(BVH), loop=True))
    loop.open()
    loop.poll(0)
    period = n * 33_333_333
    got = loop.poll(period + 490_000_000)
    assert loop.loops == 1 and not loop.finished and len(got) == n - 1 + 15  # 2nd pass: 0..14


def test_skeleton_csv_through_the_capture_node_has_no_nan(tmp_path: Path) -> None:
    csv = tmp_path / "take.csv"
    header = ["t"] + [f"{j}_{a}" for j in JOINTS for a in ("x", "y", "z", "conf")]
    rows = [",".join(header)]
    for i in range(20):
        cells = [f"{i / 30:.6f}"]
        p = pose_m(0.01 * i, 2.0)
        for j, name in enumerate(JOINTS):
            if name == "left_hand" and 5 <= i < 9:
                cells += ["", "", "", "0"]  # a dropout
            else:
                x, y, z = p[j]
                cells += [f"{-x:.4f}", f"{y:.4f}", f"{z:.4f}", "1"]  # OpenNI x
        rows.append(",".join(cells))
    csv.write_text("\n".join(rows) + "\n")
    node = CaptureNode("cap", validate_config("cap", CaptureConfig, {"source": "file", "file": {"path": str(csv), "rate_hz": 0}}))
    node.start(0)
    out = []
    t = 0
    while node.exit_code is None:
        out += node.on_tick(t)
        t += 10_000_000
    assert node.exit_code == 0 and len(out) == 20
    frames = [fr for _, fr in out]
    assert all(isinstance(fr, f.Skeleton) and all(np.isfinite(fr.pos)) for fr in frames)
    lh = INDEX["left_hand"]
    assert all(fr.flags & f.SKEL_EXTRAPOLATED and fr.conf[lh] == 0 for fr in frames[5:9])
    assert not any(fr.flags & f.SKEL_EXTRAPOLATED for fr in frames[9:])
    np.testing.assert_allclose(frames[12].pos[3 * INDEX["torso"]], 0.12 + BODY["torso"][0], atol=1e-4)


def test_replay_source_reuses_the_replay_logic(tmp_path: Path) -> None:
    rec = tmp_path / "two.mcap"
    frames = []
    for i in range(10):
        for ns, perf, x in (("p1", 1, -0.5), ("p2", 2, 0.5)):
            pos = pose_m(x, 2.0)
            flags = f.SKEL_LOST if (perf == 2 and i >= 8) else f.SKEL_TRACKED
            conf = [0.0] * 15 if flags == f.SKEL_LOST else [1.0] * 15
            frames.append((f"{ns}/capture.skeleton", f.Skeleton(seq=i, t_ns=S + i * 33_333_333, src_t_ns=S + i * 33_333_333,
                                                                 performer=perf, pos=pos.reshape(-1).tolist(), conf=conf, flags=flags)))
    write_frames(rec, frames)
    src = ReplaySource(ReplayOptions(path=str(rec)))
    src.open()
    got = src.poll(50 * S)
    assert len(got) == 2 and src.poll(50 * S) == []  # the first instant of both topics
    got += src.poll(50 * S + 2 * S)
    assert len(got) == 20 and src.finished
    assert {r.performer for r in got} == {1, 2}
    assert sum(not r.tracked for r in got) == 2
    assert got[0].t_ns == 50 * S  # restamped as live


# -- end to end ------------------------------------------------------------------------------------


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_two_performers_end_to_end_over_osc_and_the_bus(tmp_path: Path) -> None:
    port = free_udp_port()
    topics = ["p1/capture.skeleton", "p2/capture.skeleton"]
    with short_run_dir() as d:
        sink = Bus("sink", d, topics, publish=False)
        spec = NodeSpec(name="cap", type="capture", run_dir=str(d), config={
            "source": "osc", "namespace_per_performer": True, "performers": 2,
            "osc": {"port": port, "units": "mm"},
        })
        spec_path = d / "cap.json"
        spec_path.write_bytes(msgspec.json.encode(spec))
        proc = subprocess.Popen([sys.executable, "-m", "services.node", str(spec_path)], cwd=REPO,
                                env=clean_env(), stderr=subprocess.PIPE, text=True)
        try:
            wait_for(lambda: (d / "peers" / "cap.json").exists(), 15.0, "capture announced")
            client = SimpleUDPClient("127.0.0.1", port)
            got: dict[str, list[f.Skeleton]] = {t: [] for t in topics}

            def both() -> bool:
                oscelton_frame(client, 1, pose_m(-0.6, 2.0))  # user 1 arrives first: stream p1
                time.sleep(0.005)
                oscelton_frame(client, 2, pose_m(0.6, 2.4))
                sink.refresh_peers()
                for t, payload in sink.recv_all():
                    got[t].append(codec.decode_strict(payload))  # type: ignore[arg-type]
                return all(len(v) >= 3 for v in got.values())

            wait_for(both, 15.0, "frames on both performer streams")
            proc.send_signal(signal.SIGTERM)
            code = proc.wait(10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)
            sink.close()
    assert code == 0, proc.stderr.read() if proc.stderr else ""
    torso = INDEX["torso"]
    for topic, perf, x in (("p1/capture.skeleton", 1, -0.6), ("p2/capture.skeleton", 2, 0.6)):
        frames = got[topic]
        assert all(fr.performer == perf and fr.flags & f.SKEL_TRACKED for fr in frames)
        assert all(fr.pos[3 * torso] == pytest.approx(x, abs=1e-4) for fr in frames)
        assert [fr.seq for fr in frames] == sorted(fr.seq for fr in frames)


def test_cli_print_shows_frames_of_a_file() -> None:
    r = subprocess.run([sys.executable, "-m", "services.cli.capture_cmd", "--source", "file", "--file", str(BVH),
                        "--print", "--count", "3", "--performers", "1"],
                       check=False, capture_output=True, text=True, timeout=30, cwd=REPO, env=clean_env())
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert len(lines) == 3
    assert lines[0].startswith("p1/capture.skeleton performer=1 seq=0 tracked=15/15 flags=TRACKED head=(")
    assert "left_hand=(" in lines[2] and "seq=2" in lines[2]
