"""Real people as the acceptance test of recognition: UTD-MHAD and HDM05, leave-one-person-out.

The synthetic naive users come from the project's own generator; they are a development aid,
not a stand-in for people. This module turns two real multi-person data sets into the paper's
Table 5 protocol, with one real person as the designer and the others as naive users:

- **Designer** (every person once): one cycle take per class, their repetitions of the cycle
  action joined, each cropped to its *core* (:func:`core_span`: the motion, less the raise
  into it and the lowering out of it, as a designer crops a mimic take); a rest take (their
  standing frames: the first :data:`REST_S` of every clip that starts standing); free-motion
  takes (``mimics = "none"``): all repetitions of a few other actions fixed per set
  (:attr:`CycleSet.designer_none`), never chosen by looking at the users' scores.
- **Naive user** (every other person): one session that joins their clips of every action in a
  shuffled order (seeded per user). A cycle clip is labelled with its class over its core,
  ``ignore`` over the raise and lowering (:data:`MARGIN_S` at each end of the motion) and
  ``none`` where the person stands; every other action is ``none`` throughout. The user is
  calibrated on their own standing frames, as ``puppet design evaluate --rest`` does.
- **Scores** (:func:`run_lopo`): the Table 5 matrix and mean per-class accuracy (raw decision
  and per queue rule), false triggers (% of a none frame given a cycle) on the other actions
  and on idle standing (ReActIdle), onset/offset latency, and the designer's own held-out
  repetitions (leave one repetition out, :func:`run_designer_self`).

Decisions, fixed before any score was looked at: the motion of a clip starts at the first and
ends after the last frame whose fastest joint (root coordinates) moves faster than
:data:`MOTION_SPEED` (0.5 m/s); frames that follow a label change by less than ``settle_s``
(0.4 s: the classifier's windows still hold the previous motion) are not scored.

Data (``../shared/data``; research use, cite the papers, never shipped in the package):
UTD-MHAD (Chen, Jafari, Kehtarnavaz, ICIP 2015; Kinect v1 CSV, 30 Hz, 8 people x 27 actions x
4 repetitions) and HDM05 (Mueller et al., Universitaet Bonn CG-2007-2; ASF/AMC, 120 Hz, 5
actors), resampled to :data:`FPS`.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from puppetry.design.classifier import NONE, ClassifierConfig, MotionClassifier, train_classifier
from puppetry.design.evaluate import Evaluation, Segment, evaluate
from puppetry.design.operating_point import at_biases
from puppetry.features.kinematics import to_root

FloatArray = NDArray[np.float64]

#: The classifier's rate for every data set (UTD-MHAD's own; HDM05 is resampled from 120 Hz).
FPS = 30.0
#: A joint faster than this (m/s, root coordinates) means the person is moving.
MOTION_SPEED = 0.5
#: Raise into / lowering out of a cycle's motion: not scored, not trained on (seconds).
MARGIN_S = 0.4
#: Standing frames taken from the start of each clip for the rest take (seconds).
REST_S = 0.2
#: Frames after a label change that are not scored (seconds).
SETTLE_S = 0.4
#: Repetition folds of the designer's own held-out test: a clip's fold is its rank among the
#: person's clips of that action, modulo this (UTD-MHAD: the repetition t1..t4 itself).
REP_FOLDS = 4


@dataclass(frozen=True)
class Clip:
    """One repetition of one action by one person, at :data:`FPS`."""

    person: str
    action: str
    rep: int
    positions: FloatArray
    #: The clip starts with the person standing (their rest take may use its first frames).
    starts_standing: bool = True


@dataclass(frozen=True)
class Dataset:
    """Clips of several people."""

    name: str
    clips: tuple[Clip, ...]

    @property
    def people(self) -> list[str]:
        return sorted({c.person for c in self.clips}, key=_natural)

    def of(self, person: str, action: str | None = None) -> list[Clip]:
        """The person's clips (of one action), in repetition order."""
        out = [c for c in self.clips if c.person == person and (action is None or c.action == action)]
        return sorted(out, key=lambda c: (c.action, c.rep))


