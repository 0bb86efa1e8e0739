"""The skeleton source interface shared by every capture adapter.

A source turns whatever a tracker delivers (NiTE user frames, OSC messages, a motion file, a
recording) into :class:`RawSkeleton` records: one performer's 15 joints at one instant, in
metres and in the stack's convention (:mod:`puppetry.human`), with NaN for joints the tracker
did not report. Sources never condition, fill or select: that is the capture service's job, so
every source gets the same treatment downstream.

Sources are polled with the clock passed in (``poll(now_ns)``); none reads a clock itself, so
tests drive them with made-up times.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from puppetry.human import NUM_JOINTS

FloatArray = NDArray[np.float64]

#: Exit code of the capture service (and ``puppet capture``) when its source cannot be opened
#: because a library, a middleware or the device is missing. Distinct from 1 (a crash), 2 (bad
#: command line) and 3 (bad configuration), so launch scripts can tell "plug the sensor in" apart.
EXIT_SOURCE_UNAVAILABLE = 4


class SourceUnavailable(RuntimeError):
    """The source cannot run here: something it needs is missing.

    ``missing`` names the missing pieces (``"openni2"``, ``"nite2"``, ``"device"``, ...), and the
    message says what is missing, where it was looked for and how to point at it.
    """

    def __init__(self, message: str, missing: list[str]) -> None:
        super().__init__(message)
        self.missing = list(missing)


@dataclass
class RawSkeleton:
    """One performer's joints at one instant, as a source reports them.

    Attributes:
        performer: the source's own id for the person (NiTE user id, OSCeleton user number,
            the performer index of a file or recording).
        t_ns: capture time on the monotonic clock the source was polled with.
        positions: (15, 3) metres in the stack convention, joints in ``puppetry.human.JOINTS``
            order; NaN where the tracker gave no position.
        conf: (15,) confidence 0..1 (0 = missing).
        tracked: False when the tracker reports the person lost (positions are then all NaN).
        source: a short description (``"openni2:user3"``, ``"osc:127.0.0.1:7110"``, ...).
    """

    performer: int
    t_ns: int
    positions: FloatArray
    conf: FloatArray
    tracked: bool = True
    source: str = ""
    extra: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.positions = np.asarray(self.positions, dtype=np.float64).reshape(NUM_JOINTS, 3)
        self.conf = np.clip(
            np.nan_to_num(np.asarray(self.conf, dtype=np.float64).reshape(NUM_JOINTS), nan=0.0), 0.0, 1.0
        )

    @classmethod
    def lost(cls, performer: int, t_ns: int, source: str = "") -> RawSkeleton:
        """A record saying the tracker lost ``performer`` at ``t_ns``."""
        return cls(
            performer, t_ns, np.full((NUM_JOINTS, 3), np.nan), np.zeros(NUM_JOINTS), tracked=False, source=source
        )

    @property
    def valid(self) -> NDArray[np.bool_]:
        """(15,) joints with a finite position and a positive confidence."""
        return (self.conf > 0.0) & np.all(np.isfinite(self.positions), axis=1)


@runtime_checkable
class SkeletonSource(Protocol):
    """What the capture service needs from a source."""

    #: Nominal frame rate in Hz (the capture service ticks at a multiple of it).
    nominal_hz: float
    #: A short description for logs and ``Skeleton.source``.
    name: str

    def open(self) -> None:
        """Acquire the device/socket/file; raises :class:`SourceUnavailable` when it cannot."""

    def poll(self, now_ns: int) -> list[RawSkeleton]:
        """Every record that became available up to ``now_ns`` (oldest first); never blocks."""

    def due_ns(self) -> int | None:
        """When the next record is due (scheduled sources), or None (live sources)."""

    @property
    def finished(self) -> bool:
        """True when the source has nothing more to give (a file played once)."""

    def close(self) -> None:
        """Release everything; safe to call twice."""


class DeviceClock:
    """Maps a device's timestamps onto the host's monotonic clock.

    The offset is the smallest ``host - device`` seen so far: the frame with the least transport
    delay defines the mapping, so mapped times never lie in the future of their arrival and
    jitter in delivery does not shift them. A device clock that jumps backwards (a device reset,
    a looping file) or drifts ahead by more than ``reanchor_ns`` re-anchors.
    """

    def __init__(self, reanchor_ns: int = 1_000_000_000) -> None:
        self.reanchor_ns = reanchor_ns
        self._offset: int | None = None
        self._last_dev: int | None = None

    def to_host(self, device_ns: int, host_ns: int) -> int:
        """The host time of a device timestamp received at ``host_ns``."""
        off = host_ns - device_ns
        if (
            self._offset is None
            or (self._last_dev is not None and device_ns < self._last_dev)
            or off < self._offset - self.reanchor_ns
            or off > self._offset + self.reanchor_ns
        ):
            self._offset = off
        else:
            self._offset = min(self._offset, off)
        self._last_dev = device_ns
        return min(host_ns, device_ns + self._offset)
