"""Template gate: a cycle decision of the SVM must look like the designer's own motion.

After the SVM (and the motion gate) says cycle ``c``, the last :attr:`TemplateGate.window`
frames of the joints that class ``c`` moves (in the classifier's calibrated body coordinates:
what :meth:`~puppetry.classify.features.FeatureExtractor.body_coordinates` computes, scaled to
the designer and rest-relative) are compared with the designer's windows of that cycle. If the
nearest one is farther than the class's threshold, the decision becomes None. Causal, pure
numpy, no state of its own beyond two counters: the window is the feature extractor's history.

**Descriptor** (:func:`descriptors`), of a window (W frames x 3J coordinates of the class's J
joints): mean-centred, divided by its RMS displacement (plus a floor of :data:`FLOOR_M` = 2 cm,
so a still limb's jitter is not shape); the velocity of that normalised window
(``numpy.gradient``) divided by its own RMS (+ 1e-3); then the second-moment matrix
``Z^T Z / W`` of ``Z = [position, velocity]`` (6J x 6J), its upper triangle weighted so the
Euclidean distance of descriptors is the Frobenius distance of the matrices. Translation and
scale of the window leave it unchanged (above the floor); the direction of the motion, which
joints move together and in which phase, do not: a knock at the place of a wave is far.

**Training** (:func:`puppetry.design.classifier.train_classifier` builds it with
:func:`build_gate`): per class, the joints whose spread over a repetition (median over the
repetitions of the norm of the per-axis std) is at least ``joint_fraction`` of the largest;
the references are every full window inside each repetition; the threshold is
``max(factor x quantile_q(leave-one-repetition-out distances), quantile_none_q(distances of the
designer's none-take windows))``. A class with fewer than two repetitions of at least W frames
has no leave-one-out distances and is not gated.

**Rescue** (optional, :attr:`TemplateGate.rescue`): the other way round. A frame the SVM, the
motion gate or the veto left at None becomes cycle ``c`` when its window is closer to ``c``'s
references than the class's rescue threshold and the class's joints move at least
:attr:`TemplateGate.rescue_rms` (RMS displacement of the window, metres at the designer's
size), and at least :attr:`TemplateGate.rescue_noise` times the median RMS of the performer's
rest take's windows (:meth:`TemplateGate.calibrate`: a noisy sensor's standing jitter is not a
small cycle); of several such classes, the one with the smallest distance relative to its threshold.
The rescue threshold is a low quantile of the distances of windows the designer gave as *not*
that cycle (their none takes, and their repetitions of the other cycles) to its references, so
the designer's own None motion is almost never rescued. Another person's cycle that the SVM
misses (their wave is bigger, or lower, than the designer's) but whose shape is the designer's
is recognised (measured on the development people: bench/bench_real_people.py, issue 13).

Stored as explicit arrays in the classifier's (:meth:`TemplateGate.to_arrays`), no pickles.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray

from puppetry.human import NUM_JOINTS

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

NONE = -1
#: RMS displacement floor of the normalised window (metres, designer size).
FLOOR_M = 0.02
#: Floor of the velocity's RMS (per frame, in units of the normalised window).
VEL_FLOOR = 1e-3
#: References either side of the last match that :meth:`TemplateGate.step` tries first.
_NEAR = 8
#: Principal directions of a class's references the rescue's lower bound projects onto.
_PROJ_DIMS = 16
#: The keys :meth:`TemplateGate.to_arrays` writes (all or none of them are in a classifier's).
ARRAY_KEYS = ("template_window", "template_floor_m", "template_joints", "template_rows",
              "template_refs", "template_threshold", "template_gated")
#: The rescue's keys (optional, both or neither: gates made before the rescue have none).
RESCUE_KEYS = ("template_rescue", "template_rescue_rms", "template_rescue_noise")


def _triu(d: int) -> tuple[IntArray, IntArray, FloatArray]:
    iu = np.triu_indices(d)
    return iu[0], iu[1], np.where(iu[0] == iu[1], 1.0, np.sqrt(2.0))


def descriptor_size(num_joints: int) -> int:
    """Length of the descriptor of a window of ``num_joints`` joints."""
    d = 6 * num_joints
    return d * (d + 1) // 2


def window_rms(windows: FloatArray) -> FloatArray:
    """RMS displacement (N,) of windows (N, W, D) about their own mean (metres)."""
    win = np.asarray(windows, dtype=np.float64)
    c = win - win.mean(axis=1, keepdims=True)
    return np.sqrt(np.mean(np.sum(c * c, axis=2), axis=1))  # type: ignore[no-any-return]


def rest_jitter(rest: FloatArray, cols: IntArray, window: int) -> float:
    """Median RMS displacement of the full windows of a rest take (T, 15, 3) on the flat
    coordinates ``cols`` (0 when the take is shorter than a window); windows with a missing
    joint (NaN) say nothing about jitter and are left out."""
    x = np.asarray(rest, dtype=np.float64).reshape(-1, 3 * NUM_JOINTS)[:, cols]
    r = window_rms(full_windows(x, window))
    r = r[np.isfinite(r)]
    return float(np.median(r)) if r.size else 0.0


def descriptors(windows: FloatArray, floor_m: float = FLOOR_M) -> FloatArray:
    """Descriptors (N, F) of windows (N, W, 3J) (module docstring)."""
    win = np.asarray(windows, dtype=np.float64)
    _, w, d = win.shape
    c = win - win.mean(axis=1, keepdims=True)
    rms = np.sqrt(np.mean(np.sum(c * c, axis=2), axis=1))
    c = c / (rms + floor_m)[:, None, None]
    v = np.gradient(c, axis=1) if w > 1 else np.zeros_like(c)
    v = v / (np.sqrt(np.mean(np.sum(v * v, axis=2), axis=1)) + VEL_FLOOR)[:, None, None]
    z = np.concatenate([c, v], axis=2)
    m = np.einsum("nwi,nwj->nij", z, z) / w
    i, j, wgt = _triu(2 * d)
    return m[:, i, j] * wgt  # type: ignore[no-any-return]


def full_windows(x: FloatArray, window: int) -> FloatArray:
    """Every full window (T - W + 1, W, D) of rows (T, D) (none if T < W)."""
    if x.shape[0] < window:
        return np.zeros((0, window, x.shape[1]))
    return np.moveaxis(sliding_window_view(x, window, axis=0), -1, 1)


def padded_windows(x: FloatArray, window: int) -> FloatArray:
    """The window ending at every frame (T, W, D) of rows (T, D), the first frame repeated
    before the start (as the feature extractor's history is after a reset)."""
    pad = np.concatenate([np.repeat(x[:1], window - 1, axis=0), x], axis=0)
    return full_windows(pad, window)


def nearest_distance(q: FloatArray, refs: FloatArray) -> FloatArray:
    """Euclidean distance (N,) of each row of ``q`` to its nearest row of ``refs``."""
    if refs.shape[0] == 0:
        return np.full(q.shape[0], np.inf)
    d2 = (np.einsum("nf,nf->n", q, q)[:, None] + np.einsum("mf,mf->m", refs, refs)[None, :]
          - 2.0 * q @ refs.T)
    return np.sqrt(np.maximum(d2.min(axis=1), 0.0))  # type: ignore[no-any-return]


class TemplateGate:
    """The per-class template gate (module docstring): joints (K, 15) bool, references (per
    class (M_c, F_c)), thresholds (K,), which classes are gated (K,), the window length; the
    rescue's thresholds (K,; 0: the class is never rescued) and least RMS displacements (K,),
    or None for no rescue."""

    def __init__(self, joints: NDArray[np.bool_], refs: Sequence[FloatArray], threshold: FloatArray,
                 gated: NDArray[np.bool_], window: int, floor_m: float = FLOOR_M,
                 rescue: FloatArray | None = None, rescue_rms: FloatArray | None = None,
                 rescue_noise: float = 0.0) -> None:
        self.joints = np.asarray(joints, dtype=bool)
        k = self.joints.shape[0] if self.joints.ndim == 2 else -1
        if self.joints.shape != (k, NUM_JOINTS) or k < 1:
            raise ValueError(f"template gate joints must be (K, {NUM_JOINTS}), got {self.joints.shape}")
        self.window = int(window)
        if self.window < 2:
            raise ValueError(f"template gate window must be at least 2 frames, got {window!r}")
        self.floor_m = float(floor_m)
        if not (np.isfinite(self.floor_m) and self.floor_m > 0.0):
            raise ValueError(f"template gate floor must be positive, got {floor_m!r}")
        self.threshold = np.asarray(threshold, dtype=np.float64).reshape(-1)
        self.gated = np.asarray(gated, dtype=bool).reshape(-1)
        if self.threshold.shape != (k,) or self.gated.shape != (k,) or len(refs) != k:
            raise ValueError("template gate: joints, references, thresholds and gated disagree in classes")
        if not np.all(np.isfinite(self.threshold)) or np.any(self.threshold < 0):
            raise ValueError("template gate thresholds must be finite and >= 0")
        self.refs: list[FloatArray] = []
        for c in range(k):
            nj = int(self.joints[c].sum())
            r = np.ascontiguousarray(np.asarray(refs[c], dtype=np.float64))
            if self.gated[c]:
                if nj == 0 or r.ndim != 2 or r.shape[0] == 0 or r.shape[1] != descriptor_size(nj):
                    raise ValueError(f"template gate class {c}: references {r.shape} do not fit "
                                     f"{nj} joints ({descriptor_size(nj)} columns)")
                if not np.all(np.isfinite(r)):
                    raise ValueError(f"template gate class {c}: references hold NaN or Inf")
            self.refs.append(r.reshape(-1, descriptor_size(nj)) if nj else np.zeros((0, 0)))
        if (rescue is None) != (rescue_rms is None):
            raise ValueError("template gate rescue needs both its thresholds and its least RMS")
        self.rescue: FloatArray | None = None
        self.rescue_rms: FloatArray | None = None
        if rescue is not None and rescue_rms is not None:
            self.rescue = np.asarray(rescue, dtype=np.float64).reshape(-1)
            self.rescue_rms = np.asarray(rescue_rms, dtype=np.float64).reshape(-1)
            if self.rescue.shape != (k,) or self.rescue_rms.shape != (k,):
                raise ValueError(f"template gate rescue: {self.rescue.shape[0]} thresholds and "
                                 f"{self.rescue_rms.shape[0]} RMS for {k} classes")
            for name, v in (("thresholds", self.rescue), ("RMS", self.rescue_rms)):
                if not np.all(np.isfinite(v)) or np.any(v < 0):
                    raise ValueError(f"template gate rescue {name} must be finite and >= 0")
            # A class without references (not gated) has nothing to be rescued to.
            self.rescue = np.where(self.gated, self.rescue, 0.0)
        self.rescue_noise = float(rescue_noise)
        if not (math.isfinite(self.rescue_noise) and self.rescue_noise >= 0.0):
            raise ValueError(f"template gate rescue noise factor must be finite and >= 0, got {rescue_noise!r}")
        #: Per class, the least RMS the rescue needs now: rescue_rms, raised by the performer's
        #: rest jitter (:meth:`calibrate`).
        self.rescue_min = None if self.rescue_rms is None else self.rescue_rms.copy()
        #: Classes a None frame may be rescued to, in order (ties go to the first).
        self._rescuable = ([] if self.rescue is None else
                           [c for c in range(k) if self.rescue[c] > 0.0 and self.refs[c].shape[0] > 0])
        # Per rescuable class, an exact lower bound on the distance to every reference at a
        # fraction of the full search's cost (most None frames are far from every cycle): the
        # references' first principal directions P, their projections, and their residuals off
        # P. |f - r|^2 = |P(f - r)|^2 + |res(f) - res(r)|^2 >= |P(f - r)|^2 + (|res f| - |res r|)^2.
        self._proj: dict[int, tuple[FloatArray, FloatArray, FloatArray]] = {}
        for c in self._rescuable:
            r = self.refs[c]
            _, _, vt = np.linalg.svd(r, full_matrices=False)
            basis = np.ascontiguousarray(vt[: min(_PROJ_DIMS, vt.shape[0])])
            proj = np.ascontiguousarray(r @ basis.T)
            res = np.sqrt(np.maximum(np.einsum("mf,mf->m", r, r) - np.einsum("mk,mk->m", proj, proj), 0.0))
            self._proj[c] = (basis, proj, res)
        # Per class: flat coordinate indices of its joints, |r|^2 of its references, and the
        # flat upper-triangle indices and weights of its (6J x 6J) moment matrix.
        self._cols = [np.flatnonzero(np.repeat(j, 3)) for j in self.joints]
        self._ref_sq = [np.einsum("mf,mf->m", r, r) for r in self.refs]
        self._tri = []
        for c in range(k):
            d = 6 * int(self.joints[c].sum())
            i, j, wgt = _triu(d)
            self._tri.append((i * d + j, wgt / self.window))
        #: Cycle decisions looked at and turned into None since construction (live statistics).
        self.checked = 0
        self.vetoed = 0
        #: None decisions turned into a cycle by the rescue since construction.
        self.rescued = 0
        self._last = [-1] * k  # per class: the reference nearest to the last window checked
        # Centring (I - 1/W) and numpy.gradient's first differences (central inside, one-sided
        # at the ends) of the centred window, stacked: one (2W, W) product per frame.
        w = self.window
        centre = np.eye(w) - 1.0 / w
        grad = np.zeros((w, w))
        grad[0, :2] = (-1.0, 1.0)
        grad[-1, -2:] = (-1.0, 1.0)
        for row in range(1, w - 1):
            grad[row, row - 1], grad[row, row + 1] = -0.5, 0.5
        self._ops = np.vstack([centre, grad @ centre])
        self._z = [np.zeros((w, 6 * int(j.sum()))) for j in self.joints]

    @property
    def num_classes(self) -> int:
        return int(self.joints.shape[0])

    def calibrate(self, rest_body: FloatArray) -> None:
        """The rescue's noise floor from the performer's rest take in body coordinates
        (T, 15, 3): per class, :attr:`rescue_noise` times the median RMS of its full windows
        (none when the take is shorter than a window); never below :attr:`rescue_rms`."""
        if self.rescue_rms is None:
            return
        floor = np.zeros(self.num_classes)
        for c in self._rescuable:
            floor[c] = self.rescue_noise * rest_jitter(rest_body, self._cols[c], self.window)
        self.rescue_min = np.maximum(self.rescue_rms, floor)

    @property
    def rescues(self) -> bool:
        """Whether a None decision may be rescued (so :meth:`step` wants None decisions too)."""
        return bool(self._rescuable)

    # -- batch ----------------------------------------------------------------------------------

    def distances(self, body: FloatArray, cls: int, windows: str = "padded") -> FloatArray:
        """Distance of the window ending at every frame of body coordinates (T, 15, 3) to class
        ``cls``'s references (``windows="full"``: only full windows, T - W + 1 of them)."""
        x = np.asarray(body, dtype=np.float64).reshape(-1, 3 * NUM_JOINTS)[:, self._cols[cls]]
        win = padded_windows(x, self.window) if windows == "padded" else full_windows(x, self.window)
        if win.shape[0] == 0:
            return np.zeros(0)
        return nearest_distance(descriptors(win, self.floor_m), self.refs[cls])

    def apply(self, body: FloatArray, decisions: IntArray) -> IntArray:
        """Batch gate: decisions (T,) of a take whose body coordinates are (T, 15, 3), the
        window of frame t padded with frame 0 before the start (:func:`padded_windows`)."""
        dec = np.asarray(decisions, dtype=np.int64).copy()
        x = np.asarray(body, dtype=np.float64).reshape(-1, 3 * NUM_JOINTS)
        for c in range(self.num_classes):
            t = np.flatnonzero(dec == c)
            if t.size == 0 or not self.gated[c]:
                continue
            win = padded_windows(x[:, self._cols[c]], self.window)[t]
            far = nearest_distance(descriptors(win, self.floor_m), self.refs[c]) > self.threshold[c]
            dec[t[far]] = NONE
        if self._rescuable:
            t = np.flatnonzero(dec == NONE)
            if t.size:
                dec[t] = self._rescue_batch(x, t)
        return dec

    def _rescue_batch(self, x: FloatArray, t: IntArray) -> IntArray:
        """The rescue's decisions (len(t),) for the frames ``t`` of coordinate rows (T, 45)."""
        assert self.rescue is not None and self.rescue_min is not None
        best = np.full(t.size, NONE, dtype=np.int64)
        best_ratio = np.full(t.size, np.inf)
        for c in self._rescuable:
            win = padded_windows(x[:, self._cols[c]], self.window)[t]
            moving = np.flatnonzero(window_rms(win) >= self.rescue_min[c])
            if moving.size == 0:
                continue
            ratio = nearest_distance(descriptors(win[moving], self.floor_m), self.refs[c]) / self.rescue[c]
            take = (ratio < 1.0) & (ratio < best_ratio[moving])
            best[moving[take]] = c
            best_ratio[moving[take]] = ratio[take]
        return best

    # -- online ---------------------------------------------------------------------------------

    def descriptor_one(self, window: FloatArray, cls: int) -> FloatArray:
        """The descriptor (F_c,) of one window (W, 15, 3) or (W, 45) for class ``cls``: as
        :func:`descriptors`, with the centring and the gradient (both linear) as one product
        (the same values up to rounding)."""
        w = self.window
        x = np.asarray(window).reshape(w, 3 * NUM_JOINTS)[:, self._cols[cls]]
        cg = self._ops.dot(x)  # rows 0..W-1: x centred; W..2W-1: its gradient in time
        d = x.shape[1]
        flat = cg.reshape(-1)
        c0 = flat[: w * d]
        a = 1.0 / (math.sqrt(float(c0.dot(c0)) / w) + self.floor_m)
        g0 = flat[w * d :]
        b = 1.0 / (a * math.sqrt(float(g0.dot(g0)) / w) + VEL_FLOOR)
        z = self._z[cls]
        np.multiply(cg[:w], a, out=z[:, :d])
        np.multiply(cg[w:], a * b, out=z[:, d:])
        idx, wgt = self._tri[cls]
        return z.T.dot(z).reshape(-1)[idx] * wgt  # type: ignore[no-any-return]

    def distance_one(self, window: FloatArray, cls: int) -> float:
        """Distance of one window (W, 15, 3) or (W, 45) to class ``cls``'s references."""
        f = self.descriptor_one(window, cls)
        d2 = self._ref_sq[cls] - 2.0 * self.refs[cls].dot(f)
        return float(np.sqrt(max(float(d2.min()) + float(f.dot(f)), 0.0)))

    def step(self, window: FloatArray, decision: int) -> int:
        """The gated decision of one frame: ``window`` the last W frames of body coordinates
        (W, 15, 3) or (W, 45), newest last; ``decision`` the SVM's (after the motion gate).

        The decision is whether *any* reference lies within the threshold, so the references
        next to the one that matched last time (consecutive windows of a cycle match
        consecutive references) are tried first; only when none of them is near enough are
        all of them searched (the same outcome as :meth:`distance_one` > threshold, at a
        tenth of the cost on most frames)."""
        if decision < 0:
            return self._rescue_one(window) if self._rescuable else decision
        if not self.gated[decision]:
            return decision
        self.checked += 1
        c = decision
        f = self.descriptor_one(window, c)
        ff, thr = float(f.dot(f)), float(self.threshold[c])
        r, sq = self.refs[c], self._ref_sq[c]
        last = self._last[c]
        if last >= 0:
            lo, hi = max(0, last - _NEAR), min(r.shape[0], last + _NEAR + 1)
            d2 = sq[lo:hi] - 2.0 * r[lo:hi].dot(f)
            k = int(d2.argmin())
            if math.sqrt(max(float(d2[k]) + ff, 0.0)) <= thr:  # distance_one's arithmetic
                self._last[c] = lo + k
                return decision
        d2 = sq - 2.0 * r.dot(f)
        k = int(d2.argmin())
        self._last[c] = k
        if math.sqrt(max(float(d2[k]) + ff, 0.0)) > thr:
            self.vetoed += 1
            return self._rescue_one(window, (c, f)) if self._rescuable else NONE
        return decision

    def _rescue_one(self, window: FloatArray, known: tuple[int, FloatArray] | None = None) -> int:
        """The rescue's decision for one window (W, 15, 3) or (W, 45) whose decision is None
        (as :meth:`_rescue_batch`); ``known``: a class and the window's descriptor for it,
        already computed (the veto's), so it is not computed again."""
        assert self.rescue is not None and self.rescue_min is not None
        w = self.window
        flat = np.asarray(window).reshape(w, 3 * NUM_JOINTS)
        cen = flat - flat.mean(axis=0)
        spread = np.einsum("ij,ij->j", cen, cen)  # per coordinate, its squared spread in the window
        best, best_ratio = NONE, 1.0
        for c in self._rescuable:
            if math.sqrt(float(spread[self._cols[c]].sum()) / w) < self.rescue_min[c]:
                continue  # the class's joints barely move: no rescue to it (cheap, most frames)
            f = known[1] if known is not None and known[0] == c else self.descriptor_one(flat, c)
            ff = float(f.dot(f))
            reach = float(self.rescue[c]) * best_ratio  # a distance under this beats the best so far
            basis, proj, res = self._proj[c]
            pf = basis.dot(f)
            rf = math.sqrt(max(ff - float(pf.dot(pf)), 0.0))
            off = proj - pf
            low = np.einsum("mk,mk->m", off, off) + np.square(np.maximum(rf - res, 0.0))
            if float(low.min()) >= reach * reach * (1.0 + 1e-9):
                continue  # even the lower bound is too far: no reference can be near enough
            d2 = self._ref_sq[c] - 2.0 * self.refs[c].dot(f)
            ratio = math.sqrt(max(float(d2.min()) + ff, 0.0)) / float(self.rescue[c])
            if ratio < best_ratio:
                best, best_ratio = c, ratio
        if best >= 0:
            self.rescued += 1
        return best

    # -- explicit arrays ------------------------------------------------------------------------

    def to_arrays(self) -> dict[str, Any]:
        """The gate's entries of :meth:`MotionClassifier.to_arrays` (:data:`ARRAY_KEYS`)."""
        return {
            "template_window": int(self.window),
            "template_floor_m": float(self.floor_m),
            "template_joints": self.joints.astype(np.int64),
            "template_rows": np.array([r.shape[0] for r in self.refs], dtype=np.int64),
            "template_refs": np.concatenate([r.reshape(-1) for r in self.refs]).astype(np.float64),
            "template_threshold": self.threshold.copy(),
            "template_gated": self.gated.astype(np.int64),
            **({} if self.rescue is None or self.rescue_rms is None else {
                "template_rescue": self.rescue.copy(), "template_rescue_rms": self.rescue_rms.copy(),
                "template_rescue_noise": float(self.rescue_noise)}),
        }

    @classmethod
    def from_arrays(cls, d: Mapping[str, Any]) -> TemplateGate | None:
        """Inverse of :meth:`to_arrays`; None when ``d`` holds no gate (classifiers made
        before it); a ValueError when it holds part of one or the parts disagree."""
        present = [k for k in ARRAY_KEYS if k in d]
        if not present:
            return None
        if len(present) != len(ARRAY_KEYS):
            missing = [k for k in ARRAY_KEYS if k not in d]
            raise ValueError(f"template gate incomplete: missing {', '.join(missing)}")
        joints = np.asarray(d["template_joints"], dtype=np.int64)
        if joints.ndim != 2 or joints.shape[1] != NUM_JOINTS or not np.all((joints == 0) | (joints == 1)):
            raise ValueError(f"template_joints must be (K, {NUM_JOINTS}) of 0/1, got shape {joints.shape}")
        rows = np.asarray(d["template_rows"], dtype=np.int64).reshape(-1)
        flat = np.asarray(d["template_refs"], dtype=np.float64).reshape(-1)
        if rows.shape != (joints.shape[0],) or np.any(rows < 0):
            raise ValueError("template_rows must hold one count >= 0 per class")
        sizes = [int(n) * descriptor_size(int(j.sum())) for n, j in zip(rows, joints)]
        if sum(sizes) != flat.size:
            raise ValueError(f"template_refs has {flat.size} values, the rows and joints need {sum(sizes)}")
        refs, at = [], 0
        for n, j, size in zip(rows, joints, sizes):
            refs.append(flat[at : at + size].reshape(int(n), descriptor_size(int(j.sum()))))
            at += size
        rescue = [k for k in RESCUE_KEYS if k in d]
        if rescue and len(rescue) != len(RESCUE_KEYS):
            missing = [k for k in RESCUE_KEYS if k not in d]
            raise ValueError(f"template gate rescue incomplete: missing {', '.join(missing)}")
        return cls(joints.astype(bool), refs, np.asarray(d["template_threshold"], dtype=np.float64),
                   np.asarray(d["template_gated"], dtype=np.int64).astype(bool),
                   int(np.asarray(d["template_window"])), float(np.asarray(d["template_floor_m"])),
                   rescue=np.asarray(d["template_rescue"], dtype=np.float64) if rescue else None,
                   rescue_rms=np.asarray(d["template_rescue_rms"], dtype=np.float64) if rescue else None,
                   rescue_noise=float(np.asarray(d["template_rescue_noise"])) if rescue else 0.0)


def class_joints(reps: Sequence[FloatArray], fraction: float,
                 ignored: NDArray[np.bool_] | None = None) -> NDArray[np.bool_]:
    """Joints (15,) whose spread in the repetitions (median over them of the norm of the
    per-axis std, body coordinates) is at least ``fraction`` of the largest joint's; joints
    ``ignored`` (15,) never count (the classifier's ``ignore_joints``)."""
    amp = np.median([np.linalg.norm(r.std(axis=0), axis=-1) for r in reps], axis=0)
    if ignored is not None:
        amp = np.where(ignored, 0.0, amp)
    top = float(amp.max())
    return np.asarray(amp >= fraction * top) if top > 0 else np.zeros(NUM_JOINTS, dtype=bool)


def build_gate(reps_by_class: Sequence[Sequence[FloatArray]], none_takes: Sequence[FloatArray],
               window: int, joint_fraction: float, quantile: float, factor: float,
               none_quantile: float, floor_m: float = FLOOR_M,
               ignored: NDArray[np.bool_] | None = None,
               extra: Sequence[Sequence[FloatArray]] | None = None,
               rescue_quantile: float | None = None,
               rescue_motion: float = 1.0, rescue_noise: float = 0.0,
               rest: FloatArray | None = None) -> tuple[TemplateGate, dict[str, Any]]:
    """The gate from the designer's repetitions of each class (body coordinates, each
    (T_r, 15, 3); class i = entry i) and none takes (body coordinates), with what it found
    per class (joints, leave-one-out and none quantiles, threshold) for the training info.
    ``ignored`` (15,): joints the gate never looks at (the classifier's ``ignore_joints``).
    ``extra``: per class, more takes (body coordinates) whose windows join the references of a
    gated class once its threshold is set from the designer's (an enrolled performer's own
    cycles); the rescue's threshold is then taken against all the references, and a
    performer's takes of the other classes count among the windows that are not the class."""
    k = len(reps_by_class)
    joints = np.zeros((k, NUM_JOINTS), dtype=bool)
    refs: list[FloatArray] = []
    thr = np.zeros(k)
    gated = np.zeros(k, dtype=bool)
    rescue, rescue_rms = np.zeros(k), np.zeros(k)
    info: dict[str, Any] = {"loro_quantile": [], "none_quantile": [], "reference_windows": []}
    none_flat = [np.asarray(b, dtype=np.float64).reshape(-1, 3 * NUM_JOINTS) for b in none_takes]
    for c, reps in enumerate(reps_by_class):
        reps = [np.asarray(r, dtype=np.float64) for r in reps if r.shape[0] > 0]
        if not reps:
            refs.append(np.zeros((0, 0)))
            for values in info.values():
                values.append(None)
            continue
        joints[c] = class_joints(reps, joint_fraction, ignored)
        if not joints[c].any():  # every joint it moves is ignored: nothing to compare
            refs.append(np.zeros((0, 0)))
            for values in info.values():
                values.append(None)
            continue
        cols = np.flatnonzero(np.repeat(joints[c], 3))
        size = descriptor_size(int(joints[c].sum()))
        per = []
        for r in reps:
            w = full_windows(r.reshape(-1, 3 * NUM_JOINTS)[:, cols], window)
            per.append(descriptors(w, floor_m) if w.shape[0] else np.zeros((0, size)))
        ref = np.concatenate(per)
        loo = []
        for i, d in enumerate(per):
            others = np.concatenate([p for j, p in enumerate(per) if j != i] or [np.zeros((0, size))])
            if d.shape[0] and others.shape[0]:
                loo.append(nearest_distance(d, others))
        q_loro = q_none = None
        if loo and ref.shape[0]:
            q_loro = float(np.quantile(np.concatenate(loo), quantile))
            thr[c] = factor * q_loro
            nw = [full_windows(b[:, cols], window) for b in none_flat]
            nw = [w for w in nw if w.shape[0]]
            none_d = (nearest_distance(descriptors(np.concatenate(nw), floor_m), ref) if nw else np.zeros(0))
            if nw:
                q_none = float(np.quantile(none_d, none_quantile))
                thr[c] = max(thr[c], q_none)
            gated[c] = bool(np.isfinite(thr[c]))
            thr[c] = thr[c] if gated[c] else 0.0
            # An enrolled performer's own windows of this cycle join the references (after the
            # gate's threshold is set from the designer's variation).
            more = [full_windows(np.asarray(b, dtype=np.float64).reshape(-1, 3 * NUM_JOINTS)[:, cols], window)
                    for b in (extra[c] if extra is not None else ())]
            more = [w for w in more if w.shape[0]]
            if more:
                ref = np.concatenate([ref, descriptors(np.concatenate(more), floor_m)])
            if rescue_quantile is not None and gated[c]:
                # Not this cycle: the none takes and the other cycles' repetitions (the
                # designer's and an enrolled performer's), seen on this class's joints, against
                # every reference the rescue will compare with: with a performer's windows
                # among the references, the designer's none motion lies nearer them too.
                ow = [full_windows(np.asarray(r, dtype=np.float64).reshape(-1, 3 * NUM_JOINTS)[:, cols], window)
                      for c2, rs in enumerate(reps_by_class) if c2 != c
                      for r in [*rs, *(extra[c2] if extra is not None else ())]]
                ow = [w for w in ow if w.shape[0]]
                if more and nw:
                    none_d = nearest_distance(descriptors(np.concatenate(nw), floor_m), ref)
                neg = np.concatenate([none_d] + ([nearest_distance(descriptors(np.concatenate(ow), floor_m), ref)]
                                                 if ow else []))
                if neg.size:
                    rescue[c] = float(np.quantile(neg, rescue_quantile))
                own = np.concatenate([window_rms(full_windows(r.reshape(-1, 3 * NUM_JOINTS)[:, cols], window))
                                      for r in reps])
                rescue_rms[c] = float(rescue_motion) * float(np.quantile(own, 0.05)) if own.size else 0.0
                if rest is not None:
                    rescue_rms[c] = max(rescue_rms[c], float(rescue_noise) * rest_jitter(rest, cols, window))
        refs.append(ref if gated[c] else np.zeros((0, size)))
        info["loro_quantile"].append(None if q_loro is None else round(q_loro, 4))
        info["none_quantile"].append(None if q_none is None else round(q_none, 4))
        info["reference_windows"].append(int(ref.shape[0]) if gated[c] else 0)
    info["threshold"] = [round(float(t), 4) if g else None for t, g in zip(thr, gated)]
    info["joints"] = [np.flatnonzero(j).tolist() for j in joints]
    if rescue_quantile is None:
        return TemplateGate(joints, refs, thr, gated, window, floor_m), info
    info["rescue_threshold"] = [round(float(t), 4) if t > 0 else None for t in rescue]
    info["rescue_rms_m"] = [round(float(r), 4) for r in rescue_rms]
    return (TemplateGate(joints, refs, thr, gated, window, floor_m, rescue=rescue, rescue_rms=rescue_rms,
                         rescue_noise=rescue_noise), info)