@dataclass(frozen=True)
class CycleSet:
    """Which actions of a data set are cycles (action -> class) and the designer's none takes."""

    name: str
    dataset: str
    cycles: Mapping[str, str]
    designer_none: tuple[str, ...]
    #: The creature whose cycles the classes stand for, and class -> that creature's cycle.
    creature: str = ""
    cycle_of: Mapping[str, str] = field(default_factory=dict)
    #: Raise into / lowering out of the motion at each end of a clip (not scored, not trained).
    margin_s: float = MARGIN_S
    #: A user's repetitions of one action play back to back as one block (clips cut from one
    #: continuous take, HDM05) rather than one clip at a time (UTD-MHAD: each repetition
    #: starts and ends standing).
    join_reps: bool = False
    #: Actions whose first frames make the rest take (empty: every clip that starts standing).
    rest_actions: tuple[str, ...] = ()

    @property
    def classes(self) -> list[str]:
        return list(self.cycles.values())


UTD_ACTIONS: dict[int, str] = {
    1: "swipe_left", 2: "swipe_right", 3: "wave", 4: "clap", 5: "throw", 6: "arm_cross",
    7: "basketball_shoot", 8: "draw_x", 9: "draw_circle_cw", 10: "draw_circle_ccw",
    11: "draw_triangle", 12: "bowling", 13: "boxing", 14: "baseball_swing", 15: "tennis_swing",
    16: "arm_curl", 17: "tennis_serve", 18: "push", 19: "knock", 20: "catch",
    21: "pickup_throw", 22: "jog", 23: "walk", 24: "sit_to_stand", 25: "stand_to_sit",
    26: "lunge", 27: "squat",
}

#: The cycle sets of the benchmark. The designer's none actions were fixed with the sets.
CYCLE_SETS: dict[str, CycleSet] = {
    "utd-arms": CycleSet(
        "utd-arms", "utd-mhad", {"wave": "wave", "clap": "clap", "arm_curl": "curl"},
        ("swipe_right", "arm_cross", "baseball_swing", "push", "lunge"),
        "mammoth", {"wave": "ear_flap", "clap": "trunk_swing", "curl": "walk"},
    ),
    "utd-legs": CycleSet(
        "utd-legs", "utd-mhad", {"jog": "jog", "walk": "walk", "boxing": "boxing"},
        ("swipe_right", "arm_cross", "baseball_swing", "push", "lunge"),
        "dinosaur", {"walk": "walk", "jog": "run", "boxing": "roar"},
    ),
    "hdm05": CycleSet(
        "hdm05", "hdm05",
        {"squat1Reps": "squat", "hopBothLegs1hops": "hop",
         "rotateArmsBothBackward1Reps": "rotate_arms", "jogLeftCircle4StepsRstart": "jog"},
        ("elbowToKnee1RepsLelbowStart", "kickLFront1Reps"),
        # Each HDM05 file is one repetition cut from a take of several, all motion: no margin;
        # a squat starts standing upright (the other clips start mid-motion).
        margin_s=0.0, join_reps=True, rest_actions=("squat1Reps",),
    ),
}


def _natural(s: str) -> tuple[Any, ...]:
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s))


def _observed(perf: Any) -> FloatArray:
    """A performance's positions (T, 15, 3), NaN where a joint is not observed (as the live
    path and ``puppet design evaluate`` see them)."""
    return np.where(perf.valid[..., None], perf.positions, np.nan).astype(np.float64)


def _wanted(value: Any, want: set[Any] | None) -> bool:
    return want is None or value in want


def _matching(folder: Path, pattern: str, name: str) -> Iterable[tuple[Path, tuple[str, ...]]]:
    """Files of ``folder`` matching the glob ``pattern`` whose stem matches the regex ``name``,
    with the regex's groups, in sorted order."""
    for path in sorted(folder.glob(pattern)):
        m = re.fullmatch(name, path.stem)
        if m is not None:
            yield path, m.groups()


