"""A recorded human performance: 15-joint trajectories in the stack's convention.

:class:`Performance` is what every importer (BVH, skeleton CSV, Kinect CSV) produces and what
recordings are made from. Positions are metres in the convention of :mod:`puppetry.human`
(y up, sensor at the origin looking along +z, performer facing the sensor, performer's right at
+x). A joint that was not observed in a frame has ``conf == 0``; its position may be NaN here,
but :meth:`Performance.to_frames` never lets a NaN into a :class:`protocol.frames.Skeleton`.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from protocol.frames import SKEL_LOST, SKEL_TRACKED, Skeleton
from puppetry.human import JOINTS, NUM_JOINTS, PARENT_INDEX

#: Bones of the 15-joint tree, named by their child joint (parent index, child index).
BONES: tuple[tuple[int, int], ...] = tuple((p, c) for c, p in enumerate(PARENT_INDEX) if p >= 0)

#: Two sample times closer than this are treated as the same instant when resampling.
_TIME_EPS = 1e-9


def _valid_mask(positions: np.ndarray, conf: np.ndarray) -> np.ndarray:
    """(T, 15) bool: joint observed (conf > 0) and its position finite."""
    return (conf > 0.0) & np.all(np.isfinite(positions), axis=-1)


@dataclass
class Performance:
    """Joint trajectories of one performer.

    Attributes:
        times_s: (T,) sample times in seconds, strictly increasing.
        positions: (T, 15, 3) float64 metres in the stack convention, joints in
            ``puppetry.human.JOINTS`` order; NaN allowed where ``conf == 0``.
        conf: (T, 15) confidence in 0..1 (0 = missing).
        source: free-form description of where the data came from (file name, format).
        fps: nominal sample rate in Hz.
        performer: performer index carried into ``Skeleton.performer``.
    """

    times_s: np.ndarray
    positions: np.ndarray
    conf: np.ndarray
    source: str
    fps: float
    performer: int = 0
    #: Free-form import details (units, map used, ...) carried into recording metadata.
    info: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.times_s = np.asarray(self.times_s, dtype=np.float64).reshape(-1)
        self.positions = np.asarray(self.positions, dtype=np.float64)
        self.conf = np.asarray(self.conf, dtype=np.float64)
        n = self.times_s.shape[0]
        if self.positions.shape != (n, NUM_JOINTS, 3):
            raise ValueError(
                f"positions must have shape ({n}, {NUM_JOINTS}, 3), got {self.positions.shape}"
            )
        if self.conf.shape != (n, NUM_JOINTS):
            raise ValueError(f"conf must have shape ({n}, {NUM_JOINTS}), got {self.conf.shape}")
        if not np.all(np.isfinite(self.times_s)):
            raise ValueError("times_s must be finite")
        if n > 1 and not np.all(np.diff(self.times_s) > 0):
            raise ValueError("times_s must be strictly increasing")
        if np.any(~np.isfinite(self.conf)) or np.any((self.conf < 0) | (self.conf > 1)):
            raise ValueError("conf must lie in 0..1")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"fps must be positive, got {self.fps}")
        if not 0 <= int(self.performer) <= 255:
            raise ValueError(f"performer must lie in 0..255, got {self.performer}")
        self.performer = int(self.performer)
        self.fps = float(self.fps)

    # -- basic properties ------------------------------------------------------------------------

    def __len__(self) -> int:
        return int(self.times_s.shape[0])

    @property
    def duration_s(self) -> float:
        """Time from the first to the last sample (0 for fewer than two samples)."""
        return float(self.times_s[-1] - self.times_s[0]) if len(self) > 1 else 0.0

    @property
    def valid(self) -> np.ndarray:
        """(T, 15) bool: joint observed (conf > 0 and finite position)."""
        return _valid_mask(self.positions, self.conf)

    def joint(self, name: str) -> np.ndarray:
        """(T, 3) trajectory of one joint by its ``puppetry.human`` name."""
        return self.positions[:, JOINTS.index(name), :]

    # -- analysis ------------------------------------------------------------------------------

    def bone_lengths(
        self, reduce: str | None = "median"
    ) -> dict[str, float] | dict[str, np.ndarray]:
        """Length of each of the 14 bones, keyed by the bone's child joint.

        ``"left_elbow"`` is the upper arm (left_shoulder -> left_elbow), ``"left_knee"`` the thigh,
        and so on. With ``reduce="median"`` (default) each value is the median over the frames
        where both ends are observed (NaN if there are none); with ``reduce=None`` each value is
        the (T,) per-frame length with NaN where an end is missing.
        """
        valid = self.valid
        out_series: dict[str, np.ndarray] = {}
        for p, c in BONES:
            length = np.linalg.norm(self.positions[:, c] - self.positions[:, p], axis=-1)
            out_series[JOINTS[c]] = np.where(valid[:, c] & valid[:, p], length, np.nan)
        if reduce is None:
            return out_series
        if reduce != "median":
            raise ValueError(f"reduce must be 'median' or None, got {reduce!r}")
        out: dict[str, float] = {}
        for name, series in out_series.items():
            finite = series[np.isfinite(series)]
            out[name] = float(np.median(finite)) if finite.size else float("nan")
        return out

    # -- resampling ----------------------------------------------------------------------------

    def resample(self, rate_hz: float) -> Performance:
        """The performance sampled at ``rate_hz`` from its first to its last sample time.

        Positions are interpolated linearly between the two neighbouring samples. ``conf`` is
        the minimum of the two neighbours' (a joint missing on either side of the new instant is
        missing, since its interpolated value would be half invented), except where the new
        instant coincides with an original sample, which keeps that sample's conf. Where one
        neighbour's position is NaN the other's is held (conf is then 0 anyway); where both are
        NaN the result is NaN. No anti-alias filtering is applied when down-sampling.
        """
        if not (np.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate must be positive, got {rate_hz}")
        n = len(self)
        if n == 0:
            return self._with(
                np.zeros(0), np.zeros((0, NUM_JOINTS, 3)), np.zeros((0, NUM_JOINTS)), rate_hz
            )
        t0 = self.times_s[0]
        count = int(np.floor(self.duration_s * rate_hz + 1e-6)) + 1
        new_t = t0 + np.arange(count, dtype=np.float64) / rate_hz
        if n == 1:
            return self._with(new_t[:1], self.positions.copy(), self.conf.copy(), rate_hz)
        # Right neighbour index i1 in 1..n-1 and left i0 = i1 - 1, weight w of the right one.
        i1 = np.clip(np.searchsorted(self.times_s, new_t, side="right"), 1, n - 1)
        i0 = i1 - 1
        t_left, t_right = self.times_s[i0], self.times_s[i1]
        w = np.clip((new_t - t_left) / (t_right - t_left), 0.0, 1.0)
        p0, p1 = self.positions[i0], self.positions[i1]
        ww = w[:, None, None]
        pos = (1.0 - ww) * p0 + ww * p1
        # Hold the finite neighbour where the other is NaN (a NaN would poison the blend).
        bad0 = ~np.isfinite(p0)
        bad1 = ~np.isfinite(p1)
        pos = np.where(bad0 & ~bad1, p1, pos)
        pos = np.where(bad1 & ~bad0, p0, pos)
        c0, c1 = self.conf[i0], self.conf[i1]
        conf = np.minimum(c0, c1)
        at_left = (new_t - t_left) <= _TIME_EPS
        at_right = (t_right - new_t) <= _TIME_EPS
        # On an original instant the blend already equals that sample; only conf needs it.
        conf = np.where(at_left[:, None], c0, conf)
        conf = np.where((at_right & ~at_left)[:, None], c1, conf)
        # A joint whose interpolated position is NaN cannot be observed.
        conf = np.where(np.all(np.isfinite(pos), axis=-1), conf, 0.0)
        return self._with(new_t, pos, conf, rate_hz)

    def _with(
        self, times: np.ndarray, pos: np.ndarray, conf: np.ndarray, fps: float
    ) -> Performance:
        return Performance(
            times_s=times,
            positions=pos,
            conf=conf,
            source=self.source,
            fps=float(fps),
            performer=self.performer,
            info=dict(self.info),
        )

    # -- frames --------------------------------------------------------------------------------

    def filled_positions(self) -> np.ndarray:
        """(T, 15, 3) positions with every missing joint filled, never NaN.

        A missing joint holds its last observed position, or before its first observation the
        first one. A joint never observed takes its parent's filled position (so it sits on the
        skeleton rather than at the origin); a root never observed takes the per-frame mean of
        the observed joints, and a frame with nothing observed at all takes the previous frame's
        root (or the origin if the whole performance is empty).
        """
        n = len(self)
        valid = self.valid
        out = np.zeros((n, NUM_JOINTS, 3), dtype=np.float64)
        have = np.zeros(NUM_JOINTS, dtype=bool)
        idx = np.arange(n)
        for j in range(NUM_JOINTS):
            v = valid[:, j]
            if not v.any():
                continue
            have[j] = True
            # Index of the last valid sample at or before each frame (-1 before the first one).
            last = np.maximum.accumulate(np.where(v, idx, -1))
            first = int(np.argmax(v))
            last = np.where(last < 0, first, last)
            out[:, j] = self.positions[last, j]
        root = PARENT_INDEX.index(-1)
        if not have[root]:
            any_valid = valid.any(axis=1)
            sums = np.where(valid[..., None], np.nan_to_num(self.positions), 0.0).sum(axis=1)
            counts = np.maximum(valid.sum(axis=1), 1)[:, None]
            mean = sums / counts
            if any_valid.any():
                last = np.maximum.accumulate(np.where(any_valid, idx, -1))
                last = np.where(last < 0, int(np.argmax(any_valid)), last)
                out[:, root] = mean[last]
            have[root] = True
        # Parents come before children in no particular JOINTS order: iterate until settled.
        pending = [j for j in range(NUM_JOINTS) if not have[j]]
        while pending:
            rest = []
            for j in pending:
                p = PARENT_INDEX[j]
                if have[p]:
                    out[:, j] = out[:, p]
                    have[j] = True
                else:
                    rest.append(j)
            pending = rest
        return out

    def to_frames(self, t0_ns: int = 0, source: str | None = None) -> list[Skeleton]:
        """One :class:`~protocol.frames.Skeleton` per sample.

        ``seq`` counts from 0; ``t_ns = src_t_ns = t0_ns + round(times_s * 1e9)``. Missing joints
        get conf 0 and the positions of :meth:`filled_positions`, so no NaN reaches a frame.
        ``flags`` is ``SKEL_TRACKED``, or ``SKEL_LOST`` for a frame with no joint observed.
        ``source`` defaults to the performance's ``source`` (truncated to the frame's limit).
        """
        if self.times_s.size and self.times_s[0] < 0 and t0_ns + round(self.times_s[0] * 1e9) < 0:
            raise ValueError("times before t0_ns would give negative timestamps")
        name = (self.source if source is None else source)[:128]
        pos = self.filled_positions()
        valid = self.valid
        conf = np.where(valid, self.conf, 0.0)
        frames: list[Skeleton] = []
        for i in range(len(self)):
            t_ns = int(t0_ns) + round(float(self.times_s[i]) * 1e9)
            frames.append(
                Skeleton(
                    seq=i,
                    t_ns=t_ns,
                    src_t_ns=t_ns,
                    performer=self.performer,
                    source=name,
                    pos=pos[i].reshape(-1).tolist(),
                    conf=conf[i].tolist(),
                    flags=SKEL_TRACKED if valid[i].any() else SKEL_LOST,
                )
            )
        return frames

    @classmethod
    def from_frames(
        cls, frames: Iterable[Skeleton], t0_ns: int = 0, fps: float | None = None
    ) -> Performance:
        """Rebuild a performance from skeleton frames (the inverse of :meth:`to_frames`).

        Times are ``(src_t_ns - t0_ns) / 1e9``; ``fps`` defaults to the inverse of the median
        frame interval (30 Hz for a single frame). Positions of joints with conf 0 are kept as
        the frames carry them (the conditioner's estimates), not turned into NaN. All frames
        must belong to the same performer.
        """
        frames = list(frames)
        if not frames:
            raise ValueError("from_frames needs at least one frame")
        performers = {fr.performer for fr in frames}
        if len(performers) > 1:
            raise ValueError(f"frames from several performers {sorted(performers)}; filter first")
        times = np.array([(fr.src_t_ns - t0_ns) / 1e9 for fr in frames], dtype=np.float64)
        pos = np.array([fr.pos for fr in frames], dtype=np.float64).reshape(-1, NUM_JOINTS, 3)
        conf = np.array([fr.conf for fr in frames], dtype=np.float64)
        if fps is None:
            # Rounded: nanosecond timestamps leave a 1e-7 relative residue in the interval.
            fps = round(float(1.0 / np.median(np.diff(times))), 6) if len(frames) > 1 else 30.0
        return cls(
            times_s=times,
            positions=pos,
            conf=conf,
            source=frames[0].source,
            fps=fps,
            performer=frames[0].performer,
        )


def write_performance(path: Path, perf: Performance, metadata: dict[str, str],
                      topic: str = "capture.skeleton") -> int:
    """Write ``perf`` as a recording of Skeleton frames on ``topic``; returns the frame count.

    The recording's metadata is the performance's source, rate and import details, then
    ``metadata``.
    """
    from protocol.recording import write_frames

    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"source": perf.source, "fps": f"{perf.fps:g}", **perf.info, **metadata}
    return write_frames(path, [(topic, fr) for fr in perf.to_frames()], metadata=meta)
