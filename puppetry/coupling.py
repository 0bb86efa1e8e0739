"""Runtime motion classification and coupling (paper section 5), one frame at a time.

Per frame: the classifier's features (causal, from its own ring buffer), the SVM decision from
the profile's explicit arrays, the per-class queues (the paper's rule, or the faster leaky
rule), and, with an active cycle, the nearest frame of that cycle's human clip (Euclidean in
the classifier's standardized feature space, the paper's 135-D features or the robust set) and
the paired creature frame y_M. Rest-pose tuning: the classifier is calibrated to the new
performer's rest pose (body size and rest pose; no retraining).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from puppetry.classify.queues import CycleQueues, QueueState
from puppetry.design.classifier import MotionClassifier
from puppetry.profile import Profile, ProfileError

FloatArray = NDArray[np.float64]


@dataclass
class QueueSettings:
    """The queue rule and its timing, in seconds so any sensor rate behaves the same."""

    rule: str = "paper"
    length_s: float = 2.0
    threshold_s: float = 1.0
    ramp_s: float = 0.5


@dataclass
class CouplingResult:
    """One frame's classification and coupling."""

    decision: int  # SVM class this frame, -1 = None
    state: QueueState
    frame_index: int  # matched frame of the active cycle's clip, -1 without one
    y_coupled: FloatArray | None  # creature frame y_M, None without an active cycle
    mask: FloatArray | None


class Coupler:
    """Classifier + queues + nearest-frame coupling for one performer."""

    def __init__(self, profile: Profile, queues: QueueSettings | None = None, rest_pose: FloatArray | None = None) -> None:
        self.classifier = MotionClassifier.from_arrays(profile.classifier)
        if list(self.classifier.classes) != profile.cycle_names():
            raise ProfileError(
                f"profile's classifier classes {self.classifier.classes} do not match its "
                f"cycles {profile.cycle_names()}"
            )
        if rest_pose is not None:
            self.classifier.calibrate(rest_pose)
        q = queues or QueueSettings()
        self.queues = CycleQueues(
            len(profile.cycles), profile.fps, q.length_s, q.threshold_s, q.ramp_s, rule=q.rule
        )
        svm = self.classifier.svm
        self._mean = np.zeros(1) if svm.mean is None else np.asarray(svm.mean)
        self._scale = np.ones(1) if svm.scale is None else np.asarray(svm.scale)
        # The cycles' human clips, standardized once so each frame costs one small matmul.
        self._clips = [(c.human_features - self._mean) / self._scale for c in profile.cycles]
        self._clip_sq = [np.einsum("md,md->m", h, h) for h in self._clips]
        self.cycles = profile.cycles

    def reset(self) -> None:
        """New performer or re-acquired after a loss: empty history and queues."""
        self.classifier.reset()
        self.queues.reset()

    def nearest_frame(self, cycle: int, features: FloatArray) -> int:
        """Index of the active cycle's human frame nearest to ``features`` (D,)."""
        z = (features - self._mean) / self._scale
        h = self._clips[cycle]
        d2 = self._clip_sq[cycle] - 2.0 * (h @ z)
        return int(np.argmin(d2))

    def step(self, positions: FloatArray) -> CouplingResult:
        x = self.classifier.features.step(positions)
        decision = int(self.classifier.svm.predict(x))
        state = self.queues.update(decision)
        if state.active < 0:
            return CouplingResult(decision, state, -1, None, None)
        k = self.nearest_frame(state.active, x)
        cyc = self.cycles[state.active]
        return CouplingResult(decision, state, k, cyc.creature_values[k], cyc.mask)