def load_utd_mhad(root: str | Path, people: Iterable[int] | None = None,
                  actions: Iterable[int] | None = None) -> Dataset:
    """UTD-MHAD skeleton CSVs (``a<A>_s<S>_t<T>.csv``, Kinect SDK space) through the CSV importer."""
    from puppetry.importers.skeleton_csv import read_skeleton_csv

    base = Path(root)
    if not base.is_dir():
        raise FileNotFoundError(f"UTD-MHAD not found at {base} (see ../shared/data/utd-mhad/SOURCE.md)")
    want_p = set(people) if people is not None else None
    want_a = set(actions) if actions is not None else None
    clips = []
    for path, groups in _matching(base, "a*_s*_t*.csv", r"a(\d+)_s(\d+)_t(\d+)"):
        a, s, t = (int(g) for g in groups)
        if not (_wanted(s, want_p) and _wanted(a, want_a)):
            continue
        perf = read_skeleton_csv(path, mirror_x=True)
        pos = _observed(perf)
        # Sit to stand starts seated: its first frames are no rest pose.
        clips.append(Clip(f"s{s}", UTD_ACTIONS.get(a, f"a{a}"), t, pos, starts_standing=a != 24))
    if not clips:
        raise FileNotFoundError(f"no UTD-MHAD clip (a<A>_s<S>_t<T>.csv) in {base}")
    return Dataset("utd-mhad", tuple(clips))


#: HDM05 actions that do not start standing upright (no rest frames from them).
_HDM05_NOT_STANDING = ("lieDownFloor", "depositFloorR")


def load_hdm05(root: str | Path, people: Iterable[str] | None = None,
               actions: Iterable[str] | None = None) -> Dataset:
    """HDM05 ASF/AMC clips (``amc/HDM_<actor>_<class>_<nnn>_120.amc``) through the AMC importer,
    resampled from 120 Hz to :data:`FPS`."""
    from puppetry.importers.asf_amc import load_amc

    base = Path(root)
    amc_dir = base / "amc"
    if not amc_dir.is_dir():
        raise FileNotFoundError(f"HDM05 not found at {base} (see ../shared/data/hdm05/SOURCE.md)")
    want_p = set(people) if people is not None else None
    want_a = set(actions) if actions is not None else None
    clips = []
    for path, (who, act, nnn) in _matching(amc_dir, "HDM_*_*_*_120.amc", r"HDM_([a-z]+)_(.+)_(\d+)_120"):
        num = int(nnn)
        if not (_wanted(who, want_p) and _wanted(act, want_a)):
            continue
        perf = load_amc(path, base / "asf" / f"HDM_{who}.asf", 120.0).resample(FPS)
        pos = _observed(perf)
        clips.append(Clip(who, act, num, pos, starts_standing=act not in _HDM05_NOT_STANDING))
    if not clips:
        raise FileNotFoundError(f"no HDM05 clip (HDM_<actor>_<class>_<nnn>_120.amc) in {amc_dir}")
    return Dataset("hdm05", tuple(clips))


def load_dataset(name: str, data_root: str | Path, **kw: Any) -> Dataset:
    """``utd-mhad`` or ``hdm05`` from ``data_root`` (the folder holding both)."""
    root = Path(data_root)
    if name == "utd-mhad":
        return load_utd_mhad(root / "utd-mhad", **kw)
    if name == "hdm05":
        return load_hdm05(root / "hdm05", **kw)
    raise ValueError(f"unknown data set {name!r}: utd-mhad or hdm05")


# -- spans and takes ---------------------------------------------------------------------------


def active_span(positions: FloatArray, fps: float = FPS) -> tuple[int, int]:
    """[start, stop) of a clip's motion: from the first to after the last frame whose fastest
    joint (root coordinates) moves faster than :data:`MOTION_SPEED`; (0, 0) if it never does."""
    r = to_root(np.nan_to_num(np.asarray(positions, dtype=np.float64)))
    if r.shape[0] < 2:
        return 0, 0
    speed = np.linalg.norm(np.diff(r, axis=0), axis=-1).max(axis=1) * fps
    on = np.flatnonzero(speed > MOTION_SPEED)
    if on.size == 0:
        return 0, 0
    return int(on[0]), int(on[-1]) + 2


def core_span(positions: FloatArray, fps: float = FPS, margin_s: float = MARGIN_S) -> tuple[int, int]:
    """The motion less ``margin_s`` at each end (possibly empty: start == stop)."""
    i, j = active_span(positions, fps)
    m = round(margin_s * fps)
    return i + m, max(i + m, j - m)


