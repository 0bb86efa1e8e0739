"""The paper's queue rule (section 5): per-frame classifier decisions to an active cycle and a weight.

Rule ``"paper"``. Every cycle class c has a queue Q_c of the last ``L`` decisions (1 if the
frame was classified c, else 0; a None decision adds 0 to every queue). The paper's numbers at
30 Hz (L = 60, threshold 30, ramp 15) are given here in seconds (2.0, 1.0, 0.5) and turned into
frames with the input rate, so a 120 Hz stream behaves the same in time. With ``n_c`` the count
of ones in Q_c and ``thr`` the threshold in frames:

- A queue becomes **active** when ``n_c > thr`` (strictly, "bigger than the threshold").
- **Decision (ties and hysteresis; the paper leaves it open):** the active queue stays active
  for as long as its count exceeds the threshold, even if another queue's count exceeds it too
  or becomes larger; it is released the frame its count drops to ``thr`` or below. Only then
  may another queue take over: the one with the largest count above the threshold, ties going
  to the lowest class index. With the paper's numbers (thr = L / 2) at most one queue can exceed
  the threshold, since the counts add up to at most L, so the rule then reduces to the paper's.
- The blending weight is ``w = clamp((n_* - thr) / ramp, 0, 1)`` for the active queue (the
  paper's ``min((sum Q*_j - 30) / 15, 1)``, which is positive whenever a queue is active), and
  0 without an active queue.
- ``fill`` is ``n_c / L`` per class.

Rule ``"fast"`` (ours): a leaky counter per class instead of a box window, with hysteresis.
``fill_c <- fill_c + a (x_c - fill_c)`` with ``x_c`` = 1 if the frame was classified c, else 0,
and ``a = 1 - exp(-1 / (tau_s fps))`` (an exponential moving average with time constant
``tau_s``, rate independent). A class becomes active when its fill reaches ``on`` and stays
active until its fill drops below ``off`` (``off < on``: a few wrong decisions in a row do not
switch the coupling off); a new activation picks the largest fill >= ``on`` (lowest index on
ties) and never preempts the current active class. The weight ramps from 0 at ``off`` to 1 at
``off + ramp_fill``: ``w = clamp((fill_* - off) / ramp_fill, 0, 1)``, so it falls continuously
to 0 at release (onset jumps to ``(on - off) / ramp_fill``: a faster onset is what the rule is
for). With a classifier that is right a fraction p of the frames, onset takes about
``tau ln(p / (p - on))`` and offset ``tau ln(p / off)`` seconds; the defaults (tau 0.2 s,
on 0.45, off 0.4) give about 0.13 s and 0.17 s at p = 0.95, leaving room for the features'
own delay (their 0.5-0.8 s windows) within the 0.5 s aim, while a None stretch with isolated
wrong decisions (each adds at most ``a`` = 0.154 to a fill) needs 4 wrong frames in a row to
trigger from an empty counter, and one wrong decision every third frame never does (its fill
peaks at 0.39). Decision: these defaults come from a grid (tau 0.15-0.3 s, on 0.45-0.65, off
0.3-0.5) on synthetic naive users of seeds other than the benchmark's: mean onset 0.34 s and
offset 0.41 s (worst creature 0.44/0.45 s) with the highest queue class accuracy save tau
0.15 s, which triggers on 3 wrong frames; the former defaults (0.3, 0.55, 0.3) measured
0.52/0.61 s and 1.5 points less accuracy.
"""

from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

RULES: tuple[str, ...] = ("paper", "fast")


class QueueState(NamedTuple):
    """The queues after one update (immutable; a named tuple: made every frame, so the cheapest
    immutable record, a third of a frozen dataclass's construction time).

    Attributes:
        fill: (n_classes,) per-class fill in 0..1 (count / length, or the leaky counter).
        active: the active class index, or -1 for none.
        weight: the blending weight w of paper Eq. 7 in 0..1 (0 when ``active == -1``).
    """

    fill: FloatArray
    active: int
    weight: float


