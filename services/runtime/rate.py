"""A rate keeper on the monotonic clock that reports how far the loop lags its schedule."""

from __future__ import annotations


class RateKeeper:
    """Schedules ticks at ``rate_hz`` on a nanosecond monotonic timeline.

    The caller passes ``now_ns`` (the runtime reads the clock; this class never does, so tests
    drive it with made-up times). A tick that is more than one period late resynchronises to
    ``now`` instead of firing a burst of catch-up ticks; the lag is recorded either way.
    """

    def __init__(self, rate_hz: float, start_ns: int) -> None:
        if rate_hz <= 0:
            raise ValueError("rate_hz must be positive")
        self.period_ns = round(1e9 / rate_hz)
        self.next_ns = start_ns + self.period_ns
        self.max_lag_ns = 0  # worst lag since the last reset_lag()
        self.ticks = 0
        self.skipped = 0

    def remaining_ns(self, now_ns: int) -> int:
        """Nanoseconds until the next tick (<= 0 if due)."""
        return self.next_ns - now_ns

    def due(self, now_ns: int) -> bool:
        """True if a tick is due; if so, consumes it and schedules the next one."""
        if now_ns < self.next_ns:
            return False
        lag = now_ns - self.next_ns
        self.max_lag_ns = max(self.max_lag_ns, lag)
        self.ticks += 1
        if lag > self.period_ns:
            missed = lag // self.period_ns
            self.skipped += int(missed)
            self.next_ns = now_ns + self.period_ns
        else:
            self.next_ns += self.period_ns
        return True

    def reset_lag(self) -> float:
        """Worst lag in milliseconds since the previous call, then reset it."""
        lag = self.max_lag_ns / 1e6
        self.max_lag_ns = 0
        return lag
