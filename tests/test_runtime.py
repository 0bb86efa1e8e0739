"""The service runtime: rate keeper, config validation, bus, node loop."""

from __future__ import annotations

import threading
from typing import Any

import msgspec
import pytest

from protocol import codec
from protocol import frames as f
from services.runtime.bus import Bus, read_peers
from services.runtime.config import ConfigError, NodeSpec, validate_config
from services.runtime.node import Declaration, Node
from services.runtime.rate import RateKeeper
from services.runtime.runner import Runner
from tests.helpers import short_run_dir, skeleton, wait_for


def test_rate_keeper_schedules_and_reports_lag() -> None:
    rk = RateKeeper(100.0, start_ns=0)  # 10 ms period
    assert not rk.due(5_000_000)
    assert rk.due(10_000_000)
    assert rk.remaining_ns(10_000_000) == 10_000_000
    assert rk.due(23_000_000)  # 3 ms late
    assert rk.reset_lag() == pytest.approx(3.0)
    assert rk.due(100_000_000)  # very late: resync instead of bursting
    assert rk.remaining_ns(100_000_000) == 10_000_000
    assert rk.skipped >= 6
    assert rk.reset_lag() > 60


class _Cfg(msgspec.Struct, forbid_unknown_fields=True):
    rate: float = 1.0
    name: str = "x"


def test_config_unknown_key_is_named() -> None:
    assert validate_config("svc", _Cfg, {"rate": 2}).rate == 2.0
    with pytest.raises(ConfigError, match="unknown config key 'rtae'.*known keys: rate, name"):
        validate_config("svc", _Cfg, {"rtae": 2})
    with pytest.raises(ConfigError, match="svc"):
        validate_config("svc", _Cfg, {"rate": "fast"})


def test_bus_waits_for_subscribers_and_filters_exact_topics() -> None:
    with short_run_dir() as d:
        pub = Bus("pub", d, [])
        assert [p.name for p in read_peers(d)] == ["pub"]
        assert pub.missing_subscribers({"creature.pose": 1}) == {"creature.pose": 1}
        sub = Bus("sub", d, ["creature.pose"], publish=False)
        assert pub.wait_for_subscribers({"creature.pose": 1}, 5.0) == {}
        pub.publish("p2/creature.pose", f.CreaturePose(values=[1.0]))  # not subscribed: prefix differs
        pub.publish("creature.pose", f.CreaturePose(seq=1, values=[1.0]))
        got = wait_for(sub.recv_all, what="a frame")
        assert [t for t, _ in got] == ["creature.pose"]  # type: ignore[union-attr]
        sub.close()
        pub.close()
        assert read_peers(d) == []


def test_bus_waits_for_named_subscribers_not_just_a_count() -> None:
    # A watching tool's subscription must not stand in for a service that has not connected
    # yet (the soak found the recorder missing a replay's first frames that way).
    with short_run_dir() as d:
        pub = Bus("pub", d, [])
        watcher = Bus("_watch", d, ["capture.skeleton"], publish=False)
        wait_for(lambda: not pub.missing_subscribers({"capture.skeleton": 1}), what="the watcher")
        # The count is met, the named subscriber is not: still missing, and a short wait says so.
        assert pub.missing_subscribers({"capture.skeleton": 1}, ["recorder"]) == {
            "subscriber recorder": 1
        }
        assert pub.wait_for_subscribers({"capture.skeleton": 1}, 0.2, names=["recorder"]) == {
            "subscriber recorder": 1
        }
        recorder = Bus("recorder", d, ["capture.skeleton", "sys.heartbeat"], publish=False)
        assert pub.wait_for_subscribers({"capture.skeleton": 2}, 5.0, names=["recorder"]) == {}
        assert pub.subscriber_names["recorder"] == 1 and pub.subscriber_names["_watch"] == 1
        # The marker is not a topic: nothing arrives on it, the real topic still does.
        pub.publish("capture.skeleton", skeleton(seq=3))
        got = wait_for(recorder.recv_all, what="a frame")
        assert [t for t, _ in got] == ["capture.skeleton"]  # type: ignore[union-attr]
        recorder.close()
        wait_for(lambda: pub.missing_subscribers({}, ["recorder"]) != {}, what="the recorder gone")
        watcher.close()
        pub.close()


