"""Typed frames carried on the bus and in recordings.

Every frame is a msgspec ``Struct`` tagged by ``kind``, encoded as a msgpack map, so any msgpack
client can read it (field names are the map keys). Every frame carries:

- ``seq``: the publisher's per-topic sequence number, starting at 0;
- ``t_ns``: the publisher's monotonic clock when the frame was made;
- ``src_t_ns``: the capture time of the skeleton this frame derives from, carried through every
  stage unchanged, so end-to-end latency can be measured anywhere and replay keeps time.

Units are SI (metres, radians, seconds) unless a suffix says otherwise (``_ns``, ``_deg``).
Evolution is append-only: new fields get defaults, a field never changes type, names are never
reused. Validation beyond types (finite numbers, lengths) runs in ``__post_init__``, which msgspec
calls on decode too, so a bad frame never reaches a service's ``step()``.
"""

from __future__ import annotations

import math
from typing import Annotated, ClassVar

import msgspec
from msgspec import Meta

#: Number of joints in the OpenNI/NiTE skeleton carried by :class:`Skeleton`.
NUM_JOINTS = 15
#: Upper bound on any vector in a frame; guards against memory blow-up from hostile input.
MAX_VECTOR = 4096
#: Upper bound on strings (names, log messages).
MAX_TEXT = 4096

Text = Annotated[str, Meta(max_length=MAX_TEXT)]
Name = Annotated[str, Meta(max_length=128)]
FloatVec = Annotated[list[float], Meta(max_length=MAX_VECTOR)]
IntVec = Annotated[list[int], Meta(max_length=MAX_VECTOR)]
NameVec = Annotated[list[Name], Meta(max_length=256)]
NonNeg = Annotated[int, Meta(ge=0)]


class FrameError(ValueError):
    """A frame that is well-typed but violates a protocol rule (NaN, wrong length, ...)."""


def _check_finite(name: str, values: list[float]) -> None:
    # Fast path (every frame of the live path comes through here): a sum is finite only if
    # every value is (a NaN or an infinity makes it NaN or infinite). Only a non-finite sum,
    # which finite values can also give by overflowing, needs the value-by-value look.
    if math.isfinite(sum(values)):
        return
    for v in values:
        if not math.isfinite(v):
            raise FrameError(f"{name} holds a non-finite value ({v}); NaN/Inf are not allowed")


class Frame(msgspec.Struct, tag_field="kind", kw_only=True, omit_defaults=False):
    """Base of every frame: sequence number and the two timestamps."""

    seq: NonNeg = 0
    t_ns: NonNeg = 0
    src_t_ns: NonNeg = 0

    #: Whether ``__post_init__`` checks run (all frames validate).
    validated: ClassVar[bool] = True


# -- skeleton -----------------------------------------------------------------------------------

#: Skeleton.flags bits.
SKEL_TRACKED = 1  # the performer is tracked in this frame
SKEL_EXTRAPOLATED = 2  # at least one joint was extrapolated from its recent trajectory
SKEL_STALE = 4  # a joint has been missing longer than extrapolation allows (frame unreliable)
SKEL_LOST = 8  # the tracker lost the performer; downstream should hold
SKEL_SWAP_SUSPECT = 16  # a left/right swap was detected and corrected