def standing_clips(ds: Dataset, person: str, actions: Sequence[str] = ()) -> list[Clip]:
    """The person's clips that start standing (of ``actions`` only, if given), in
    :meth:`Dataset.of` order: where their rest frames come from."""
    return [c for c in ds.of(person) if c.starts_standing and (not actions or c.action in actions)]


def rest_take(ds: Dataset, person: str, actions: Sequence[str] = ()) -> FloatArray:
    """The person's standing frames: the first :data:`REST_S` of every clip that starts
    standing (of ``actions`` only, if given)."""
    n = max(2, round(REST_S * FPS))
    parts = [c.positions[:n] for c in standing_clips(ds, person, actions)]
    if not parts:
        raise ValueError(f"{ds.name}: person {person} has no clip that starts standing")
    return np.concatenate(parts)


#: One performer's takes: (cycles, rest) or (cycles, rest, none takes): ``train_classifier``'s
#: ``performer_takes`` entries.
PerformerTakes = (tuple[dict[str, FloatArray], FloatArray]
                  | tuple[dict[str, FloatArray], FloatArray, list[FloatArray]])


@dataclass
class DesignerTakes:
    """What a designer gives the design phase: cycle takes, a rest take and none takes."""

    cycles: dict[str, FloatArray]
    rest: FloatArray
    none: list[FloatArray]
    #: Enrolment (optional): per performer, their short take of each cycle and their rest take
    #: (and, for a crew member, their none takes).
    performers: list[PerformerTakes] = field(default_factory=list)
    #: Per cycle: the frame counts of the repetition cores its take joins (the template gate's
    #: repetitions, ``train_classifier(cycle_repetitions=...)``).
    cycle_reps: dict[str, list[int]] = field(default_factory=dict)
    #: Per none take: the frame counts of the clips it joins (``none_repetitions``).
    none_reps: list[list[int]] = field(default_factory=list)


def _in_fold(ds: Dataset, person: str, action: str, fold: int | None, keep: bool) -> list[Clip]:
    clips = ds.of(person, action)
    if fold is None:
        return clips if not keep else []
    return [c for k, c in enumerate(clips) if (k % REP_FOLDS == fold) == keep]


def designer_takes(ds: Dataset, cset: CycleSet, person: str,
                   exclude_fold: int | None = None) -> DesignerTakes:
    """The designer's takes (module docstring); ``exclude_fold`` leaves one repetition fold
    (:data:`REP_FOLDS`) of every action out."""
    cycles = {}
    reps_of: dict[str, list[int]] = {}
    for action, cls in cset.cycles.items():
        reps = _in_fold(ds, person, action, exclude_fold, keep=False)
        cores = [c.positions[slice(*core_span(c.positions, FPS, cset.margin_s))] for c in reps]
        cores = [p for p in cores if p.shape[0] > 0]
        if not cores:
            raise ValueError(f"{ds.name}: designer {person} has no usable {action!r} repetition")
        cycles[cls] = np.concatenate(cores)
        reps_of[cls] = [int(p.shape[0]) for p in cores]
    none: list[FloatArray] = []
    none_reps: list[list[int]] = []
    for action in cset.designer_none:
        takes = [c.positions for c in _in_fold(ds, person, action, exclude_fold, keep=False)]
        if takes:
            none.append(np.concatenate(takes))
            none_reps.append([int(p.shape[0]) for p in takes])
    return DesignerTakes(cycles, rest_take(ds, person, cset.rest_actions), none, cycle_reps=reps_of,
                         none_reps=none_reps)


@dataclass
class UserSession:
    """A naive user's labelled session: positions, segments, rest take; per-frame kind."""

    positions: FloatArray
    segments: list[Segment]
    rest: FloatArray
    #: Per frame: the action of the clip it belongs to.
    actions: list[str]


def clip_segments(positions: FloatArray, start: int, cls: str | None, margin_s: float = MARGIN_S,
                  fps: float = FPS) -> list[Segment]:
    """Labels of one clip (T, 15, 3) placed at frame ``start`` (module docstring)."""
    n = positions.shape[0]
    if cls is None:
        return [(start / fps, (start + n) / fps, "none")]
    if margin_s <= 0:
        return [(start / fps, (start + n) / fps, cls)]
    i, j = active_span(positions, fps)
    a, b = core_span(positions, fps, margin_s)
    out: list[Segment] = []
    for lo, hi, lab in ((0, i, "none"), (i, a, "ignore"), (a, b, cls), (b, j, "ignore"), (j, n, "none")):
        if hi > lo:
            out.append(((start + lo) / fps, (start + hi) / fps, lab))
    return out