class CycleQueues:
    """Per-class decision queues turning per-frame decisions into an active class and a weight.

    Args:
        n_classes: number of cycle classes (decisions are 0..n_classes-1, or -1 for None).
        fps: decision rate in Hz.
        length_s, threshold_s, ramp_s: the paper rule's queue length, threshold and weight ramp
            in seconds (defaults = the paper's 60, 30, 15 frames at 30 Hz).
        rule: ``"paper"`` or ``"fast"`` (see the module docstring).
        tau_s, on, off, ramp_fill: the fast rule's time constant and fill thresholds.
    """

    def __init__(
        self,
        n_classes: int,
        fps: float,
        length_s: float = 2.0,
        threshold_s: float = 1.0,
        ramp_s: float = 0.5,
        rule: str = "paper",
        tau_s: float = 0.2,
        on: float = 0.45,
        off: float = 0.4,
        ramp_fill: float = 0.4,
    ) -> None:
        if n_classes < 1:
            raise ValueError("need at least one cycle class")
        if not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be positive, got {fps}")
        if rule not in RULES:
            raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
        self.n_classes = int(n_classes)
        self.fps = float(fps)
        self.rule = rule
        # Frames, rounded: 2.0 s at 30 Hz is exactly the paper's 60.
        self.length = max(1, round(length_s * fps))
        self.threshold = round(threshold_s * fps)
        self.ramp = max(1, round(ramp_s * fps))
        if not 0 <= self.threshold < self.length:
            raise ValueError("threshold must lie in [0, length)")
        if not (0.0 < off < on <= 1.0 and tau_s > 0 and ramp_fill > 0):
            raise ValueError("fast rule needs tau_s > 0, 0 < off < on <= 1, ramp_fill > 0")
        self.tau_s, self.on, self.off, self.ramp_fill = float(tau_s), float(on), float(off), float(
            ramp_fill
        )
        self.alpha = 1.0 - math.exp(-1.0 / (tau_s * fps))
        self.reset()

    def reset(self) -> None:
        """Empty queues (all zeros) and no active class."""
        self._window: deque[int] = deque([-1] * self.length, maxlen=self.length)
        # Per-class counts twice: Python ints for the rule's comparisons (no numpy scalars per
        # frame) and a float64 array (exact small integers) that gives the fill in one division.
        self._count_list = [0] * self.n_classes
        self._counts = np.zeros(self.n_classes)
        self._fill = np.zeros(self.n_classes)
        self._active = -1

    @property
    def active(self) -> int:
        return self._active

    def update(self, decision: int) -> QueueState:
        """Push one frame's decision (-1 = None, else a class index) and return the new state."""
        d = int(decision)
        if not -1 <= d < self.n_classes:
            raise ValueError(f"decision {d} outside -1..{self.n_classes - 1}")
        if self.rule == "paper":
            return self._update_paper(d)
        return self._update_fast(d)

    def run(self, decisions: np.ndarray | list[int]) -> tuple[np.ndarray, FloatArray]:
        """Update with a sequence of decisions: (active (T,), weight (T,)) after each."""
        dec = np.asarray(decisions, dtype=np.int64).reshape(-1)
        act = np.empty(dec.shape[0], dtype=np.int64)
        w = np.empty(dec.shape[0])
        for t, d in enumerate(dec):
            s = self.update(int(d))
            act[t], w[t] = s.active, s.weight
        return act, w

    # -- rules -------------------------------------------------------------------------------

    def _update_paper(self, d: int) -> QueueState:
        old = self._window[0]  # the entry the full deque drops on append
        self._window.append(d)
        counts, arr = self._count_list, self._counts
        if old >= 0:
            counts[old] -= 1
            arr[old] = counts[old]
        if d >= 0:
            counts[d] += 1
            arr[d] = counts[d]
        thr = self.threshold
        if self._active >= 0 and counts[self._active] <= thr:
            self._active = -1
        if self._active < 0:
            top = max(counts)
            if top > thr:
                self._active = counts.index(top)  # first maximum: ties to the lowest index
        w = 0.0
        if self._active >= 0:
            w = min(max((float(counts[self._active]) - thr) / self.ramp, 0.0), 1.0)
        return QueueState(arr / self.length, self._active, w)

    def _update_fast(self, d: int) -> QueueState:
        self._fill *= 1.0 - self.alpha
        if d >= 0:
            self._fill[d] += self.alpha
        if self._active >= 0 and self._fill[self._active] < self.off:
            self._active = -1
        if self._active < 0:
            best = int(np.argmax(self._fill))
            if self._fill[best] >= self.on:
                self._active = best
        w = 0.0
        if self._active >= 0:
            w = min(max((self._fill[self._active] - self.off) / self.ramp_fill, 0.0), 1.0)
        return QueueState(self._fill.copy(), self._active, float(w))