class Relay(Node):
    """Republishes skeletons as direct poses; optionally crashes."""

    class Config(msgspec.Struct, forbid_unknown_fields=True):
        crash_at: int = -1

    closed = False

    @classmethod
    def declare(cls, config: Any) -> Declaration:
        return Declaration(inputs={"capture.skeleton": "latest"}, outputs=["mapping.direct"])

    def on_frame(self, topic: str, frame: f.Frame, now_ns: int) -> Any:
        if frame.seq == self.config.crash_at:
            raise RuntimeError("boom")
        return [("mapping.direct", f.DirectPose(seq=frame.seq, src_t_ns=frame.src_t_ns, values=[float(frame.seq)]))]

    def close(self, now_ns: int) -> None:
        type(self).closed = True


def _start(node: Node, d: Any, expect: dict[str, int] | None = None) -> tuple[Runner, threading.Thread, list[int]]:
    spec = NodeSpec(name=node.name, type="relay", run_dir=str(d), expect_subscribers=expect or {}, heartbeat_s=0.2)
    runner = Runner(node, spec)
    codes: list[int] = []
    th = threading.Thread(target=lambda: codes.append(runner.run()), daemon=True)
    th.start()
    return runner, th, codes


def test_runner_relays_heartbeats_and_always_closes() -> None:
    with short_run_dir() as d:
        sink = Bus("sink", d, ["mapping.direct", "sys.heartbeat"], publish=False)
        node = Relay("relay", Relay.Config(crash_at=5))
        runner, th, codes = _start(node, d, {"mapping.direct": 1, "sys.heartbeat": 1})
        src = Bus("src", d, [])
        wait_for(lambda: not src.missing_subscribers({"capture.skeleton": 1}), what="relay subscribed")
        got: list[tuple[str, bytes]] = []

        def have_heartbeat() -> bool:
            sink.refresh_peers()
            got.extend(sink.recv_all())
            return any(t == "sys.heartbeat" for t, _ in got)

        wait_for(have_heartbeat, what="heartbeat")
        hb = codec.decode_strict(next(p for t, p in got if t == "sys.heartbeat"))
        assert isinstance(hb, f.Heartbeat) and hb.service == "relay" and hb.protocol_version >= 1
        for i in range(3):
            src.publish("capture.skeleton", skeleton(i, t_ns=1))
            wait_for(lambda: any(t == "mapping.direct" for t, _ in sink.recv_all()), what=f"relayed {i}")
        src.publish_raw("capture.skeleton", b"\x00garbage")  # counted, not fatal
        wait_for(lambda: runner.decoder.rejected == 1, what="rejection counted")
        assert th.is_alive()
        src.publish("capture.skeleton", skeleton(5))  # crash_at
        th.join(5)
        assert not th.is_alive() and codes == [1]
        assert Relay.closed
        src.close()
        sink.close()


def test_runner_latest_value_keeps_the_newest_and_counts_drops() -> None:
    with short_run_dir() as d:
        node = Relay("relay2", Relay.Config())
        runner = Runner(node, NodeSpec(name="relay2", type="relay", run_dir=str(d)))
        published: list[tuple[str, f.Frame]] = []
        burst = [("capture.skeleton", codec.encode(skeleton(i))) for i in range(50)]
        runner.bus.recv_all = lambda max_messages=0: burst  # type: ignore[method-assign]
        runner.publish = lambda outs, now: published.extend(outs or [])  # type: ignore[method-assign]
        runner.handle_inputs(1)
        assert [fr.seq for _, fr in published] == [49]
        assert runner.stats.frames_in == 50 and runner.stats.dropped == 49
        runner.bus.close()