def user_session(ds: Dataset, cset: CycleSet, person: str, seed: int = 0,
                 clips: Sequence[Clip] | None = None) -> UserSession:
    """All of the person's clips (or ``clips``) in a shuffled order (seeded), labelled."""
    chosen = list(ds.of(person) if clips is None else clips)
    if cset.join_reps:
        by_action: dict[str, list[FloatArray]] = {}
        for c in chosen:
            by_action.setdefault(c.action, []).append(c.positions)
        blocks = [(a, np.concatenate(ps)) for a, ps in by_action.items()]
    else:
        blocks = [(c.action, c.positions) for c in chosen]
    rng = np.random.default_rng([seed, *(ord(ch) for ch in person)])
    order = rng.permutation(len(blocks))
    pos, segs, acts = [], [], []
    start = 0
    for k in order:
        action, p = blocks[int(k)]
        segs += clip_segments(p, start, cset.cycles.get(action), cset.margin_s)
        pos.append(p)
        acts += [action] * p.shape[0]
        start += p.shape[0]
    return UserSession(np.concatenate(pos), segs, rest_take(ds, person, cset.rest_actions), acts)


# -- training and scoring -----------------------------------------------------------------------

Trainer = Callable[[DesignerTakes], MotionClassifier]


def default_trainer(config: ClassifierConfig | None = None, seed: int = 0) -> Trainer:
    """The design phase's classifier step (:func:`train_classifier`) as ``puppet design fit``
    calls it: cycle takes, rest take, none takes, the recipe, one seed."""

    def train(t: DesignerTakes) -> MotionClassifier:
        return train_classifier(t.cycles, t.rest, FPS, config, np.random.default_rng(seed),
                                none_takes=t.none or None, performer_takes=t.performers or None,
                                cycle_repetitions=t.cycle_reps or None,
                                none_repetitions=t.none_reps or None)

    return train


