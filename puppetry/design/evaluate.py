"""Evaluating a motion classifier on labelled performances (paper section 6, Table 5).

**Labels** are segments ``(start_s, end_s, label)``: frame ``i`` (time ``i / fps`` from the
take's start) belongs to the first segment with ``start_s <= t < end_s``. ``label`` is a cycle
class name, ``"none"`` (or an empty label) for the None class, or ``"ignore"`` for frames to
leave out of every figure (e.g. an ambiguous transition). Frames outside every segment count as
None. :func:`load_labels` reads them from

- a CSV file with the header ``start_s,end_s,label`` (one segment a row; ``#`` comments and
  blank lines skipped), or
- a TOML file (``.toml``) with an array of tables::

      [[segment]]
      start_s = 0.0
      end_s = 3.0
      label = "none"

**Figures** (:class:`Evaluation`):

- confusion tables like the paper's Table 5: rows = true class, columns = predicted, in % of
  the row's frames; one for the raw per-frame SVM decision and one per queue rule for the
  queue-filtered active class (:mod:`puppetry.classify.queues`; no active class = None);
- frame accuracy (all scored frames) and class accuracy (mean of the table's diagonal, the
  paper's 86.7 % is this mean over its 3 classes + None);
- per cycle class, onset latency (segment start until the active class first equals the
  segment's class, within the segment; a segment where it never does is *missed*) and offset
  latency (segment end until the active class first differs from it; 0 if it already did;
  censored, i.e. left out, if it never does before the take ends).

``settle_s`` leaves the first seconds of every segment out of the confusion tables (not of the
latencies): the transition frames whose window features still see the previous segment.
"""

from __future__ import annotations

import csv
import json
import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from puppetry.classify.queues import CycleQueues
from puppetry.design.classifier import NONE, NONE_LABEL, MotionClassifier
from puppetry.human import INDEX

IntArray = NDArray[np.int64]
FloatArray = NDArray[np.float64]
Segment = tuple[float, float, str]

IGNORE_LABEL = "ignore"
#: Frame label of ignored frames.
IGNORE = -2


