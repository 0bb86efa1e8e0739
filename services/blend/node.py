"""The blend service: joins ``mapping.direct`` and ``classify.coupled`` by ``seq``.

Both derive from the same skeleton frame, so they carry its ``seq``. A direct pose waits at
most ``join_timeout_ms`` for its coupled partner; then it is blended with what there is (the
last coupled state, or direct only) and the frame is flagged ``POSE_PARTIAL`` and counted.
Poses leave in ``seq`` order with ``src_t_ns`` carried through. A pose for another rig (its
``dof_set`` differs from the profile's) is rejected and counted.

A restarted capture (or replay) starts its ``seq`` over. A frame whose ``seq`` is not above the
last emitted one is *late* (discarded, counted) unless its ``src_t_ns`` (capture time, shared by
both inputs) is later than the last emitted pose's: then the source has restarted, the join
starts over (``restarts`` counted) and frames from before the restart are discarded as late.
Without this the blend would drop every frame until the new ``seq`` caught up with the old one.
Frames without a source time (``src_t_ns`` 0) are never taken for a restart.

One valid frame with an absurd time or ``seq`` (issue 17 item 1: ``seq=0, src_t_ns=2**63-1``
took the output to 0 Hz for good) must not stop the output:

- a source time cannot run ahead of this process's clock: the lag ``now - src_t_ns`` of a
  frame (capture to here) is never much below the smallest lag seen so far, so a frame whose
  lag is more than ``TIME_SLACK_NS`` below it is refused (``implausible-time``), never taken
  for a restart. It is a minimum, not the last frame's lag, so a frame delivered late (after
  a stall) does not make the prompt ones after it look early. Between two machines' clocks
  the lag is just offset (constant up to drift), so a capture elsewhere works the same;
- whatever else goes wrong (an absurd first frame, a source on another machine whose clock
  jumped), a run of refusals lasting ``RESYNC_NS`` (at least ``RESYNC_MIN`` frames, none
  accepted in between) resynchronises: the join starts over at the current frame
  (``resyncs`` counted).
"""

from __future__ import annotations

import logging
from typing import Any

import msgspec
import numpy as np

from protocol import frames as f
from protocol.topics import with_namespace
from puppetry.blending import Blender, clip_mask
from puppetry.profile import load_profile
from services.runtime.node import Declaration, Node, Output

log = logging.getLogger("services.blend")

#: Skeleton flags that make the output unreliable: downstream should hold.
_HOLD_FLAGS = f.SKEL_LOST | f.SKEL_STALE
#: How far below the smallest lag seen (local time - src_t_ns) a frame's lag may be.
TIME_SLACK_NS = 500_000_000
#: A run of refused frames this long (and at least RESYNC_MIN of them) resynchronises the join.
RESYNC_NS = 200_000_000
RESYNC_MIN = 3


class BlendConfig(msgspec.Struct, forbid_unknown_fields=True):
    """``[services.<name>.config]`` of a blend service."""

    profile: str
    namespace: str = ""
    join_timeout_ms: float = 30.0
    smoothing: list[float] = msgspec.field(default_factory=lambda: [0.5, 0.3, 0.2])
    max_pending: int = 64


