"""The classify service: skeleton frames in, coupled poses and classifier state out.

See :mod:`puppetry.coupling` for the algorithm. A lost performer resets the classifier and
queues (no coupling carries over a tracking loss).
"""

from __future__ import annotations

from typing import Any

import msgspec

from protocol import frames as f
from protocol.topics import with_namespace
from puppetry.conditioning import JointConditioner
from puppetry.coupling import Coupler, QueueSettings
from puppetry.performer import load_rest_pose
from puppetry.profile import load_profile
from services.runtime.node import Declaration, Node, Output


class ClassifyConfig(msgspec.Struct, forbid_unknown_fields=True):
    """``[services.<name>.config]`` of a classify service."""

    profile: str
    namespace: str = ""
    performer: str = ""  # a performer file from `puppet rest capture`
    performer_id: int = -1
    queue_rule: str = "paper"  # or "fast"
    queue_length_s: float = 2.0
    queue_threshold_s: float = 1.0
    queue_ramp_s: float = 0.5


class ClassifyCore:
    """Pure per-frame logic of the classify service."""

    def __init__(self, config: ClassifyConfig) -> None:
        self.profile = load_profile(config.profile)
        rest = load_rest_pose(config.performer) if config.performer else None
        q = QueueSettings(config.queue_rule, config.queue_length_s, config.queue_threshold_s, config.queue_ramp_s)
        self.coupler = Coupler(self.profile, q, rest)
        self.conditioner = JointConditioner()
        self.performer_id = config.performer_id
        self.dof_set = self.profile.dof_set
        self.classes = self.profile.cycle_names()

    def step(self, frame: f.Skeleton) -> tuple[f.CoupledPose, f.ClassifierState] | None:
        if self.performer_id >= 0 and frame.performer != self.performer_id:
            return None
        # The frame's lists go straight in: the conditioner makes its own (returned) array.
        pos, flags = self.conditioner.step_positions(frame.src_t_ns / 1e9, frame.pos, frame.conf)
        if (flags | frame.flags) & f.SKEL_LOST:
            self.coupler.reset()
        r = self.coupler.step(pos)
        st = r.state
        coupled = f.CoupledPose(
            seq=frame.seq,
            src_t_ns=frame.src_t_ns,
            dof_set=self.dof_set,
            values=[] if r.y_coupled is None else r.y_coupled.tolist(),
            active=st.active,
            weight=float(st.weight),
            mask=[] if r.mask is None else r.mask.tolist(),
            frame_index=r.frame_index,
        )
        state = f.ClassifierState(
            seq=frame.seq,
            src_t_ns=frame.src_t_ns,
            classes=self.classes,
            fill=st.fill.tolist(),
            decision=r.decision,
            active=st.active,
            weight=float(st.weight),
            frame_index=r.frame_index,
        )
        return coupled, state


class ClassifyNode(Node):
    """Wires :class:`ClassifyCore` to the bus."""

    Config = ClassifyConfig

    def __init__(self, name: str, config: ClassifyConfig, launch_text: str = "") -> None:
        super().__init__(name, config, launch_text)
        self.core = ClassifyCore(config)
        self.t_coupled = with_namespace(config.namespace, "classify.coupled")
        self.t_state = with_namespace(config.namespace, "classify.state")

    @classmethod
    def declare(cls, config: Any) -> Declaration:
        ns = config.namespace
        return Declaration(
            # Every frame, not the latest only: a frame costs well under a millisecond, so a
            # backlog after a stall drains at once, while dropping one would break the blend's
            # join by seq (mapping and classify could drop different frames) and the
            # classifier's derivatives, which assume consecutive frames.
            inputs={with_namespace(ns, "capture.skeleton"): "all"},
            outputs=[with_namespace(ns, "classify.coupled"), with_namespace(ns, "classify.state")],
        )

    def on_frame(self, topic: str, frame: f.Frame, now_ns: int) -> list[Output]:
        if not isinstance(frame, f.Skeleton):
            return []
        out = self.core.step(frame)
        if out is None:
            return []
        return [(self.t_coupled, out[0]), (self.t_state, out[1])]

    def status(self) -> str:
        return "classifying"
