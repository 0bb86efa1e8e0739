"""A recording's skeletons as a source, through the replay service's own playback.

:class:`ReplaySource` plays the recording with :class:`protocol.playback.Playback` (timing at
recorded log times, speed, loop, restamping so ``src_t_ns`` becomes live time and seq continues
across loops), as the replay service does, and takes the :class:`~protocol.frames.Skeleton`
frames it would publish. They then go
through the capture service like any live source (:func:`raw_from_frame`): a joint with
``conf == 0`` (or ``age_s`` above 0) was an estimate of the recording's conditioner, or missing
in a take that never went through one, and is handed on as missing (NaN), and a frame flagged
``SKEL_LOST`` as a lost user, so a recording replays through the same selection,
namespacing and conditioning as a sensor, and capture's frames are the only conditioned ones
downstream sees (issue 15). The performer id is the frame's ``performer``.
"""

from __future__ import annotations

import msgspec
import numpy as np

from hw.sources.base import RawSkeleton
from protocol import frames as f
from protocol.playback import Playback
from protocol.recording import RecordingReader
from protocol.topics import split_namespace
from puppetry.human import NUM_JOINTS


class ReplayOptions(msgspec.Struct, forbid_unknown_fields=True):
    """Settings of :class:`ReplaySource` (``[services.<name>.config.replay]``)."""

    path: str = ""
    topics: list[str] = []  # skeleton topics to take; empty = every */capture.skeleton
    speed: float = 1.0
    loop: bool = False


def raw_from_frame(frame: f.Skeleton, now_ns: int, name: str) -> RawSkeleton:
    """A recorded skeleton frame as a source record: its estimated joints missing (NaN), its
    observed ones as recorded; a ``SKEL_LOST`` frame as a lost user."""
    if frame.flags & f.SKEL_LOST:
        return RawSkeleton.lost(frame.performer, frame.src_t_ns or now_ns, name)
    pos = np.asarray(frame.pos, dtype=np.float64).reshape(NUM_JOINTS, 3)
    conf = np.asarray(frame.conf, dtype=np.float64)
    observed = conf > 0
    if frame.age_s:
        observed &= np.asarray(frame.age_s, dtype=np.float64) <= 0.0
    pos = np.where(observed[:, None], pos, np.nan)
    return RawSkeleton(frame.performer, frame.src_t_ns or now_ns, pos, conf, True, name)


def skeleton_topics(path: str) -> list[str]:
    """The recording's ``capture.skeleton`` topics (any namespace)."""
    with RecordingReader(path) as reader:
        return [t.topic for t in reader.info().topics if split_namespace(t.topic)[1] == "capture.skeleton"]


def check_options(options: ReplayOptions) -> list[str]:
    """The skeleton topics to play; ValueError (naming the file) unless ``options`` can play:
    what a launch file is checked against before anything starts (``CaptureNode.declare``)."""
    if not options.path:
        raise ValueError("replay source needs a recording (replay.path or --file)")
    if not options.speed > 0:
        raise ValueError(f"replay speed must be positive, got {options.speed}")
    topics = options.topics or skeleton_topics(options.path)
    if not topics:
        raise ValueError(f"{options.path} holds no capture.skeleton topic")
    return topics


class ReplaySource:
    """Skeleton frames of a recording at their recorded pace."""

    def __init__(self, options: ReplayOptions) -> None:
        self.options = options
        self.name = f"replay:{options.path}"
        self.nominal_hz = 30.0
        self._reader: RecordingReader | None = None
        self._playback: Playback | None = None
        self._started = False

    def open(self) -> None:
        """Open the recording (errors name the file)."""
        topics = check_options(self.options)
        self._reader = RecordingReader(self.options.path)
        self._playback = Playback(self._reader, topics, speed=self.options.speed,
                                  loop=self.options.loop, restamp=True)
        rates = [t.rate_hz for t in self._reader.info().topics if t.topic in topics and t.rate_hz > 0]
        if rates:
            self.nominal_hz = float(max(rates)) * self.options.speed

    @property
    def playback(self) -> Playback:
        assert self._playback is not None, "open() first"
        return self._playback

    @property
    def loops(self) -> int:
        """Completed passes over the recording (``loop``)."""
        return self.playback.loops

    def due_ns(self) -> int | None:
        if not self._started:
            return None
        return self.playback.due_ns()

    @property
    def finished(self) -> bool:
        return self._started and self.playback.finished

    def poll(self, now_ns: int) -> list[RawSkeleton]:
        """Skeleton frames due by ``now_ns``; the first poll starts the clock."""
        pb = self.playback
        if not self._started:
            pb.start(now_ns)
            self._started = True
        due = pb.due_ns()
        if due is None or due > now_ns:
            return []
        out: list[RawSkeleton] = []
        for _topic, frame in pb.step(now_ns):
            if isinstance(frame, f.Skeleton):
                out.append(raw_from_frame(frame, now_ns, self.name))
        return out

    def close(self) -> None:
        """Close the recording."""
        if self._reader is not None:
            self._reader.close()