class BlendCore:
    """The pure join-and-blend logic (tests drive it without a bus)."""

    def __init__(self, dof_set: str, lower: np.ndarray, upper: np.ndarray, config: BlendConfig) -> None:
        self.dof_set = dof_set
        self.n = len(lower)
        self.blender = Blender(lower, upper, tuple(config.smoothing))
        self.timeout_ns = int(config.join_timeout_ms * 1e6)
        self.max_pending = config.max_pending
        self.direct: dict[int, tuple[int, f.DirectPose]] = {}  # seq -> (arrival, frame)
        self.coupled: dict[int, f.CoupledPose] = {}
        self.last_coupled: f.CoupledPose | None = None
        self.last_seq = -1
        self.joined = 0
        self.partial = 0
        self.wrong_rig = 0
        self.late = 0
        self.restarts = 0  # upstream restarts seen (seq started over with later source times)
        self.last_src_ns = 0  # src_t_ns of the last emitted pose
        self.epoch_src_ns = 0  # src_t_ns of the first frame since the last restart
        self.min_lag_ns: int | None = None  # smallest now - src_t_ns of a frame taken so far
        self.implausible = 0  # refused: source time ahead of the local clock (counted)
        self.resyncs = 0  # runs of refusals that resynchronised the join
        self._refusing_since: int | None = None  # local time of the first refusal of the run
        self._refused_run = 0
        #: Called with (reason, frame) for every refused frame (the node counts it).
        self.on_refuse: Any = None
        self._mask_src: list[float] = []  # the last coupled mask seen, and it clipped to 0..1
        self._mask = np.zeros(0)

    def _ok(self, frame: f.DirectPose | f.CoupledPose) -> bool:
        # A coupled pose without an active cycle carries no values (nothing to blend): it is
        # still the join partner of its direct pose, so only its DOF set is checked.
        inactive = isinstance(frame, f.CoupledPose) and frame.active < 0 and not frame.values
        if frame.dof_set != self.dof_set or (len(frame.values) != self.n and not inactive):
            self.wrong_rig += 1
            if self.wrong_rig in (1, 10, 100) or self.wrong_rig % 1000 == 0:
                log.warning(
                    "pose for DOF set %r (%d values) does not match the profile's %r (%d DOFs): "
                    "dropped (%d so far); check that every service loads the same profile",
                    frame.dof_set, len(frame.values), self.dof_set, self.n, self.wrong_rig,
                )
            return False
        return True

    def _judge(self, frame: f.DirectPose | f.CoupledPose, now_ns: int) -> str | None:
        """Why ``frame`` is refused (``late``, ``implausible-time``), or None; starts the join
        over on a plausible source restart."""
        src = frame.src_t_ns
        if src and src < self.epoch_src_ns:
            return "late"  # in flight from before the source restarted
        if src and self.min_lag_ns is not None and now_ns - src < self.min_lag_ns - TIME_SLACK_NS:
            return "implausible-time"  # the source's clock cannot run ahead of ours
        if frame.seq > self.last_seq:
            self._took(frame, now_ns)
            return None
        if src and self.last_src_ns and src > self.last_src_ns:
            self.restarts += 1
            log.warning(
                "seq went back from %d to %d with a later source time: the source restarted; "
                "the join starts over (%d restarts so far)", self.last_seq, frame.seq, self.restarts,
            )
            self._start_over(src)
            self._took(frame, now_ns)
            return None
        return "late"

    def _took(self, frame: f.DirectPose | f.CoupledPose, now_ns: int) -> None:
        if frame.src_t_ns:
            lag = now_ns - frame.src_t_ns
            self.min_lag_ns = lag if self.min_lag_ns is None else min(self.min_lag_ns, lag)

    def _start_over(self, src: int) -> None:
        self.direct.clear()
        self.coupled.clear()
        self.last_seq = -1
        self.epoch_src_ns = src

    def _late(self, frame: f.DirectPose | f.CoupledPose, now_ns: int) -> bool:
        """True if ``frame`` is refused (counted); see the module docstring for the rules."""
        reason = self._judge(frame, now_ns)
        if reason is None:
            self._refusing_since = None
            self._refused_run = 0
            return False
        if self._refusing_since is None:
            self._refusing_since = now_ns
        self._refused_run += 1
        if self._refused_run >= RESYNC_MIN and now_ns - self._refusing_since >= RESYNC_NS:
            self.resyncs += 1
            log.warning(
                "%d frames refused over %.0f ms (last: %s, seq %d, src_t_ns %d): resynchronising "
                "the join at this frame (%d resyncs so far)", self._refused_run,
                (now_ns - self._refusing_since) / 1e6, reason, frame.seq, frame.src_t_ns, self.resyncs,
            )
            self._start_over(frame.src_t_ns)
            self.last_src_ns = 0
            self.min_lag_ns = None  # perhaps another clock now: learnt again from this frame
            self._took(frame, now_ns)
            self._refusing_since = None
            self._refused_run = 0
            return False
        if reason == "late":
            self.late += 1
        else:
            self.implausible += 1
        if self.on_refuse is not None:
            self.on_refuse(reason, frame)
        return True

    def add_direct(self, frame: f.DirectPose, now_ns: int) -> list[f.CreaturePose]:
        if not self._ok(frame):
            return []
        if self._late(frame, now_ns):
            return []
        self.direct[frame.seq] = (now_ns, frame)
        return self.flush(now_ns)

    def add_coupled(self, frame: f.CoupledPose, now_ns: int) -> list[f.CreaturePose]:
        if (frame.mask and len(frame.mask) != self.n) or (frame.active >= 0 and len(frame.mask) != self.n):
            self.wrong_rig += 1
            return []
        if not self._ok(frame):
            return []
        if self._late(frame, now_ns):
            return []
        self.coupled[frame.seq] = frame
        while len(self.coupled) > self.max_pending:
            self.coupled.pop(min(self.coupled))
        return self.flush(now_ns)

    def next_deadline(self) -> int | None:
        if not self.direct:
            return None
        return min(t for t, _ in self.direct.values()) + self.timeout_ns

    def flush(self, now_ns: int) -> list[f.CreaturePose]:
        """Emit, in seq order, every direct pose that is joined or has waited long enough."""
        out: list[f.CreaturePose] = []
        for seq in sorted(self.direct):
            arrived, d = self.direct[seq]
            c = self.coupled.pop(seq, None)
            if c is None and now_ns - arrived < self.timeout_ns and len(self.direct) <= self.max_pending:
                break  # keep order: later frames wait for this one
            del self.direct[seq]
            out.append(self._blend(d, c))
        for s in [s for s in self.coupled if s <= self.last_seq]:
            del self.coupled[s]
        return out

    def _blend(self, d: f.DirectPose, c: f.CoupledPose | None) -> f.CreaturePose:
        flags = 0
        if c is None:
            self.partial += 1
            flags |= f.POSE_PARTIAL
            c = self.last_coupled  # hold the coupling state for one frame rather than snapping
        else:
            self.joined += 1
            self.last_coupled = c
        if c is not None and c.active >= 0 and c.values:
            # A cycle's mask is the same list frame after frame: clipped once per change.
            if c.mask != self._mask_src:
                self._mask_src = list(c.mask)
                self._mask = clip_mask(c.mask)
            y = self.blender.step(np.asarray(d.values), np.asarray(c.values), self._mask, c.weight, mask_clipped=True)
        else:
            y = self.blender.step(np.asarray(d.values))
        if d.flags & _HOLD_FLAGS:
            flags |= f.POSE_HOLD
        self.last_seq = d.seq
        self.last_src_ns = d.src_t_ns or self.last_src_ns
        return f.CreaturePose(seq=d.seq, src_t_ns=d.src_t_ns, dof_set=self.dof_set, values=y.tolist(), flags=flags)