@dataclass
class LopoResult:
    """Leave-one-person-out scores of one cycle set."""

    cycle_set: str
    per_designer: dict[str, Evaluation]
    #: Per designer: [none frames of other actions given a cycle, none frames of other actions].
    false_other: dict[str, list[int]]
    #: Per designer: [idle frames given a cycle, idle frames] (empty when no idle data given).
    false_idle: dict[str, list[int]]
    train_s: list[float]
    #: Per designer: as ``false_other``, for the coupling the fast queue rule makes active.
    false_other_fast: dict[str, list[int]] = field(default_factory=dict)
    #: Pooled over designers and users, per other action: [its none frames given a cycle,
    #: its none frames] (which actions the false triggers come from).
    false_by_action: dict[str, list[int]] = field(default_factory=dict)
    #: Per none_bias of ``run_lopo(biases=...)``, pooled: the raw evaluation and [none frames of
    #: other actions given a cycle, none frames of other actions] (the operating curve).
    sweep: dict[float, tuple[Evaluation, list[int]]] = field(default_factory=dict)

    def pooled(self) -> Evaluation:
        evs = list(self.per_designer.values())
        out = evs[0]
        for e in evs[1:]:
            out = out.merged(e)
        return out

    @staticmethod
    def _pct(v: Iterable[list[int]]) -> float:
        a = np.array(list(v), dtype=np.float64).reshape(-1, 2).sum(axis=0)
        return float(100.0 * a[0] / a[1]) if a[1] > 0 else math.nan

    def false_trigger_pct(self) -> tuple[float, float]:
        """Pooled false triggers (%) of the raw decision: on the other actions, on idle standing."""
        return self._pct(self.false_other.values()), self._pct(self.false_idle.values())

    def summary(self, rules: Sequence[str] = ("paper", "fast")) -> dict[str, Any]:
        """JSON-ready figures: per designer and pooled."""
        def one(ev: Evaluation, fo: list[list[int]], fi: list[list[int]],
                ff: list[list[int]]) -> dict[str, Any]:
            d: dict[str, Any] = {
                "class_accuracy_raw": round(ev.class_accuracy("raw"), 2),
                "per_class_raw": dict(zip(ev.labels, [round(float(x), 2) for x in np.diag(ev.table_pct("raw"))])),
                "table_raw_pct": np.round(ev.table_pct("raw"), 1).tolist(),
                "labels": ev.labels,
                "false_trigger_other_pct": round(self._pct(fo), 2),
                "false_trigger_other_fast_pct": round(self._pct(ff), 2) if ff else None,
                "false_trigger_idle_pct": round(self._pct(fi), 2) if fi else None,
            }
            for r in rules:
                d[f"class_accuracy_{r}"] = round(ev.class_accuracy(r), 2)
                on, off = ev.mean_latency(r)
                d[f"onset_s_{r}"] = None if math.isnan(on) else round(on, 3)
                d[f"offset_s_{r}"] = None if math.isnan(off) else round(off, 3)
            return d

        per = {p: one(ev, [self.false_other[p]], [self.false_idle[p]] if self.false_idle.get(p) else [],
                      [self.false_other_fast[p]] if p in self.false_other_fast else [])
               for p, ev in self.per_designer.items()}
        pooled = one(self.pooled(), list(self.false_other.values()),
                     [v for v in self.false_idle.values() if v], list(self.false_other_fast.values()))
        pooled["train_s_mean"] = round(float(np.mean(self.train_s)), 2)
        if self.false_by_action:
            pooled["false_trigger_by_action_pct"] = dict(sorted(
                ((a, round(100.0 * n / m, 1)) for a, (n, m) in self.false_by_action.items() if m),
                key=lambda kv: -kv[1]))
        if self.sweep:
            pooled["none_bias_sweep"] = [
                {"none_bias": b, "class_accuracy_raw": round(ev.class_accuracy("raw"), 2),
                 "per_class_raw": dict(zip(ev.labels, [round(float(x), 2) for x in np.diag(ev.table_pct("raw"))])),
                 "false_trigger_other_pct": round(self._pct([fo]), 2)}
                for b, (ev, fo) in sorted(self.sweep.items())]
        return {"cycle_set": self.cycle_set, "pooled": pooled, "per_designer": per}


def _false_counts(dec: NDArray[np.int64], true: NDArray[np.int64], mask: NDArray[np.bool_]) -> list[int]:
    sel = mask & (true == NONE)
    return [int(np.sum(dec[sel] != NONE)), int(np.sum(sel))]


