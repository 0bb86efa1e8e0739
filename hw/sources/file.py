"""Motion files as a live source: BVH and skeleton CSV through the importers.

The file is imported once (:func:`puppetry.importers.load_performance`: stack convention,
metres, NaN where a joint is missing) and played in real time: frame ``i`` is due
``(times_s[i] - times_s[0]) / speed`` after the first poll. Playing once finishes after the last
frame; looping starts over one frame period after it, so the loop seam keeps the file's rate.
A record's ``t_ns`` is its due time (not the poll time), so a late poll keeps the file's timing
in ``src_t_ns``. Pure: the clock is passed in.
"""

from __future__ import annotations

import msgspec
import numpy as np

from hw.sources.base import RawSkeleton
from puppetry.importers import Placement, load_performance
from puppetry.performance import Performance


class FileOptions(msgspec.Struct, forbid_unknown_fields=True):
    """Settings of :class:`FileSource` (``[services.<name>.config.file]``)."""

    path: str = ""
    format: str | None = None  # bvh, csv, kinect-csv; None detects
    joint_map: str | None = None  # BVH: cmu, rigify, mixamo or a TOML map file
    loop: bool = False
    speed: float = 1.0
    # Resample on import to the sensor rate the stack is tuned for (the paper's Kinect, 30 Hz;
    # a 120 Hz BVH would otherwise fill the classifier's frame queues 4x as fast); 0 keeps
    # the file's own rate.
    rate_hz: float = 30.0
    distance: float = 2.5  # BVH: metres from the sensor to the performer
    performer: int = 0  # the performer id the file's frames carry


class FileSource:
    """A :class:`~puppetry.performance.Performance` played back at its own times."""

    def __init__(self, options: FileOptions, performance: Performance | None = None) -> None:
        if options.speed <= 0:
            raise ValueError(f"file speed must be positive, got {options.speed}")
        self.options = options
        self.perf = performance
        self.name = f"file:{options.path}"
        self.nominal_hz = 30.0
        self._t0: int | None = None
        self._i = 0
        self._loops = 0
        self._done = False
        self._times_ns = np.zeros(0, dtype=np.int64)
        self._period_ns = 0

    def open(self) -> None:
        """Import the file (errors name the file and line)."""
        if self.perf is None:
            if not self.options.path:
                raise ValueError("file source needs a path (file.path or --file)")
            self.perf = load_performance(
                self.options.path,
                format=self.options.format,
                joint_map=self.options.joint_map,
                rate=self.options.rate_hz or None,
                placement=Placement(
                    distance=self.options.distance, performer=self.options.performer
                ),
            )
        perf = self.perf
        if len(perf) == 0:
            raise ValueError(f"{self.options.path}: no frames")
        self.nominal_hz = perf.fps * self.options.speed
        rel = (perf.times_s - perf.times_s[0]) / self.options.speed
        self._times_ns = np.round(rel * 1e9).astype(np.int64)
        self._period_ns = int(self._times_ns[-1] + round(1e9 / self.nominal_hz))
        self.name = f"file:{perf.source}"

    def _due(self, i: int, loops: int) -> int:
        assert self._t0 is not None
        return self._t0 + loops * self._period_ns + int(self._times_ns[i])

    def due_ns(self) -> int | None:
        if self._done or self._t0 is None:
            return None
        return self._due(self._i, self._loops)

    @property
    def finished(self) -> bool:
        return self._done

    @property
    def loops(self) -> int:
        """Completed passes through the file."""
        return self._loops

    def poll(self, now_ns: int) -> list[RawSkeleton]:
        """The frames due by ``now_ns``; the first poll starts the clock."""
        assert self.perf is not None, "open() first"
        if self._t0 is None:
            self._t0 = now_ns
        out: list[RawSkeleton] = []
        perf = self.perf
        while not self._done:
            due = self._due(self._i, self._loops)
            if due > now_ns:
                break
            out.append(
                RawSkeleton(perf.performer, due, perf.positions[self._i], perf.conf[self._i], True, self.name)
            )
            self._i += 1
            if self._i >= len(perf):
                if self.options.loop:
                    self._i = 0
                    self._loops += 1
                else:
                    self._done = True
        return out

    def close(self) -> None:
        """Nothing to release."""