def load_labels(path: str | Path) -> list[Segment]:
    """Segments ``(start_s, end_s, label)`` from a CSV or TOML file (module docstring)."""
    p = Path(path)
    out: list[Segment] = []
    if p.suffix.lower() == ".toml":
        doc = tomllib.loads(p.read_text())
        for i, seg in enumerate(doc.get("segment", [])):
            try:
                out.append((float(seg["start_s"]), float(seg["end_s"]), str(seg.get("label", ""))))
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(f"{p}: segment {i}: needs start_s, end_s, label") from exc
    else:
        lines = [ln for ln in p.read_text().splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
        reader = csv.DictReader(lines)
        if reader.fieldnames is None or not {"start_s", "end_s", "label"} <= {
            f.strip() for f in reader.fieldnames
        }:
            raise ValueError(f"{p}: expected the header start_s,end_s,label")
        for i, row in enumerate(reader, start=2):
            row = {k.strip(): (v or "").strip() for k, v in row.items() if k is not None}
            try:
                out.append((float(row["start_s"]), float(row["end_s"]), row["label"]))
            except ValueError as exc:
                raise ValueError(f"{p}: row {i}: bad number") from exc
    for a, b, _ in out:
        if not (math.isfinite(a) and math.isfinite(b) and b > a):
            raise ValueError(f"{p}: segment ({a}, {b}) must have end_s > start_s")
    return out


def frame_labels(
    segments: Sequence[Segment], n_frames: int, fps: float, classes: Sequence[str]
) -> IntArray:
    """Per-frame class index (T,): 0..K-1, -1 None, -2 ignore (see the module docstring)."""
    out = np.full(n_frames, NONE, dtype=np.int64)
    done = np.zeros(n_frames, dtype=bool)
    t = np.arange(n_frames) / fps
    index = {name: i for i, name in enumerate(classes)}
    for a, b, label in segments:
        lab = label.strip()
        if lab in ("", NONE_LABEL):
            v = NONE
        elif lab == IGNORE_LABEL:
            v = IGNORE
        elif lab in index:
            v = index[lab]
        else:
            raise ValueError(f"label {label!r} is not a class of the classifier ({list(classes)})")
        sel = (t >= a) & (t < b) & ~done
        out[sel] = v
        done |= sel
    return out


def segment_frames(segments: Sequence[Segment], fps: float) -> list[tuple[int, int, str]]:
    """Segments as frame ranges [start, stop) with the frame rule of :func:`frame_labels`."""
    return [(math.ceil(a * fps - 1e-9), math.ceil(b * fps - 1e-9), lab) for a, b, lab in segments]


def concat_segments(
    parts: Sequence[tuple[FloatArray, str]], fps: float
) -> tuple[FloatArray, list[Segment]]:
    """Takes (T_i, 15, 3) one after another, with one labelled segment per take."""
    pos = []
    segs: list[Segment] = []
    start = 0
    for p, label in parts:
        p = np.asarray(p, dtype=np.float64)
        pos.append(p)
        segs.append((start / fps, (start + p.shape[0]) / fps, label))
        start += p.shape[0]
    return np.concatenate(pos, axis=0), segs


def onset_offset_latencies(
    active: IntArray, segments: Sequence[Segment], fps: float, classes: Sequence[str]
) -> dict[str, dict[str, list[float]]]:
    """Per cycle class: onset and offset latencies (s) of its segments, and missed/censored counts.

    Returns ``{class: {"onset_s": [...], "offset_s": [...], "missed": [n], "censored": [n]}}``.
    """
    act = np.asarray(active, dtype=np.int64)
    n = act.shape[0]
    out: dict[str, dict[str, list[float]]] = {
        c: {"onset_s": [], "offset_s": [], "missed": [0.0], "censored": [0.0]} for c in classes
    }
    index = {name: i for i, name in enumerate(classes)}
    for a, b, label in segment_frames(segments, fps):
        if label not in index:
            continue
        c = index[label]
        a, b = max(0, min(a, n)), max(0, min(b, n))
        if b <= a:
            continue
        hit = np.flatnonzero(act[a:b] == c)
        rec = out[label]
        if hit.size == 0:
            rec["missed"][0] += 1
        else:
            rec["onset_s"].append(float(hit[0]) / fps)
        if act[b - 1] != c:
            rec["offset_s"].append(0.0)
            continue
        off = np.flatnonzero(act[b:] != c)
        if off.size == 0:
            rec["censored"][0] += 1
        else:
            rec["offset_s"].append(float(off[0]) / fps)
    return out


def _confusion(true: IntArray, pred: IntArray, k: int, scored: NDArray[np.bool_]) -> IntArray:
    """Counts (K+1, K+1): row/column 0..K-1 = cycle classes, K = None."""
    m = np.zeros((k + 1, k + 1), dtype=np.int64)
    t = np.where(true == NONE, k, true)[scored]
    p = np.where(pred == NONE, k, pred)[scored]
    np.add.at(m, (t, p), 1)
    return m


@dataclass
class Evaluation:
    """Confusion counts and latencies of one or more labelled performances.

    ``counts[name]`` is (K+1, K+1) frame counts, rows = true, columns = predicted, index K =
    None; ``name`` is ``"raw"`` or a queue rule. ``latency[rule][class]`` as returned by
    :func:`onset_offset_latencies`.
    """

    classes: list[str]
    counts: dict[str, IntArray]
    latency: dict[str, dict[str, dict[str, list[float]]]]
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def labels(self) -> list[str]:
        return [*self.classes, NONE_LABEL]

    def table_pct(self, name: str = "raw") -> FloatArray:
        """Row-normalised confusion in % (NaN rows without frames)."""
        m = self.counts[name].astype(np.float64)
        rows = m.sum(axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(rows > 0, 100.0 * m / rows, np.nan)

    def frame_accuracy(self, name: str = "raw") -> float:
        """% of all scored frames classified right."""
        m = self.counts[name]
        total = int(m.sum())
        return 100.0 * float(np.trace(m)) / total if total else math.nan

    def class_accuracy(self, name: str = "raw") -> float:
        """Mean of the diagonal of :meth:`table_pct` over classes with frames (paper's figure)."""
        d = np.diag(self.table_pct(name))
        d = d[np.isfinite(d)]
        return float(d.mean()) if d.size else math.nan

    def latency_summary(self, rule: str) -> dict[str, dict[str, float]]:
        """Per class: mean/max onset and offset latency (s), missed and censored segments."""
        out: dict[str, dict[str, float]] = {}
        for c, rec in self.latency.get(rule, {}).items():
            on, off = rec["onset_s"], rec["offset_s"]
            out[c] = {
                "onset_mean_s": float(np.mean(on)) if on else math.nan,
                "onset_max_s": float(np.max(on)) if on else math.nan,
                "offset_mean_s": float(np.mean(off)) if off else math.nan,
                "offset_max_s": float(np.max(off)) if off else math.nan,
                "segments": float(len(on) + rec["missed"][0]),
                "missed": float(rec["missed"][0]),
                "censored": float(rec["censored"][0]),
            }
        return out

    def mean_latency(self, rule: str) -> tuple[float, float]:
        """Mean onset and offset latency (s) over every segment of every class."""
        on = [v for rec in self.latency.get(rule, {}).values() for v in rec["onset_s"]]
        off = [v for rec in self.latency.get(rule, {}).values() for v in rec["offset_s"]]
        return (float(np.mean(on)) if on else math.nan, float(np.mean(off)) if off else math.nan)

    def merged(self, other: Evaluation) -> Evaluation:
        """Pool the frames and segments of two evaluations of the same classes."""
        if other.classes != self.classes:
            raise ValueError("cannot merge evaluations of different classes")
        counts = {k: self.counts[k] + other.counts[k] for k in self.counts}
        lat: dict[str, dict[str, dict[str, list[float]]]] = {}
        for rule in self.latency:
            lat[rule] = {}
            for c in self.classes:
                a, b = self.latency[rule][c], other.latency[rule][c]
                lat[rule][c] = {
                    "onset_s": a["onset_s"] + b["onset_s"],
                    "offset_s": a["offset_s"] + b["offset_s"],
                    "missed": [a["missed"][0] + b["missed"][0]],
                    "censored": [a["censored"][0] + b["censored"][0]],
                }
        return Evaluation(list(self.classes), counts, lat, dict(self.meta))

    def format_text(self) -> str:
        """Tables like the paper's Table 5 plus accuracies and latencies, as plain text."""
        labels = self.labels
        w = max(8, *(len(s) for s in labels)) + 1
        lines: list[str] = []
        for name in self.counts:
            title = "raw SVM decision" if name == "raw" else f"queue rule {name!r} (active class)"
            lines.append(
                f"{title}: frame accuracy {self.frame_accuracy(name):.1f} %, "
                f"class accuracy {self.class_accuracy(name):.1f} %"
            )
            lines.append("true \\ predicted".ljust(w + 8) + "".join(s.rjust(w) for s in labels))
            pct = self.table_pct(name)
            for i, lab in enumerate(labels):
                n = int(self.counts[name][i].sum())
                cells = "".join(
                    ("-" if not np.isfinite(v) else f"{v:.1f}").rjust(w) for v in pct[i]
                )
                lines.append(f"{lab} ({n})".ljust(w + 8) + cells)
            lines.append("")
        for rule in self.latency:
            lines.append(f"latency, queue rule {rule!r} (s): onset mean/max, offset mean/max")
            for c, s in self.latency_summary(rule).items():
                lines.append(
                    f"  {c.ljust(w)} onset {s['onset_mean_s']:.2f}/{s['onset_max_s']:.2f}"
                    f"  offset {s['offset_mean_s']:.2f}/{s['offset_max_s']:.2f}"
                    f"  segments {s['segments']:.0f} missed {s['missed']:.0f}"
                    f" censored {s['censored']:.0f}"
                )
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary: tables in %, counts, accuracies, latencies."""

        def clean(v: float) -> float | None:
            return None if not math.isfinite(v) else round(float(v), 4)

        return {
            "classes": self.labels,
            "tables_pct": {
                k: [[clean(v) for v in row] for row in self.table_pct(k)] for k in self.counts
            },
            "counts": {k: v.tolist() for k, v in self.counts.items()},
            "frame_accuracy_pct": {k: clean(self.frame_accuracy(k)) for k in self.counts},
            "class_accuracy_pct": {k: clean(self.class_accuracy(k)) for k in self.counts},
            "latency": {
                r: {c: {k: clean(v) for k, v in s.items()} for c, s in self.latency_summary(r).items()}
                for r in self.latency
            },
            "meta": self.meta,
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)


def evaluate(
    classifier: MotionClassifier,
    positions: FloatArray,
    labels: Sequence[Segment],
    fps: float | None = None,
    rules: Sequence[str] = ("paper", "fast"),
    settle_s: float = 0.0,
    decisions: IntArray | None = None,
) -> Evaluation:
    """Score ``classifier`` on one labelled performance (T, 15, 3) (module docstring).

    The classifier is used as calibrated (call :meth:`MotionClassifier.calibrate` with the
    performer's rest take first for the robust recipe); ``decisions`` may pass precomputed
    per-frame decisions (e.g. from the online path) instead of running the classifier.
    """
    rate = float(classifier.settings.fps if fps is None else fps)
    pos = np.asarray(positions, dtype=np.float64)
    dec = classifier.predict(pos) if decisions is None else np.asarray(decisions, dtype=np.int64)
    return score_decisions(classifier.classes, dec, labels, rate, rules, settle_s)


def score_decisions(
    classes: Sequence[str],
    decisions: IntArray,
    labels: Sequence[Segment],
    fps: float,
    rules: Sequence[str] = ("paper", "fast"),
    settle_s: float = 0.0,
) -> Evaluation:
    """Score per-frame decisions (T,) (index into the cycle ``classes``, -1 None) of any classifier
    against a labelled performance, as :func:`evaluate` does."""
    rate = float(fps)
    dec = np.asarray(decisions, dtype=np.int64)
    n = dec.shape[0]
    true = frame_labels(labels, n, rate, classes)
    scored = true != IGNORE
    settle = round(settle_s * rate)
    if settle > 0:
        for a, _, _ in segment_frames(labels, rate):
            scored[max(0, a) : max(0, a + settle)] = False
    k = len(classes)  # the cycle classes (None is -1)
    counts = {"raw": _confusion(true, dec, k, scored)}
    latency: dict[str, dict[str, dict[str, list[float]]]] = {}
    for rule in rules:
        q = CycleQueues(k, rate, rule=rule)
        active, _ = q.run(dec)
        counts[rule] = _confusion(true, active, k, scored)
        latency[rule] = onset_offset_latencies(active, labels, rate, classes)
    return Evaluation(list(classes), counts, latency, {"frames": int(n), "fps": rate})


# -- synthetic sessions ---------------------------------------------------------------------------


@dataclass
class Session:
    """A synthetic labelled performance: positions, segments, and the performer's rest take."""

    positions: FloatArray
    segments: list[Segment]
    rest: FloatArray
    fps: float
    info: dict[str, Any]


def _turned_about_spot(positions: FloatArray, yaw_deg: float, distance_m: float) -> FloatArray:
    """Positions (..., 3) turned by ``yaw_deg`` about the performer's spot (0, 0, distance).

    Rest and free-motion takes have no yaw parameter of their own (cycle takes do): this puts
    them at the same heading as the user's cycle takes.
    """
    c, s = np.cos(np.deg2rad(yaw_deg)), np.sin(np.deg2rad(yaw_deg))
    rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    centre = np.array([0.0, 0.0, distance_m])
    return (positions - centre) @ rot.T + centre  # type: ignore[no-any-return]


def naive_session(
    creature: Any,
    body_name: str,
    rng: np.random.Generator,
    cycle_s: float = 5.0,
    rest_s: float = 3.0,
    free_s: float = 5.0,
    tempo: tuple[float, float] = (0.7, 1.4),
    amplitude: tuple[float, float] = (0.7, 1.3),
    yaw_deg: float = 30.0,
    distance_m: tuple[float, float] = (2.0, 3.5),
    calibration_s: float = 2.0,
) -> Session:
    """A naive user's session: [rest, cycle A, free, cycle B, rest, cycle C, free, ...].

    One body (a :data:`puppetry.synth.body.PRESETS` name), one spot (distance uniform in
    ``distance_m``, yaw uniform in +-``yaw_deg``) for the whole session; per cycle segment a
    tempo and an amplitude drawn uniformly from the ranges; full sensor noise throughout. Rest
    and free-motion segments are labelled None. ``rest`` is a separate rest take of the same
    user at the same spot (the paper's rest-pose tuning capture).
    """
    from puppetry.synth import free_motion_take, naive_user_take, preset, rest_take

    body = preset(body_name)
    dist = float(rng.uniform(*distance_m))
    yaw = float(rng.uniform(-yaw_deg, yaw_deg))
    cycles = [c.name for c in creature.cycles]
    fps = float(creature.cycles[0].fps)
    order = list(rng.permutation(cycles))
    parts: list[tuple[FloatArray, str]] = []
    params: list[dict[str, float | str]] = []

    def turned(p: FloatArray) -> FloatArray:
        return _turned_about_spot(p, yaw, dist)

    for i, name in enumerate(order):
        between = rest_take if i % 2 == 0 else free_motion_take
        seconds = rest_s if i % 2 == 0 else free_s
        parts.append((turned(between(body, seconds, rng, fps=fps, distance_m=dist).positions),
                      NONE_LABEL))
        tmp, amp = float(rng.uniform(*tempo)), float(rng.uniform(*amplitude))
        take = naive_user_take(creature, name, body, rng, tempo=tmp, amplitude=amp,
                               seconds=cycle_s, distance_m=dist, yaw_deg=yaw)
        parts.append((take.positions, name))
        params.append({"cycle": name, "tempo": round(tmp, 3), "amplitude": round(amp, 3)})
    parts.append((turned(free_motion_take(body, free_s, rng, fps=fps, distance_m=dist).positions),
                  NONE_LABEL))
    pos, segs = concat_segments(parts, fps)
    rest = turned(rest_take(body, calibration_s, rng, fps=fps, distance_m=dist).positions)
    return Session(pos, segs, rest, fps, {"body": body_name, "distance_m": round(dist, 3),
                                          "yaw_deg": round(yaw, 2), "cycles": params})


def table5_takes(
    creature: Any,
    body_name: str,
    rng: np.random.Generator,
    seconds: float = 5.0,
    tempo: tuple[float, float] = (0.7, 1.4),
    amplitude: tuple[float, float] = (0.7, 1.3),
    yaw_deg: float = 30.0,
    distance_m: tuple[float, float] = (2.0, 3.5),
    calibration_s: float = 2.0,
) -> list[Session]:
    """A naive user's takes in the protocol of the paper's Table 5: one take per class.

    The paper's users "performed 5 seconds (150 frames) of motion for three complex cyclical
    animations and the None state", each on its own and scored per frame; so here every cycle
    is its own ``seconds`` take and the None state is a take of free motion (gestures, weight
    shifts, turns, walking in place: harder than standing still, which is what rest-pose data
    covers). Body, spot, tempo and amplitude ranges and sensor noise are those of
    :func:`naive_session`; each take is scored from its first frame (the classifier starts
    afresh, so its window warm-up counts against it). Every session carries the same rest take
    (the user's calibration at that spot).
    """
    from puppetry.synth import free_motion_take, naive_user_take, preset, rest_take

    body = preset(body_name)
    dist = float(rng.uniform(*distance_m))
    yaw = float(rng.uniform(-yaw_deg, yaw_deg))
    fps = float(creature.cycles[0].fps)

    def turned(p: FloatArray) -> FloatArray:
        return _turned_about_spot(p, yaw, dist)

    rest = turned(rest_take(body, calibration_s, rng, fps=fps, distance_m=dist).positions)
    info = {"body": body_name, "distance_m": round(dist, 3), "yaw_deg": round(yaw, 2)}
    out: list[Session] = []
    for clip in creature.cycles:
        tmp, amp = float(rng.uniform(*tempo)), float(rng.uniform(*amplitude))
        take = naive_user_take(creature, clip.name, body, rng, tempo=tmp, amplitude=amp,
                               seconds=seconds, distance_m=dist, yaw_deg=yaw)
        pos, segs = concat_segments([(take.positions, clip.name)], fps)
        out.append(Session(pos, segs, rest, fps, {**info, "cycle": clip.name,
                                                  "tempo": round(tmp, 3),
                                                  "amplitude": round(amp, 3)}))
    free = turned(free_motion_take(body, seconds, rng, fps=fps, distance_m=dist).positions)
    pos, segs = concat_segments([(free, NONE_LABEL)], fps)
    out.append(Session(pos, segs, rest, fps, {**info, "cycle": NONE_LABEL}))
    return out


def locomotion_segments(
    positions: FloatArray,
    fps: float,
    label: str,
    speed_mps: float = 0.15,
    smooth_s: float = 1.0,
    margin_s: float = 0.5,
) -> list[Segment]:
    """Label a recorded take by where its performer travels: ``label`` while walking, else None.

    For real mocap of locomotion (e.g. CMU subject 131: start, walk, stop), the ground truth of
    "walking" comes from the global trajectory, which the classifier never sees (it works in
    root coordinates): the torso's horizontal speed, averaged over ``smooth_s``, above
    ``speed_mps``. ``margin_s`` either side of every change is labelled ``"ignore"`` (starting
    and stopping are neither).
    """
    from scipy.ndimage import uniform_filter1d

    p = np.asarray(positions, dtype=np.float64)
    torso = p[:, INDEX["torso"]][:, [0, 2]]
    n = p.shape[0]
    speed = np.zeros(n)
    if n > 1:
        speed[1:] = np.linalg.norm(np.diff(torso, axis=0), axis=1) * fps
        speed[0] = speed[1]
    speed = uniform_filter1d(np.nan_to_num(speed), max(1, round(smooth_s * fps)))
    moving = speed > speed_mps
    segs: list[Segment] = []
    start = 0
    for i in range(1, n + 1):
        if i == n or moving[i] != moving[start]:
            segs.append((start / fps, i / fps, label if moving[start] else NONE_LABEL))
            start = i
    margin = margin_s
    out: list[Segment] = [
        (max(0.0, b - margin), b + margin, IGNORE_LABEL) for _, b, _ in segs[:-1]
    ]
    return out + segs  # the ignore windows come first, so they win (first segment matches)
