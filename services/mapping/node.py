"""The mapping service: skeleton frames in, direct poses out.

Per frame: the positions are taken as capture published them (capture conditions every frame
once: missing joints extrapolated for a bounded time, then held and flagged; see
:class:`puppetry.conditioning.PositionGuard` for frames of old recordings and non-finite joints),
only the profile's selected features are computed, y_D = A x + b is published with the
skeleton's ``seq``, ``src_t_ns`` and ``flags``. A lost performer resets the feature history, so a
re-acquired one does not produce a velocity spike.
"""

from __future__ import annotations

from typing import Any

import msgspec

from protocol import frames as f
from protocol.topics import with_namespace
from puppetry.classify.calibration import AutoCalibration, rest_pose_of
from puppetry.conditioning import PositionGuard
from puppetry.direct_mapper import DirectMapper
from puppetry.performer import load_rest_pose
from puppetry.profile import load_profile
from services.runtime.node import Declaration, Node, Output


class MappingConfig(msgspec.Struct, forbid_unknown_fields=True):
    """``[services.<name>.config]`` of a mapping service."""

    profile: str
    namespace: str = ""
    performer: str = ""  # a performer file from `puppet rest capture` (rest-pose tuning)
    performer_id: int = -1  # only this performer's frames (-1: any)
    #: Without ``performer``: re-solve the offsets from a new performer's first still second
    #: (the classify service's rule, so both calibrate on the same frames).
    auto_calibrate: bool = True


class MappingCore:
    """Pure per-frame logic of the mapping service."""

    def __init__(self, config: MappingConfig) -> None:
        self.profile = load_profile(config.profile)
        rest = load_rest_pose(config.performer) if config.performer else None
        self.mapper = DirectMapper(self.profile, rest)
        self.auto = AutoCalibration(self.profile.fps) if config.auto_calibrate and not config.performer else None
        self.guard = PositionGuard()
        self.performer_id = config.performer_id
        self.dof_set = self.profile.dof_set

        #: Why the last frame was refused or partly held (PositionGuard), "" if it was not.
        self.refusal = ""

    def step(self, frame: f.Skeleton) -> f.DirectPose | None:
        self.refusal = ""
        if self.performer_id >= 0 and frame.performer != self.performer_id:
            return None
        pos, self.refusal = self.guard.step(frame.pos, frame.conf, frame.age_s)
        if pos is None:
            return None
        flags = frame.flags
        if flags & f.SKEL_LOST:
            self.mapper.reset()
            self.guard.reset()
        if self.auto is not None:
            window = self.auto.step(pos, frame.conf, lost=bool(frame.flags & f.SKEL_LOST), performer=frame.performer)
            if window is not None:
                self.mapper.tune_rest(rest_pose_of(window))
        y = self.mapper.step(pos)
        return f.DirectPose(seq=frame.seq, src_t_ns=frame.src_t_ns, dof_set=self.dof_set, values=y.tolist(), flags=flags)


class MappingNode(Node):
    """Wires :class:`MappingCore` to the bus."""

    Config = MappingConfig

    def __init__(self, name: str, config: MappingConfig, launch_text: str = "") -> None:
        super().__init__(name, config, launch_text)
        self.core = MappingCore(config)
        self.t_out = with_namespace(config.namespace, "mapping.direct")

    @classmethod
    def declare(cls, config: Any) -> Declaration:
        ns = config.namespace
        return Declaration(
            # Every frame, not the latest only: a frame costs well under a millisecond, so a
            # backlog after a stall drains at once, while dropping one would break the blend's
            # join by seq (mapping and classify could drop different frames) and the
            # classifier's derivatives, which assume consecutive frames.
            inputs={with_namespace(ns, "capture.skeleton"): "all"},
            outputs=[with_namespace(ns, "mapping.direct")],
        )

    def on_frame(self, topic: str, frame: f.Frame, now_ns: int) -> list[Output]:
        if not isinstance(frame, f.Skeleton):
            return []
        out = self.core.step(frame)
        if self.core.refusal:
            self.refuse(self.core.refusal, topic, f"seq {frame.seq}")
        return [(self.t_out, out)] if out is not None else []

    def status(self) -> str:
        return "mapping"