class Skeleton(Frame, tag="skeleton"):
    """One performer's 15 OpenNI joints.

    ``pos`` is 45 floats: x, y, z per joint in the order of ``puppetry.human.JOINTS``, metres, in
    the stack's convention (y up, right-handed, performer facing the sensor; see
    ``puppetry.human``). ``conf`` is 15 values in 0..1 (0 = missing; its position then holds the
    conditioner's best estimate, never NaN).

    ``age_s`` (appended in issue 15) is 15 values, seconds since each joint was last observed as
    of this frame: 0 = observed, > 0 = the position is the capture conditioner's estimate
    (extrapolated, or held once older than its ``max_extrapolate_s``; for a joint never observed
    since the stream began, the time since it began). A frame with ``age_s`` is conditioned:
    consumers take its positions as given and do not condition again. Empty (the default, and
    every recording made before it existed): no estimate information, so a joint with ``conf``
    0 (below the conditioner's ``min_conf``) counts as missing and its position means nothing.
    """

    performer: Annotated[int, Meta(ge=0, le=255)] = 0
    source: Name = ""
    pos: FloatVec = msgspec.field(default_factory=list)
    conf: FloatVec = msgspec.field(default_factory=list)
    flags: NonNeg = 0
    age_s: FloatVec = msgspec.field(default_factory=list)

    @property
    def conditioned(self) -> bool:
        """Whether the positions are conditioned (estimates included): ``age_s`` is present."""
        return bool(self.age_s)

    def __post_init__(self) -> None:
        if len(self.pos) != 3 * NUM_JOINTS:
            raise FrameError(f"skeleton pos needs {3 * NUM_JOINTS} floats, got {len(self.pos)}")
        if len(self.conf) != NUM_JOINTS:
            raise FrameError(f"skeleton conf needs {NUM_JOINTS} floats, got {len(self.conf)}")
        _check_finite("skeleton pos", self.pos)
        _check_finite("skeleton conf", self.conf)
        for c in self.conf:
            if c < 0.0 or c > 1.0:
                raise FrameError(f"skeleton conf must lie in 0..1, got {c}")
        if self.age_s:
            if len(self.age_s) != NUM_JOINTS:
                raise FrameError(f"skeleton age_s needs {NUM_JOINTS} floats or none, got {len(self.age_s)}")
            _check_finite("skeleton age_s", self.age_s)
            if min(self.age_s) < 0.0:
                raise FrameError(f"skeleton age_s must not be negative, got {min(self.age_s)}")


# -- poses ----------------------------------------------------------------------------------------


class _Pose(Frame):
    """A vector of creature DOF values belonging to the DOF set ``dof_set``.

    ``dof_set`` identifies the DOF list (a profile's creature name plus a short hash of its DOF
    names), so a consumer can refuse a pose meant for another rig.
    """

    dof_set: Name = ""
    values: FloatVec = msgspec.field(default_factory=list)

    def __post_init__(self) -> None:
        _check_finite(f"{type(self).__name__} values", self.values)


class DirectPose(_Pose, tag="direct_pose"):
    """y_D = A x + b from the mapping service."""

    flags: NonNeg = 0  # skeleton flags carried through


class CoupledPose(_Pose, tag="coupled_pose"):
    """y_M from motion coupling, with the blend weight and mask to apply it (paper Eq. 7)."""

    active: Annotated[int, Meta(ge=-1)] = -1  # active cycle class index, -1 = none
    weight: Annotated[float, Meta(ge=0.0, le=1.0)] = 0.0  # w of Eq. 7
    mask: FloatVec = msgspec.field(default_factory=list)  # m of Eq. 7 per DOF (0..1)
    frame_index: Annotated[int, Meta(ge=-1)] = -1  # matched frame of the active cycle clip

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_finite("coupled mask", self.mask)


class CreaturePose(_Pose, tag="creature_pose"):
    """The final blended, smoothed, range-clamped pose driving the stage and the servos."""

    flags: NonNeg = 0  # POSE_* bits
    performer: Annotated[int, Meta(ge=0, le=255)] = 0


#: CreaturePose.flags bits.
POSE_HOLD = 1  # input is unreliable (lost performer, stale joints): outputs should hold
POSE_PARTIAL = 2  # the blend ran without one of its inputs (counted by the blend service)


