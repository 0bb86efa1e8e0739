"""Frames, topic table and the validating decoder."""

from __future__ import annotations

import logging
import math
import random

import msgpack
import msgspec
import pytest

from protocol import PROTOCOL_VERSION, codec
from protocol import frames as f
from protocol.topics import TOPICS, UnknownTopic, spec, split_namespace


def skel(seq: int = 0) -> f.Skeleton:
    return f.Skeleton(seq=seq, t_ns=10, src_t_ns=10, pos=[0.1 * i for i in range(45)], conf=[1.0] * 15)


def sample_frames() -> list[tuple[str, f.Frame]]:
    return [
        ("capture.skeleton", skel()),
        ("mapping.direct", f.DirectPose(seq=1, dof_set="mammoth-ab12", values=[0.1, 0.2])),
        ("classify.coupled", f.CoupledPose(values=[0.0], active=1, weight=0.5, mask=[1.0], frame_index=3)),
        ("classify.state", f.ClassifierState(classes=["walk", "trunk"], fill=[0.5, 0.1], active=0)),
        ("creature.pose", f.CreaturePose(values=[0.3] * 20, flags=f.POSE_HOLD)),
        ("servo.command", f.ServoCommand(ids=[1, 2], goal=[2048, 1000])),
        ("servo.state", f.ServoState(ids=[1], position=[2048], load=[0], temperature_c=[40], voltage_dv=[120], hw_error=[0])),
        ("sys.estop", f.EStop(engage=True, origin="cli")),
        ("sys.heartbeat", f.Heartbeat(service="replay", protocol_version=PROTOCOL_VERSION)),
        ("sys.log", f.Log(service="x", level="warning", message="hello")),
    ]


def test_every_topic_has_a_sample_and_round_trips() -> None:
    samples = sample_frames()
    assert {t for t, _ in samples} == set(TOPICS)
    dec = codec.FrameDecoder()
    for topic, frame in samples:
        back = dec.decode(topic, codec.encode(frame))
        assert back == frame, topic
    assert dec.rejected == 0


def test_plain_msgpack_reads_a_frame() -> None:
    """Interop: any msgpack client sees a map with readable keys."""
    data = msgpack.unpackb(codec.encode(skel(seq=7)))
    assert data["kind"] == "skeleton"
    assert data["seq"] == 7 and data["t_ns"] == 10 and data["src_t_ns"] == 10
    assert len(data["pos"]) == 45 and len(data["conf"]) == 15


def test_plain_msgpack_writes_a_frame() -> None:
    raw = msgpack.packb({"kind": "direct_pose", "seq": 3, "t_ns": 5, "src_t_ns": 4, "dof_set": "x", "values": [1.0, 2.0]})
    frame = codec.FrameDecoder().decode("mapping.direct", raw)
    assert isinstance(frame, f.DirectPose) and frame.values == [1.0, 2.0] and frame.seq == 3


@pytest.mark.parametrize(
    "payload,reason",
    [
        (b"", "malformed"),
        (b"\xc1\xc1\xc1", "malformed"),
        (codec.encode(skel())[:-5], "malformed"),
        (msgpack.packb({"kind": "skeleton", "pos": [math.nan] * 45, "conf": [1.0] * 15}), "invalid"),
        (msgpack.packb({"kind": "skeleton", "pos": [math.inf] * 45, "conf": [1.0] * 15}), "invalid"),
        (msgpack.packb({"kind": "skeleton", "pos": [0.0] * 44, "conf": [1.0] * 15}), "invalid"),
        (msgpack.packb({"kind": "skeleton", "pos": [0.0] * 45, "conf": [2.0] * 15}), "invalid"),
        (msgpack.packb({"kind": "skeleton", "pos": "no", "conf": [1.0] * 15}), "invalid"),
        (msgpack.packb({"kind": "skeleton", "seq": -1, "pos": [0.0] * 45, "conf": [1.0] * 15}), "invalid"),
        (msgpack.packb({"kind": "direct_pose", "values": [0.0]}), "invalid"),  # wrong kind for topic
        (msgpack.packb([1, 2, 3]), "invalid"),
        (msgpack.packb({"kind": "skeleton", "pos": [0.0] * 20000, "conf": [1.0] * 15}), "invalid"),
        (b"\x00" * (codec.MAX_FRAME_BYTES + 1), "oversized"),
    ],
)
def test_bad_frames_are_counted_not_raised(payload: bytes, reason: str) -> None:
    dec = codec.FrameDecoder()
    assert dec.decode("capture.skeleton", payload) is None
    assert dec.rejected == 1 and dec.reasons[reason] == 1


def test_unknown_topic_is_rejected() -> None:
    dec = codec.FrameDecoder()
    assert dec.decode("nope.topic", codec.encode(skel())) is None
    assert dec.reasons["unknown-topic"] == 1


def test_random_bytes_never_raise() -> None:
    rng = random.Random(1)
    dec = codec.FrameDecoder()
    good = codec.encode(skel())
    for i in range(3000):
        if i % 2:
            data = bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 80)))
        else:  # mutate a valid frame
            b = bytearray(good)
            for _ in range(rng.randint(1, 6)):
                b[rng.randrange(len(b))] = rng.getrandbits(8)
            data = bytes(b)
        dec.decode("capture.skeleton", data)
    assert dec.rejected + dec.accepted == 3000
    assert dec.rejected > 2500


def test_rejections_are_logged_rate_limited(caplog: pytest.LogCaptureFixture) -> None:
    t = [0.0]
    dec = codec.FrameDecoder(logging.getLogger("t"), log_interval_s=5.0, clock=lambda: t[0])
    with caplog.at_level(logging.WARNING):
        for _ in range(100):
            dec.decode("capture.skeleton", b"garbage")
        t[0] = 6.0
        dec.decode("capture.skeleton", b"garbage")
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2
    assert "+99 more" in lines[1]
    assert dec.rejected == 101


def test_topic_table_and_namespaces() -> None:
    assert spec("capture.skeleton").frame is f.Skeleton
    assert spec("p2/capture.skeleton").frame is f.Skeleton
    assert split_namespace("p2/creature.pose") == ("p2", "creature.pose")
    with pytest.raises(UnknownTopic, match="known topics"):
        spec("capture.skel")
    for t in TOPICS.values():
        assert t.rate_hz >= 0 and t.doc


def test_decode_strict_raises() -> None:
    with pytest.raises(msgspec.DecodeError):
        codec.decode_strict(b"\xc1")
    assert isinstance(codec.decode_strict(codec.encode(skel())), f.Skeleton)
