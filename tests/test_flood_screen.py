"""Cheap rejection under a flood (issue 17 item 10): garbage is refused from its bytes, counted
with its reason, and never reaches the msgpack decoder; a good pose in the same burst still
reaches the servo. No sockets, no clocks, no timing bounds: a stand-in bus hands the runner one
burst, and a spy on the decoders shows what was decoded.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import pytest

from protocol import codec
from protocol import frames as f
from services.runtime.config import NodeSpec
from services.runtime.runner import Runner
from tests.faultstack import PUPPET
from tests.helpers import skeleton

NOW = 10**15


class SpyDecoders:
    """Wraps a FrameDecoder's msgspec decoders and counts what reaches them, per frame type."""

    def __init__(self, decoder: codec.FrameDecoder) -> None:
        self.calls: Counter[str] = Counter()
        real = decoder._decoder_for
        spy = self

        class Counting:
            def __init__(self, frame_type: type[f.Frame]) -> None:
                self.inner = real(frame_type)
                self.name = frame_type.__name__

            def decode(self, data: bytes) -> Any:
                spy.calls[self.name] += 1
                return self.inner.decode(data)

        decoder._decoder_for = lambda frame_type: Counting(frame_type)  # type: ignore[method-assign]


GARBAGE: list[tuple[bytes, str]] = [
    (b"", "malformed"),
    (b"\xc1" + bytes(range(40)), "malformed"),
    (b"\x93\x01\x02\x03", "invalid"),  # valid msgpack, not a map
    (b"\xa5hello", "invalid"),
    (b"\x00" * 17, "invalid"),
    (b"\x81" + b"\x00" * (codec.MAX_FRAME_BYTES + 1), "oversized"),
]


@pytest.mark.parametrize("payload,reason", GARBAGE)
def test_the_decoder_refuses_garbage_from_its_first_byte_without_decoding(payload: bytes, reason: str) -> None:
    dec = codec.FrameDecoder()
    spy = SpyDecoders(dec)
    assert dec.decode("creature.pose", payload) is None
    assert dec.rejected == dec.screened == 1 and dec.reasons[reason] == 1
    assert not spy.calls
    # What passes the screen is decoded as before: a map, valid or not.
    assert dec.decode("capture.skeleton", codec.encode(skeleton(1))) is not None
    assert dec.decode("capture.skeleton", b"\x81\xa4kind\xa3bad") is None
    assert dec.reasons["invalid"] == (2 if reason == "invalid" else 1) and dec.screened == 1
    assert spy.calls == Counter({"Skeleton": 2})


class BurstBus:
    """Hands out one burst of messages, then nothing; remembers what was published."""

    def __init__(self, inputs: Any, burst: list[tuple[str, bytes]]) -> None:
        self.inputs = set(inputs)
        self.burst = list(burst)
        self.published: list[tuple[str, Any]] = []

    def recv_all(self, max_messages: int = 10000) -> list[tuple[str, bytes]]:
        out, self.burst = self.burst[:max_messages], self.burst[max_messages:]
        return out

    def publish(self, topic: str, frame: Any, *, block_ms: int = 0) -> bool:
        self.published.append((topic, frame))
        return True

    def publish_raw(self, topic: str, payload: bytes, *, block_ms: int = 0) -> bool:
        self.published.append((topic, payload))
        return True


def _servo() -> Any:
    from services.servo.node import ServoNode, ServoServiceConfig

    node = ServoNode("servo", ServoServiceConfig(puppet=str(PUPPET)))
    node.core.start(NOW - 1_000_000_000, node.core.limiter.pos.copy())
    return node