class ClassifierState(Frame, tag="classifier_state"):
    """The motion classifier's state for one frame (paper section 5)."""

    classes: NameVec = msgspec.field(default_factory=list)  # cycle class names (None excluded)
    fill: FloatVec = msgspec.field(default_factory=list)  # per class: ones in its queue / length
    decision: Annotated[int, Meta(ge=-1)] = -1  # this frame's SVM class, -1 = None
    active: Annotated[int, Meta(ge=-1)] = -1
    weight: Annotated[float, Meta(ge=0.0, le=1.0)] = 0.0
    frame_index: Annotated[int, Meta(ge=-1)] = -1
    # Rest-pose tuning (appended in issue 16; puppetry.classify.calibration): whether the
    # classifier is waiting for the performer to stand still for a second, and what it is
    # calibrated as now: "auto" (that second), a stored performer's name, or "" (the designer's
    # rest pose: not calibrated, or a publisher older than these fields).
    calibrating: bool = False
    calibrated_as: Name = ""

    def __post_init__(self) -> None:
        _check_finite("classifier fill", self.fill)


# -- servos ---------------------------------------------------------------------------------------


class ServoCommand(Frame, tag="servo_command"):
    """Goal positions actually written to the bus (after limits and rate limits), in ticks."""

    ids: IntVec = msgspec.field(default_factory=list)
    goal: IntVec = msgspec.field(default_factory=list)
    torque: bool = True

    def __post_init__(self) -> None:
        if len(self.ids) != len(self.goal):
            raise FrameError("servo command ids and goal differ in length")


class ServoState(Frame, tag="servo_state"):
    """Telemetry read back from the servos."""

    ids: IntVec = msgspec.field(default_factory=list)
    position: IntVec = msgspec.field(default_factory=list)  # ticks
    load: IntVec = msgspec.field(default_factory=list)  # raw present load/current
    temperature_c: IntVec = msgspec.field(default_factory=list)
    voltage_dv: IntVec = msgspec.field(default_factory=list)  # 0.1 V
    hw_error: IntVec = msgspec.field(default_factory=list)  # Hardware Error Status bits
    state: Name = ""  # servo service state: running, hold, resting, estop, off, fault
    bus_errors: NonNeg = 0  # failed transactions since start

    def __post_init__(self) -> None:
        n = len(self.ids)
        for name in ("position", "load", "temperature_c", "voltage_dv", "hw_error"):
            if len(getattr(self, name)) not in (0, n):
                raise FrameError(f"servo state {name} length differs from ids")


class EStop(Frame, tag="estop"):
    """Emergency stop: ``engage`` true stops the servos (torque off or hold, per config)."""

    engage: bool = True
    origin: Name = ""
    reason: Text = ""


# -- system ---------------------------------------------------------------------------------------


class Heartbeat(Frame, tag="heartbeat"):
    """1 Hz health report of one service."""

    service: Name = ""
    pid: NonNeg = 0
    state: Name = "running"
    protocol_version: NonNeg = 0
    frames_in: NonNeg = 0
    frames_out: NonNeg = 0
    rejected: NonNeg = 0
    dropped: NonNeg = 0  # frames superseded before processing (latest-value semantics)
    loop_lag_ms: float = 0.0  # worst lag of the loop behind its schedule over the last second
    rate_hz: float = 0.0  # outputs per second over the last second (inputs for a sink)
    latency_ms: float = -1.0  # now - src_t_ns of the newest output, -1 when unknown
    #: Valid frames the service refused by their meaning (late, stale, implausible time...),
    #: as opposed to ``rejected`` (frames that did not decode or validate).
    refused: NonNeg = 0

    def __post_init__(self) -> None:
        _check_finite("heartbeat", [self.loop_lag_ms, self.rate_hz, self.latency_ms])


class Log(Frame, tag="log"):
    """A status or log line published for the supervisor and operators."""

    service: Name = ""
    level: Name = "info"  # debug, info, warning, error
    message: Text = ""


#: Every frame type, for the tagged-union decoder.
FRAME_TYPES: tuple[type[Frame], ...] = (
    Skeleton,
    DirectPose,
    CoupledPose,
    CreaturePose,
    ClassifierState,
    ServoCommand,
    ServoState,
    EStop,
    Heartbeat,
    Log,
)