def run_lopo(
    ds: Dataset,
    cset: CycleSet,
    trainer: Trainer | None = None,
    designers: Sequence[str] | None = None,
    users: Sequence[str] | None = None,
    idle: Sequence[tuple[FloatArray, FloatArray]] = (),
    settle_s: float = SETTLE_S,
    rules: Sequence[str] = ("paper", "fast"),
    progress: Callable[[str], None] | None = None,
    enrol: bool = False,
    enrol_sessions: bool | None = None,
    biases: Sequence[float] = (),
    false_actions: Collection[str] | None = None,
    crew: int = 0,
    crew_cycles: bool = True,
) -> LopoResult:
    """Every designer in turn, scored on every other user (module docstring).

    ``idle`` holds (positions, rest) pairs of idle standing people (false triggers on idle).
    ``enrol``: performer enrolment (:func:`enrolment_takes`): for every user the classifier is
    refitted with their first repetition of each cycle, which their session then leaves out.
    ``enrol_sessions`` (default: ``enrol``) leaves those repetitions out without enrolling: the
    zero-shot figures on the very sessions the enrolled ones are scored on.
    ``biases``: also score every session at each of these none_bias values (the classify
    service's dial, no refit), pooled in :attr:`LopoResult.sweep`: the operating curve.
    ``false_actions``: the actions whose frames count as "other actions" for the false
    triggers (default: every action that is not a cycle), e.g. only kinds no training take
    showed. ``crew``: the ``crew`` people after the designer (in :attr:`Dataset.people` order,
    wrapping) join the design as performers (:func:`crew_takes`) and are nobody's user.
    ``crew_cycles=False``: they give only their rest take and free motion (a background of
    other people who never did the cycles).
    """
    import time

    from puppetry.classify.queues import CycleQueues
    from puppetry.design.evaluate import frame_labels

    train = trainer or default_trainer()
    people = ds.people
    who = list(designers) if designers is not None else people
    per: dict[str, Evaluation] = {}
    f_other: dict[str, list[int]] = {}
    f_idle: dict[str, list[int]] = {}
    f_fast: dict[str, list[int]] = {}
    by_action: dict[str, list[int]] = {}
    sweep: dict[float, tuple[Evaluation, list[int]]] = {}
    train_s = []
    sessions: dict[str, UserSession] = {}
    if not 0 <= crew <= len(people) - 2:
        raise ValueError(f"run_lopo: crew must be 0..{len(people) - 2} ({ds.name} has {len(people)} people: "
                         f"a designer, the crew and at least one user), got {crew}")
    for d in who:
        takes = designer_takes(ds, cset, d)
        at = people.index(d)
        members = [people[(at + 1 + j) % len(people)] for j in range(crew)]
        if members:
            takes = dataclasses.replace(takes, performers=[crew_takes(ds, cset, p, crew_cycles) for p in members])
        t0 = time.perf_counter()
        clf = train(takes)
        train_s.append(time.perf_counter() - t0)
        merged: Evaluation | None = None
        fo = [0, 0]
        ff = [0, 0]
        for u in users if users is not None else people:
            if u == d or u in members:
                continue
            if u not in sessions:
                if enrol if enrol_sessions is None else enrol_sessions:
                    sessions[u] = user_session(ds, cset, u, clips=enrolment_rest(ds, cset, u))
                else:
                    sessions[u] = user_session(ds, cset, u)
            s = sessions[u]
            if enrol:
                t0 = time.perf_counter()
                clf = train(dataclasses.replace(
                    takes, performers=[*takes.performers, (enrolment_takes(ds, cset, u), s.rest)]))
                train_s.append(time.perf_counter() - t0)
            clf.calibrate(s.rest)
            # clf.predict(s.positions), its features kept for the operating curve's passes
            body = clf.features.body_coordinates(s.positions)
            feats = clf.features.features_of_body(body)
            dec = clf.decide(feats, seen=0, body=body)
            ev = evaluate(clf, s.positions, s.segments, fps=FPS, rules=rules, settle_s=settle_s,
                          decisions=dec)
            merged = ev if merged is None else merged.merged(ev)
            true = frame_labels(s.segments, s.positions.shape[0], FPS, clf.classes)
            other = np.array([a not in cset.cycles and (false_actions is None or a in false_actions)
                              for a in s.actions])
            c = _false_counts(dec, true, other)
            fo = [fo[0] + c[0], fo[1] + c[1]]
            acts = np.asarray(s.actions)
            for a in np.unique(acts[other]):
                n, m = _false_counts(dec, true, acts == a)
                tally = by_action.setdefault(str(a), [0, 0])
                tally[0] += n
                tally[1] += m
            active, _ = CycleQueues(clf.num_classes, FPS, rule="fast").run(dec)
            c = _false_counts(np.asarray(active, dtype=np.int64), true, other)
            ff = [ff[0] + c[0], ff[1] + c[1]]
            if biases:
                _sweep_session(clf, s, body, feats, true, other, biases, settle_s, sweep)
        fi = [0, 0]
        for pos, rest in idle:
            clf.calibrate(rest)
            dec = clf.predict(pos)
            fi = [fi[0] + int(np.sum(dec != NONE)), fi[1] + int(dec.size)]
        assert merged is not None, "need at least one user besides the designer"
        per[d], f_other[d], f_idle[d], f_fast[d] = merged, fo, (fi if idle else []), ff
        if progress is not None:
            progress(f"{cset.name}: designer {d}: {merged.class_accuracy('raw'):.1f} %")
    return LopoResult(cset.name, per, f_other, f_idle, train_s, f_fast, by_action, sweep)


def crew_takes(ds: Dataset, cset: CycleSet, person: str,
               cycles: bool = True) -> tuple[dict[str, FloatArray], FloatArray, list[FloatArray]]:
    """A crew member's performer takes: their cycle takes (none if not ``cycles``), rest take
    and none takes, as the designer's are made (:func:`designer_takes`)."""
    t = designer_takes(ds, cset, person)
    return (t.cycles if cycles else {}), t.rest, t.none


