"""Staged telemetry (issue 17 item 10): one telemetry read never waits more than one packet timeout.

Unstaged, a failed fast sync read fell back to a sync read and its retry in the same call:
three packet timeouts (about 100 ms at the FTDI default latency), a gap between goal writes the
servos' bus watchdog does not survive, caused under load by a reply that was merely late
(bench/bench_flood.py). Staged, each call makes at most one read on the wire.

The adapter's group reads are stubbed (no port): what is asserted is which reads run, in order,
and what each call reports as read, missing and pending.
"""

from __future__ import annotations

from typing import Any

from hw.dynamixel.bus import ADDR_PRESENT_POSITION
from hw.dynamixel.sdk_bus import FAST_GIVE_UP, FAST_RETRY_EVERY, DynamixelBus

IDS = [1, 2, 3]


def _bus(fast_ok: list[bool], answering: list[set[int]] | None = None,
         defer: bool = True) -> tuple[DynamixelBus, list[str]]:
    """A bus whose fast reads succeed or fail in the order of ``fast_ok`` (then fail), and whose
    sync reads are answered by the servos in ``answering`` (in order; then all of them)."""
    bus = DynamixelBus("/dev/null", telemetry_defers_fallback=defer)
    calls: list[str] = []
    fast_left, sync_left = list(fast_ok), list(answering or [])

    def fast(ids: list[int], start: int, length: int) -> Any:
        calls.append("fast")
        return {i: (0, bytes(length)) for i in ids} if fast_left and fast_left.pop(0) else None

    def sync(ids: list[int], start: int, length: int) -> Any:
        calls.append(f"sync{sorted(ids)}")
        who = sync_left.pop(0) if sync_left else set(ids)
        return {i: (0, bytes(length)) for i in ids if i in who}

    bus._fast_group_read = fast  # type: ignore[method-assign]
    bus._sync_group_read = sync  # type: ignore[method-assign]
    return bus, calls


def test_a_failed_fast_read_is_followed_by_the_sync_read_at_the_next_call_not_in_the_same() -> None:
    bus, calls = _bus([True, False, True])
    assert len(bus.read_telemetry(IDS).readings) == 3 and calls == ["fast"]
    tel = bus.read_telemetry(IDS)  # a late reply: nothing read, nobody missed, no fallback now
    assert not tel.readings and not tel.missing and tel.pending == IDS and calls[1:] == ["fast"]
    assert bus.stats.errors == 1  # a faulty bus shows in servo.state's bus_errors
    tel = bus.read_telemetry(IDS)  # the fallback, alone
    assert len(tel.readings) == 3 and calls[2:] == ["sync[1, 2, 3]"]
    assert len(bus.read_telemetry(IDS).readings) == 3 and calls[3:] == ["fast"]  # back to fast
    assert bus.deferred_fallbacks == 1 and bus.stats.fast_read_fallbacks == 1


def test_a_silent_servo_gets_its_retry_at_the_next_call_and_is_missed_only_then() -> None:
    bus, calls = _bus([False], answering=[{1, 2}, set(), {1, 2}, {3}])
    bus.read_telemetry(IDS)  # fast fails: pending
    tel = bus.read_telemetry(IDS)  # sync: 3 silent, its retry is due
    assert sorted(tel.readings) == [1, 2] and tel.pending == [3] and not tel.missing
    tel = bus.read_telemetry(IDS)  # the retry, of 3 alone: still silent, now a miss
    assert calls[2] == "sync[3]" and tel.missing == [3] and tel.pending == [1, 2]
    tel = bus.read_telemetry(IDS)  # a servo is gone: sync again, not a fast read bound to fail
    assert calls[3] == "sync[1, 2, 3]" and sorted(tel.readings) == [1, 2] and tel.pending == [3]
    tel = bus.read_telemetry(IDS)  # 3 answers its retry
    assert calls[4] == "sync[3]" and list(tel.readings) == [3]
    bus.read_telemetry(IDS)
    assert calls[5] == "fast"  # every servo answered: the fast read again
    assert len(calls) == 6  # one read on the wire per call, always


def test_servos_without_fast_sync_read_are_read_by_sync_read_trying_fast_now_and_then() -> None:
    bus, calls = _bus([])  # fast never works, every servo answers the sync read
    for _ in range(2 * FAST_GIVE_UP + 2 * FAST_RETRY_EVERY):
        bus.read_telemetry(IDS)
    assert len(calls) == 2 * FAST_GIVE_UP + 2 * FAST_RETRY_EVERY
    fast = [k for k, c in enumerate(calls) if c == "fast"]
    assert fast[:FAST_GIVE_UP] == list(range(0, 2 * FAST_GIVE_UP, 2))  # alternating at first
    gaps = [b - a for a, b in zip(fast[FAST_GIVE_UP - 1:], fast[FAST_GIVE_UP:], strict=False)]
    assert gaps and all(g == FAST_RETRY_EVERY for g in gaps), gaps  # then once in FAST_RETRY_EVERY reads


def test_position_reads_and_an_unstaged_bus_fall_back_in_the_same_call() -> None:
    bus, calls = _bus([False])
    assert bus._group_read(IDS, *ADDR_PRESENT_POSITION)[0].keys() == set(IDS)
    assert calls == ["fast", "sync[1, 2, 3]"] and bus.deferred_fallbacks == 0
    bus, calls = _bus([False], defer=False)
    tel = bus.read_telemetry(IDS)
    assert len(tel.readings) == 3 and not tel.pending and calls == ["fast", "sync[1, 2, 3]"]
