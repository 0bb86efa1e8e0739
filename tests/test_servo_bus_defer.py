"""A late telemetry reply must not cost the servo loop the sync-read fallback (issue 17 item 10).

The adapter's group reads are stubbed (no port): what is asserted is which reads run, in order.
"""

from __future__ import annotations

from typing import Any

from hw.dynamixel.bus import ADDR_PRESENT_POSITION
from hw.dynamixel.sdk_bus import DynamixelBus

IDS = [1, 2, 3]


def _bus(fast_results: list[bool], defer: bool = True) -> tuple[DynamixelBus, list[str]]:
    bus = DynamixelBus("/dev/null", telemetry_defers_fallback=defer)
    calls: list[str] = []
    results = list(fast_results)

    def fast(ids: list[int], start: int, length: int) -> Any:
        calls.append("fast")
        return {i: (0, bytes(length)) for i in ids} if results.pop(0) else None

    def sync(ids: list[int], start: int, length: int) -> Any:
        calls.append("sync")
        return {i: (0, bytes(length)) for i in ids}

    bus._fast_group_read = fast  # type: ignore[method-assign]
    bus._sync_group_read = sync  # type: ignore[method-assign]
    return bus, calls


def test_the_first_failed_fast_read_of_a_run_returns_nothing_then_the_fallback_runs_every_time() -> None:
    bus, calls = _bus([True, False, False, False, True, False])
    assert len(bus.read_telemetry(IDS).readings) == 3 and calls == ["fast"]
    tel = bus.read_telemetry(IDS)  # a late reply: one period without readings, no fallback
    assert not tel.readings and tel.missing == IDS and calls[1:] == ["fast"]
    assert len(bus.read_telemetry(IDS).readings) == 3 and calls[2:] == ["fast", "sync"]  # failing on: fallback
    assert len(bus.read_telemetry(IDS).readings) == 3 and calls[4:] == ["fast", "sync"]
    assert len(bus.read_telemetry(IDS).readings) == 3 and calls[6:] == ["fast"]  # recovered
    assert not bus.read_telemetry(IDS).readings and calls[7:] == ["fast"]  # a new run: deferred again
    assert bus.deferred_fallbacks == 2 and bus.stats.fast_read_fallbacks == 4


def test_position_reads_and_a_bus_without_deferral_fall_back_at_once() -> None:
    bus, calls = _bus([False])
    assert bus._group_read(IDS, *ADDR_PRESENT_POSITION)[0].keys() == set(IDS)
    assert calls == ["fast", "sync"] and bus.deferred_fallbacks == 0
    bus, calls = _bus([False], defer=False)
    assert len(bus.read_telemetry(IDS).readings) == 3 and calls == ["fast", "sync"]