class BlendNode(Node):
    """Wires :class:`BlendCore` to the bus."""

    Config = BlendConfig

    def __init__(self, name: str, config: BlendConfig, launch_text: str = "") -> None:
        super().__init__(name, config, launch_text)
        profile = load_profile(config.profile)
        self.core = BlendCore(profile.dof_set, profile.dof_lower, profile.dof_upper, config)
        ns = config.namespace
        self.t_direct = with_namespace(ns, "mapping.direct")
        self.t_coupled = with_namespace(ns, "classify.coupled")
        self.t_out = with_namespace(ns, "creature.pose")
        self.core.on_refuse = lambda reason, frame: self.refuse(
            reason, type(frame).__name__, f"seq {frame.seq}, src_t_ns {frame.src_t_ns}")

    @classmethod
    def declare(cls, config: Any) -> Declaration:
        ns = config.namespace
        return Declaration(
            inputs={with_namespace(ns, "mapping.direct"): "all", with_namespace(ns, "classify.coupled"): "all"},
            outputs=[with_namespace(ns, "creature.pose")],
        )

    def on_frame(self, topic: str, frame: f.Frame, now_ns: int) -> list[Output]:
        if topic == self.t_direct and isinstance(frame, f.DirectPose):
            poses = self.core.add_direct(frame, now_ns)
        elif topic == self.t_coupled and isinstance(frame, f.CoupledPose):
            poses = self.core.add_coupled(frame, now_ns)
        else:
            return []
        return [(self.t_out, p) for p in poses]

    def due_ns(self) -> int | None:
        return self.core.next_deadline()

    def on_tick(self, now_ns: int) -> list[Output]:
        return [(self.t_out, p) for p in self.core.flush(now_ns)]

    def status(self) -> str:
        return "blending"