def _sweep_session(clf: MotionClassifier, s: UserSession, body: NDArray[np.float64], feats: NDArray[np.float64],
                   true: NDArray[np.int64], other: NDArray[np.bool_], biases: Sequence[float],
                   settle_s: float, out: dict[float, tuple[Evaluation, list[int]]]) -> None:
    """One calibrated session (its body coordinates and features) at every bias, pooled into
    ``out``; the classifier keeps its own bias."""
    for b, dec in at_biases(clf, biases, lambda c: c.decide(feats, seen=0, body=body)):
        ev = evaluate(clf, s.positions, s.segments, fps=FPS, rules=(), settle_s=settle_s, decisions=dec)
        c = _false_counts(dec, true, other)
        if b in out:
            e0, f0 = out[b]
            out[b] = (e0.merged(ev), [f0[0] + c[0], f0[1] + c[1]])
        else:
            out[b] = (ev, c)


def _first_reps(ds: Dataset, cset: CycleSet, person: str) -> list[Clip]:
    return [cs[0] for a in cset.cycles if (cs := ds.of(person, a))]


def enrolment_takes(ds: Dataset, cset: CycleSet, person: str) -> dict[str, FloatArray]:
    """A performer's enrolment (optional issue item: each cycle done once): their first clip of
    every cycle action, cropped to its core as the designer's takes are."""
    out = {}
    for c in _first_reps(ds, cset, person):
        core = c.positions[slice(*core_span(c.positions, FPS, cset.margin_s))]
        if core.shape[0] > 0:
            out[cset.cycles[c.action]] = core
    return out


def enrolment_rest(ds: Dataset, cset: CycleSet, person: str) -> list[Clip]:
    """The performer's clips less the ones :func:`enrolment_takes` used (their test session)."""
    used = {id(c) for c in _first_reps(ds, cset, person)}
    return [c for c in ds.of(person) if id(c) not in used]


def run_designer_self(
    ds: Dataset,
    cset: CycleSet,
    trainer: Trainer | None = None,
    designers: Sequence[str] | None = None,
    settle_s: float = SETTLE_S,
    progress: Callable[[str], None] | None = None,
) -> Evaluation:
    """The designer's own held-out repetitions: train without repetition fold r, score a
    session of every clip of fold r (each fold in turn), pooled over designers."""
    train = trainer or default_trainer()
    out: Evaluation | None = None
    for d in designers if designers is not None else ds.people:
        actions = sorted({c.action for c in ds.of(d)})
        for r in range(REP_FOLDS):
            clips = [c for a in actions for c in _in_fold(ds, d, a, r, keep=True)]
            if not any(c.action in cset.cycles for c in clips):
                continue
            clf = train(designer_takes(ds, cset, d, exclude_fold=r))
            s = user_session(ds, cset, d, seed=r, clips=clips)
            clf.calibrate(rest_take(ds, d, cset.rest_actions))
            ev = evaluate(clf, s.positions, s.segments, fps=FPS, settle_s=settle_s)
            out = ev if out is None else out.merged(ev)
        if progress is not None and out is not None:
            progress(f"{cset.name}: designer {d} own repetitions: {out.class_accuracy('raw'):.1f} % so far")
    assert out is not None, "no designer repetition to hold out"
    return out


#: ReActIdle persons of the idle false-trigger test: not in the shipped None prior
#: (:mod:`puppetry.design.priors` holds persons 000 and 002).
IDLE_TEST_PEOPLE = ("003", "007", "008")


def load_idle(root: str | Path, max_s: float = 60.0,
              people: Sequence[str] = IDLE_TEST_PEOPLE) -> list[tuple[FloatArray, FloatArray]]:
    """ReActIdle idle standing (BVH, 24 fps) of ``people`` at :data:`FPS`: (positions, rest =
    first second) per take."""
    from puppetry.importers import load_performance

    base = Path(root)
    out = []
    for path in sorted(base.glob("*.bvh")):
        if path.stem.split("_")[0] not in people:
            continue
        perf = load_performance(path, rate=FPS)
        pos = _observed(perf)[: round(max_s * FPS)]
        out.append((pos, pos[: round(FPS)]))
    if not out:
        raise FileNotFoundError(f"no ReActIdle .bvh in {base}")
    return out