@pytest.mark.parametrize("good_at", ["first", "middle", "last"])
def test_a_good_pose_gets_through_a_burst_of_garbage_that_is_counted_and_never_decoded(good_at: str) -> None:
    node = _servo()
    core = node.core
    n = len(core.dof_names)
    good = f.CreaturePose(seq=7, t_ns=NOW - 5_000_000, dof_set=core.dof_set, values=[0.0] * n)
    bus = BurstBus(["creature.pose", "sys.estop"], [])
    runner = Runner(node, NodeSpec(name="servo", type="servo", run_dir=""), bus=bus)  # type: ignore[arg-type]
    k = (runner.decl.drain_max - 1) // 4  # one turn takes the whole burst
    assert k >= 5
    rogue: list[tuple[str, bytes]] = []
    for i in range(k):
        rogue.append(("creature.pose", b"\xc1" + bytes([i]) * 20))  # undecodable
        rogue.append(("creature.pose", codec.encode(f.CreaturePose(  # valid, another rig's
            seq=10_000 + i, t_ns=NOW, dof_set=f"rogue{i}", values=[0.0] * n))))
        rogue.append(("sys.estop", b"\xc1junk"))  # an undecodable e-stop
        rogue.append(("sys.estop", b"\x92\x01\x02"))  # valid msgpack, not a frame
    good_msg = ("creature.pose", codec.encode(good))
    at = {"first": 0, "middle": len(rogue) // 2, "last": len(rogue)}[good_at]
    burst = [*rogue[:at], good_msg, *rogue[at:]]
    bus.burst = list(burst)
    spy = SpyDecoders(runner.decoder)
    handled = runner.handle_inputs(NOW, NOW + 10**9)
    # The good pose reached the core although 2k newer rogue poses arrived after it ("first"):
    # latest-value selection only saw what passed the screen.
    assert handled == 1
    assert core.counters.accepted == 1 and core.last_seq == 7
    # Everything else was counted with its reason, and only the good pose was decoded.
    assert spy.calls == Counter({"CreaturePose": 1})
    assert runner.decoder.reasons == Counter({"malformed": 2 * k, "invalid": k})
    assert runner.decoder.rejected == runner.decoder.screened == 3 * k
    assert node.refusals == Counter({"wrong_rig": k}) and core.counters.wrong_rig == k
    assert runner.stats.frames_in == len(burst) and runner.stats.dropped == 0
    # A newer good pose in the next burst replaces it as usual (the screen refuses no good pose).
    newer = f.CreaturePose(seq=8, t_ns=NOW, dof_set=core.dof_set, values=[0.01] * n)
    bus.burst = [("creature.pose", codec.encode(good)), *rogue[:8], ("creature.pose", codec.encode(newer)), *rogue[8:16]]
    assert runner.handle_inputs(NOW + 10_000_000, NOW + 10**9) == 1
    assert core.counters.accepted == 2 and core.last_seq == 8
    assert runner.stats.dropped == 1  # the older good pose: latest-value, as before
    assert spy.calls == Counter({"CreaturePose": 2})


def test_the_servo_screen_refuses_only_poses_that_cannot_be_for_its_rig() -> None:
    node = _servo()
    core = node.core
    n = len(core.dof_names)
    mine = codec.encode(f.CreaturePose(seq=1, t_ns=NOW, dof_set=core.dof_set, values=[0.0] * n))
    other = codec.encode(f.CreaturePose(seq=1, t_ns=NOW, dof_set="spider-48871037", values=[0.0] * n))
    assert node.screen("creature.pose", mine) is None
    assert node.screen("creature.pose", other) == "wrong_rig"
    # The id in a non-canonical string encoding (str 8 instead of fixstr) is still a pose for it.
    tag = core.dof_set.encode()
    long_form = mine.replace(bytes([0xA0 | len(tag)]) + tag, b"\xd9" + bytes([len(tag)]) + tag)
    assert long_form != mine and codec.decode_strict(long_form, f.CreaturePose).dof_set == core.dof_set
    assert node.screen("creature.pose", long_form) is None
    # Other topics are not screened by the servo (an e-stop is decoded whatever it holds).
    assert node.screen("sys.estop", codec.encode(f.EStop(engage=True, origin="test"))) is None
    assert core.counters.wrong_rig == 1
