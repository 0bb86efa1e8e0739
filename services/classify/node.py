"""The classify service: skeleton frames in, coupled poses and classifier state out.

See :mod:`puppetry.coupling` for the algorithm. A lost performer resets the classifier and
queues (no coupling carries over a tracking loss).

Rest-pose tuning: with ``performer = "NAME"`` (a ``puppet rest capture`` file) the classifier is
calibrated to it at start; otherwise (``auto_calibrate``, the default) it calibrates itself on
the first second a new performer stands still (:mod:`puppetry.classify.calibration`; the mapping
service does the same on the same frames), and again after the performer is lost or changes.
``classify.state`` says which (``calibrating``, ``calibrated_as``).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import msgspec

from protocol import frames as f
from protocol.topics import with_namespace
from puppetry.classify.calibration import AutoCalibration
from puppetry.conditioning import PositionGuard
from puppetry.coupling import Coupler, QueueSettings
from puppetry.performer import load_rest_pose
from puppetry.profile import load_profile
from services.runtime.node import Declaration, Node, Output

log = logging.getLogger("services.classify")


class ClassifyConfig(msgspec.Struct, forbid_unknown_fields=True):
    """``[services.<name>.config]`` of a classify service."""

    profile: str
    namespace: str = ""
    performer: str = ""  # a performer file from `puppet rest capture` (wins over auto_calibrate)
    performer_id: int = -1
    #: Without ``performer``: calibrate on a new performer's first still second.
    auto_calibrate: bool = True
    queue_rule: str = "paper"  # or "fast"
    queue_length_s: float = 2.0
    queue_threshold_s: float = 1.0
    queue_ramp_s: float = 0.5
    #: The classifier's operating point, instead of the profile's (none_bias of its recipe):
    #: lower for fewer false triggers, higher for more cycle recall. None keeps the profile's.
    none_bias: float | None = None


class ClassifyCore:
    """Pure per-frame logic of the classify service."""

    def __init__(self, config: ClassifyConfig) -> None:
        self.profile = load_profile(config.profile)
        rest = load_rest_pose(config.performer) if config.performer else None
        q = QueueSettings(config.queue_rule, config.queue_length_s, config.queue_threshold_s, config.queue_ramp_s)
        self.coupler = Coupler(self.profile, q, rest, config.none_bias)
        #: What the classifier is calibrated as: a stored performer's name, "auto" or "" (not).
        self.calibrated_as = Path(config.performer).stem if config.performer else ""
        self.auto = AutoCalibration(self.profile.fps) if config.auto_calibrate and not config.performer else None
        self.guard = PositionGuard()
        self.performer_id = config.performer_id
        self.dof_set = self.profile.dof_set
        self.classes = self.profile.cycle_names()
        #: Why the last frame was refused or partly held (PositionGuard), "" if it was not.
        self.refusal = ""

    def step(self, frame: f.Skeleton) -> tuple[f.CoupledPose, f.ClassifierState] | None:
        self.refusal = ""
        if self.performer_id >= 0 and frame.performer != self.performer_id:
            return None
        # Positions as capture conditioned them (the guard: old recordings, non-finite joints).
        pos, self.refusal = self.guard.step(frame.pos, frame.conf, frame.age_s)
        if pos is None:
            return None
        if frame.flags & f.SKEL_LOST:
            self.coupler.reset()
            self.guard.reset()
        if self.auto is not None:
            window = self.auto.step(pos, frame.conf, lost=bool(frame.flags & f.SKEL_LOST), performer=frame.performer)
            if window is not None:
                self.coupler.calibrate(window)
                self.calibrated_as = "auto"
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
            calibrating=self.auto is not None and self.auto.calibrating,
            calibrated_as=self.calibrated_as,
        )
        return coupled, state

    def template_counts(self) -> tuple[int, int, int] | None:
        """The profile's template gate (:mod:`puppetry.classify.template`) since start: (cycle
        decisions it looked at, those it turned into None, None decisions its rescue turned
        into a cycle); None for a profile without one."""
        tg = self.coupler.classifier.template_gate
        return None if tg is None else (tg.checked, tg.vetoed, tg.rescued)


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
        if self.core.refusal:
            self.refuse(self.core.refusal, topic, f"seq {frame.seq}")
        if out is None:
            return []
        return [(self.t_coupled, out[0]), (self.t_state, out[1])]

    def status(self) -> str:
        return "classifying"

    def close(self, now_ns: int) -> list[Output]:
        counts = self.core.template_counts()
        if counts is not None:
            checked, vetoed, rescued = counts
            log.info(
                "template gate: %d of %d cycle decisions turned into None (%.1f %%), %d None "
                "decisions rescued as a cycle",
                vetoed, checked, 100.0 * vetoed / checked if checked else 0.0, rescued)
        return []
