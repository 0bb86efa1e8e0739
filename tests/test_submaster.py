"""The tools' subscriber client (:mod:`services.runtime.submaster`) against real publishers on a
private bus. Every wait is on a count or a condition, with a bound."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from protocol import frames as f
from puppetry.synth import preset, rest_take
from services.cli.main import main
from services.cli.stack import create_run_dir
from services.runtime.bus import Bus
from services.runtime.submaster import SubMaster
from tests.helpers import short_run_dir, skeleton

TOPIC = "capture.skeleton"


def _until(cond: Callable[[], bool], step: Callable[[], object], what: str, timeout_s: float = 5.0) -> None:
    """Call ``step`` until ``cond`` holds; fail naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"timed out after {timeout_s} s waiting for {what}"
        step()


def _subscribed(pub: Bus, sm: SubMaster, topic: str = TOPIC) -> None:
    """Wait until ``pub`` sees ``sm``'s subscription (``sm`` finds ``pub`` through the run dir)."""

    def step() -> None:
        sm.update(0.02)
        pub.poll_subscriptions()

    _until(lambda: not pub.missing_subscribers({topic: 1}), step, f"the subscription to {topic}")


def test_latest_frame_counts_rate_and_rejected_frames() -> None:
    with short_run_dir() as d, SubMaster("_sm", d, [TOPIC, "creature.pose"]) as sm:
        pub = Bus("capture", d, [])  # announced after the client started: found by its refresh
        try:
            _subscribed(pub, sm)
            got: list[int] = []
            for k in range(20):
                pub.publish(TOPIC, skeleton(k, t_ns=k))
            pub.publish_raw(TOPIC, b"\x93not a frame")  # counted, rejected, never raised
            _until(lambda: sm.count[TOPIC] >= 21,
                   lambda: got.extend(r.frame.seq for r in sm.update(0.05)), "21 messages")
            assert got == list(range(20))  # valid frames only, oldest first
            assert sm.rejected == 1
            latest = sm[TOPIC]
            assert isinstance(latest, f.Skeleton) and latest.seq == 19
            assert sm.count["creature.pose"] == 0 and "creature.pose" not in sm.latest
            assert len(sm.arrivals(TOPIC)) == 21
            assert sm.alive(TOPIC) and not sm.alive("creature.pose")
            # 30 Hz nominal: five periods, but never under a second, before it counts as gone.
            assert not sm.alive(TOPIC, now_ns=sm.arrivals(TOPIC)[-1] + 1_100_000_000)
            assert sm.freq("creature.pose") == 0.0 and sm.freq(TOPIC) >= 0.0
        finally:
            pub.close()


def test_collect_until_and_freq_of_a_paced_publisher() -> None:
    with short_run_dir() as d, SubMaster("_sm", d, [TOPIC]) as sm:
        pub = Bus("capture", d, [])
        try:
            _subscribed(pub, sm)
            for k in range(10):  # one frame every 10 ms or more, each received before the next
                pub.publish(TOPIC, skeleton(k))
                _until(lambda k=k: sm.count[TOPIC] > k, lambda: sm.update(0.05), f"message {k}")
                time.sleep(0.01)  # pacing the publisher, not waiting for the client
            assert 1.0 < sm.freq(TOPIC) <= 101.0  # at most 100 Hz by construction
            t0 = time.monotonic_ns()
            assert sm.collect(t0 + 50_000_000) == []  # nothing more was published
            assert time.monotonic_ns() - t0 >= 50_000_000
        finally:
            pub.close()


def test_follows_publishers_as_they_come_and_go() -> None:
    """A capture that stops and another that starts (a new endpoint) is found again by the
    client's periodic peer refresh, with nothing done by the caller."""
    with short_run_dir() as d, SubMaster("_sm", d, [TOPIC], refresh_s=0.05) as sm:
        first = Bus("capture", d, [])
        _subscribed(first, sm)
        first.publish(TOPIC, skeleton(1))
        _until(lambda: sm.count[TOPIC] >= 1, lambda: sm.update(0.05), "the first publisher's frame")
        first.close()
        second = Bus("capture-2", d, [])
        try:
            _subscribed(second, sm)
            second.publish(TOPIC, skeleton(2))
            _until(lambda: sm.count[TOPIC] >= 2, lambda: sm.update(0.05), "the second publisher's frame")
            assert sm[TOPIC].seq == 2
            # Messages left waiting are discarded by drain.
            second.publish(TOPIC, skeleton(3))
            _until(lambda: sm.bus.sub.poll(50) != 0, lambda: None, "a waiting message")
            assert sm.drain() == 1 and sm.update(0.0) == []
        finally:
            second.close()


def test_rest_capture_takes_its_frames_through_the_client(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``puppet rest capture`` (live) on a stack whose capture publishes a still performer."""
    frames = rest_take(preset("designer"), 1.0, np.random.default_rng(0)).to_frames()
    with short_run_dir() as base:
        monkeypatch.setenv("PUPPET_RUN_BASE", str(base))
        pub = Bus("capture", create_run_dir("restlive"), [])
        stop = threading.Event()

        def play() -> None:
            k = 0
            while not stop.is_set():
                fr, now = frames[k % len(frames)], time.monotonic_ns()
                pub.publish(TOPIC, f.Skeleton(seq=k, t_ns=now, src_t_ns=now, pos=fr.pos, conf=fr.conf,
                                              flags=fr.flags))
                k += 1
                stop.wait(0.01)

        player = threading.Thread(target=play, daemon=True)
        player.start()
        out = tmp_path / "me.json"
        try:
            rc = main(["rest", "capture", "--performer", "me", "-o", str(out), "--run", "restlive",
                       "--seconds", "0.3", "--timeout", "10"])
        finally:
            stop.set()
            player.join(5)
            pub.close()
        assert rc == 0 and out.is_file()
