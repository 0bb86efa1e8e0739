"""The design phase end to end: DESIGN.toml takes -> puppet :class:`~puppetry.profile.Profile`.

:func:`fit_profile` runs, in order (the ``progress`` stages):

1. ``load``: each take's ``capture.skeleton`` frames (:class:`~puppetry.performance.Performance`),
   cropped to ``start_s``/``end_s``, missing joints filled (:func:`condition_positions`);
2. ``warp``: each ROM/cycle take onto its creature clip: used as is when already frame-aligned
   (same fps and the clip's frame count, or a whole number of cycles), else by the marked
   ``peaks`` (:func:`puppetry.design.warp.warp_by_peaks`), else by DTW
   (:func:`puppetry.design.warp.warp_auto`; cycles with the mimic-map prior fitted on the
   aligned ROM pair). Everything ends up at the clip's frame rate, the pool's rate;
3. ``features``: the whole 2805-feature pool on the ROM and cycle takes;
4. ``mapping``: :func:`puppetry.design.mapping.fit_direct_mapping` (all DOFs, Eq. 6 QPs);
5. ``classifier``: :func:`puppetry.design.classifier.train_classifier` (robust recipe by
   default, with its cross-validated hyper-parameters);
6. ``cv``: the classifier's cross-validated confusion matrix for the report (optional);
7. ``profile``: the profile arrays and the report data (:class:`FitReport`).

Decisions (the paper is silent on these):

- **Missing joints in design takes** (conf 0 or NaN) are filled offline by linear interpolation
  in time between the joint's observations (held before the first and after the last); a joint
  never observed takes its parent's trajectory. The design phase sees whole takes, so it can
  interpolate where the runtime (:mod:`puppetry.conditioning`) must extrapolate.
- **Rest pose** = per-joint median of the rest take (or of the first 0.5 s of the first ROM
  take, which starts at rest like the ROM clip).
- **Floor height** of the pool (``ground_height = y - floor_y``) = the lower of the two feet's
  rest heights, so ground heights are ~0 when standing; stored in the feature spec, so the
  runtime uses the same value.
- **Paired clips**: a cycle profile's ``human_features`` are the classifier extractor's
  features of the aligned cycle take, every repetition kept (the runtime's nearest-frame search
  gets the designer's natural variation), with the creature clip tiled alongside; whole
  repetitions inside the extractor's warm-up are dropped when at least one remains.
- **Cross-validated confusion** (report only): ``cv_folds`` contiguous time blocks per take
  (the classifier's own fold layout); fold k trains with the chosen C and gamma on each take
  with block k cut out (the remainder re-joined cyclically: takes hold whole cycles, and a rest
  take is still) and predicts every frame of block k as online, with the extractor's warm-up
  worth of the frames just before the block as window history (those frames are not scored).
  A short take would otherwise lose most of its blocks to the warm-up.
- **Free-motion takes** (``mimics = "none"``) are only resampled to the clip rate (there is
  nothing to warp them onto) and passed whole to
  :func:`~puppetry.design.classifier.train_classifier` as ``none_takes`` (it filters out the
  stretches that look like a cycle). Each cross-validation fold trains with them whole too, so
  the fold models match the fitted one; they are not scored (the None row stays the rest take's,
  comparable with designs without them). ``classifier_info["none_take_frames"]`` in the report
  counts their frames.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from puppetry.design.classifier import NONE, NONE_LABEL, MotionClassifier, train_classifier
from puppetry.design.mapping import (
    CycleData,
    DirectMapping,
    cycle_data_from_take,
    fit_direct_mapping,
    rom_dof_segments,
)
from puppetry.design.spec import DesignSpec, TakeSpec
from puppetry.design.warp import fit_mimic_map, warp_auto, warp_by_peaks
from puppetry.features.pool import FeaturePool
from puppetry.human import INDEX, NUM_JOINTS, PARENT_INDEX
from puppetry.performance import Performance
from puppetry.profile import CycleProfile, Profile
from puppetry.rig.model import Clip, Creature
from puppetry.rig.rom import dof_groups

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
Progress = Callable[[str, float], None]

#: Seconds of the first ROM take used as the rest pose when there is no rest take.
ROM_REST_S = 0.5
#: Relative fps difference under which a take counts as recorded at the clip's rate.
_FPS_TOL = 1e-3
#: Largest |coordinate| of a take (metres from the sensor): beyond it the units are wrong.
MAX_TAKE_POSITION_M = 100.0
#: Least motion a ROM or cycle take must show: the largest per-joint standard deviation of
#: position over the take (metres). A designer mimicking a motion moves far more than this.
MIN_TAKE_MOTION_M = 0.01
#: Stage weights of the overall progress fraction (roughly their share of a fit's time).
_STAGES: tuple[tuple[str, float], ...] = (
    ("load", 0.04), ("warp", 0.06), ("features", 0.04), ("mapping", 0.06),
    ("classifier", 0.55), ("cv", 0.22), ("profile", 0.03),
)


class DesignError(ValueError):
    """The design phase cannot proceed (unreadable take, take too short, ...)."""


# -- report data ---------------------------------------------------------------------------------


@dataclass
class TakeReport:
    """How one take was read and aligned."""

    file: str
    mimics: str
    frames: int
    fps: float
    missing_pct: float  # % of joint samples filled
    method: str  # "as-is", "peaks", "dtw-prior", "dtw-pca", "rest", "none"
    aligned_frames: int
    repetitions: int = 1
    cost: float = math.nan  # DTW cost (NaN otherwise)


@dataclass
class FitReport:
    """Everything the design report shows, plus timings."""

    creature: str
    designer: str
    recipe: str
    mapping: DirectMapping
    classifier_info: dict[str, Any]
    classes: list[str]
    takes: list[TakeReport]
    rom_values: FloatArray  # (T, N) the ROM clip frames the ROM takes mimic
    rom_mapped: FloatArray  # (T, N) y_D of the designer's ROM takes
    rom_segments: list[tuple[int, int]]  # per DOF, its frames in the two arrays above
    rom_correlation: dict[str, float]  # per DOF, corr(y_D, clip) over its segment
    cv_confusion: IntArray | None  # (K+1, K+1) frame counts, rows true; index K = None
    timings: dict[str, float] = field(default_factory=dict)
    fps: float = 30.0  # of the ROM arrays above
    #: Per cycle, the aligned take (R*M, 15, 3) the classifier and the paired clip were built from.
    aligned_cycles: dict[str, FloatArray] = field(default_factory=dict)

    @property
    def cv_labels(self) -> list[str]:
        return [*self.classes, NONE_LABEL]

    @property
    def total_s(self) -> float:
        return float(sum(self.timings.values()))

    def cv_confusion_pct(self) -> FloatArray | None:
        """Row-normalised %, NaN rows without frames."""
        if self.cv_confusion is None:
            return None
        m = self.cv_confusion.astype(np.float64)
        rows = m.sum(axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(rows > 0, 100.0 * m / rows, np.nan)

    def median_rom_correlation(self) -> float:
        vals = [v for v in self.rom_correlation.values() if math.isfinite(v)]
        return float(np.median(vals)) if vals else math.nan

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary (stored in the profile's ``info``)."""

        def clean(v: Any) -> Any:
            if isinstance(v, float):
                return None if not math.isfinite(v) else round(v, 6)
            if isinstance(v, dict):
                return {str(k): clean(x) for k, x in v.items()}
            if isinstance(v, list | tuple):
                return [clean(x) for x in v]
            if isinstance(v, np.generic):
                return clean(v.item())
            return v

        pct = self.cv_confusion_pct()
        return clean(
            {
                "creature": self.creature,
                "designer": self.designer,
                "recipe": self.recipe,
                "classes": self.classes,
                "takes": [dataclasses.asdict(t) for t in self.takes],
                "table3": self.mapping.feature_type_frequencies(),
                "mapping": self.mapping.to_dict()["reports"],
                "rom_correlation": self.rom_correlation,
                "classifier": {k: v for k, v in self.classifier_info.items() if k != "config"},
                "cv_confusion": None if self.cv_confusion is None else self.cv_confusion.tolist(),
                "cv_confusion_pct": None if pct is None else pct.tolist(),
                "timings_s": self.timings,
            }
        )


# -- reading and conditioning ----------------------------------------------------------------------


def load_take(path: str | Path, topic: str = "capture.skeleton") -> Performance:
    """A recording's skeleton frames on ``topic`` as a Performance, times from 0.

    With several performers in the file, the one with the most frames is used.
    """
    from protocol.frames import Skeleton
    from protocol.recording import RecordingError, RecordingReader

    p = Path(path)
    try:
        with RecordingReader(p) as reader:
            frames = [fr for _, _, fr in reader.frames([topic]) if isinstance(fr, Skeleton)]
    except (RecordingError, OSError) as exc:
        raise DesignError(f"{p}: cannot read the recording ({exc})") from None
    if not frames:
        raise DesignError(f"{p}: no skeleton frames on topic {topic!r}")
    counts: dict[int, int] = {}
    for fr in frames:
        counts[fr.performer] = counts.get(fr.performer, 0) + 1
    who = max(counts, key=lambda k: counts[k])
    frames = [fr for fr in frames if fr.performer == who]
    try:
        return Performance.from_frames(frames, t0_ns=frames[0].src_t_ns)
    except ValueError as exc:
        raise DesignError(f"{p}: bad skeleton frames ({exc})") from None


def condition_positions(perf: Performance) -> tuple[FloatArray, float]:
    """(T, 15, 3) positions with missing joints interpolated (module docstring), and the % filled."""
    t = perf.times_s
    valid = perf.valid
    if not valid.any():
        raise DesignError(f"{perf.source}: no joint is ever observed")
    out = np.zeros_like(perf.positions)
    have = np.zeros(NUM_JOINTS, dtype=bool)
    for j in range(NUM_JOINTS):
        v = valid[:, j]
        if not v.any():
            continue
        have[j] = True
        for a in range(3):
            out[:, j, a] = np.interp(t, t[v], perf.positions[v, j, a])
    pending = [j for j in range(NUM_JOINTS) if not have[j]]
    while pending:
        rest = []
        for j in pending:
            par = PARENT_INDEX[j]
            if par >= 0 and have[par]:
                out[:, j] = out[:, par]
                have[j] = True
            elif par < 0:
                # The root never observed: the mean of the observed joints stands in.
                out[:, j] = out[:, have].mean(axis=1)
                have[j] = True
            else:
                rest.append(j)
        if len(rest) == len(pending):
            raise DesignError(f"{perf.source}: cannot place never-observed joints")  # pragma: no cover
        pending = rest
    return out, 100.0 * float(1.0 - valid.mean())


def _crop(perf: Performance, take: TakeSpec) -> Performance:
    if take.start_s is None and take.end_s is None:
        return perf
    t = perf.times_s - perf.times_s[0]
    keep = np.ones(len(perf), dtype=bool)
    if take.start_s is not None:
        keep &= t >= take.start_s - 1e-9
    if take.end_s is not None:
        keep &= t <= take.end_s + 1e-9
    if keep.sum() < 2:
        raise DesignError(f"{take.label()}: start_s/end_s leave fewer than 2 frames")
    return Performance(
        times_s=perf.times_s[keep] - perf.times_s[keep][0], positions=perf.positions[keep],
        conf=perf.conf[keep], source=perf.source, fps=perf.fps, performer=perf.performer,
    )


@dataclass
class _Take:
    spec: TakeSpec
    positions: FloatArray  # conditioned, (T, 15, 3)
    fps: float
    missing_pct: float


def _read(take: TakeSpec) -> _Take:
    perf = _crop(load_take(take.file, take.topic), take)
    pos, missing = condition_positions(perf)
    check_take(take, pos)
    return _Take(take, pos, perf.fps, missing)


def check_take(take: TakeSpec, pos: FloatArray) -> None:
    """Refuse a take with absurd positions, or a ROM/cycle take in which nobody moves."""
    reach = float(np.max(np.abs(pos))) if pos.size else 0.0
    if not reach <= MAX_TAKE_POSITION_M:
        raise DesignError(
            f"{take.label()}: joint positions reach {reach:g} m from the sensor, beyond "
            f"MAX_TAKE_POSITION_M = {MAX_TAKE_POSITION_M:g} m: is the take in the wrong units?"
        )
    if take.kind in ("rom", "cycle"):
        motion = float(np.max(pos.std(axis=0))) if pos.shape[0] > 1 else 0.0
        if not motion >= MIN_TAKE_MOTION_M:
            raise DesignError(
                f"{take.label()}: the performer does not move (largest joint motion "
                f"{motion * 1000:.2g} mm, a {take.kind} take needs at least "
                f"MIN_TAKE_MOTION_M = {MIN_TAKE_MOTION_M * 1000:g} mm): wrong file or a frozen sensor?"
            )


def _resampled(take: _Take, fps: float) -> FloatArray:
    """The take at ``fps`` (linear interpolation), unchanged if already at it."""
    if abs(take.fps - fps) <= _FPS_TOL * fps:
        return take.positions
    n = take.positions.shape[0]
    src_t = np.arange(n) / take.fps
    dst_t = np.arange(math.floor(src_t[-1] * fps + 1e-6) + 1) / fps
    flat = take.positions.reshape(n, -1)
    out = np.stack([np.interp(dst_t, src_t, flat[:, k]) for k in range(flat.shape[1])], axis=1)
    return out.reshape(-1, NUM_JOINTS, 3)


# -- ROM layout ------------------------------------------------------------------------------------


def group_spans(creature: Creature, rom: Clip) -> list[tuple[int, int]]:
    """(first, end) frames of each DOF group's segment in the ROM clip.

    The layout of :func:`puppetry.rig.rom.generate_rom` when the clip has it; otherwise (a ROM
    clip from a glTF animation) each group's span is where any of its DOFs leaves rest by more
    than 1 % of its range.
    """
    groups = dof_groups(creature.dofs)
    try:
        seg = rom_dof_segments(creature, rom.num_frames)
        return [seg[g[0]] for g in groups]
    except ValueError:
        pass
    spans = []
    for grp in groups:
        moving = np.zeros(rom.num_frames, dtype=bool)
        for i in grp:
            d = creature.dofs[i]
            moving |= np.abs(rom.values[:, i] - d.rest) > 0.01 * max(d.upper - d.lower, 1e-12)
        if not moving.any():
            names = ", ".join(creature.dofs[i].name for i in grp)
            raise DesignError(f"the ROM clip never moves DOF group ({names})")
        idx = np.flatnonzero(moving)
        spans.append((int(idx[0]), int(idx[-1]) + 1))
    return spans


def clip_at(clip: Clip, fps: float) -> Clip:
    """``clip`` at ``fps``: a cycle resampled cyclically (linear), unchanged if already at it.

    The pool, the classifier and the runtime run at one rate, the ROM clip's; a cycle clip at
    another rate (the Fox's 24 fps animations beside its generated 30 fps ROM) keeps its
    duration, as ``round(M * fps / clip_fps)`` frames.
    """
    if abs(clip.fps - fps) <= _FPS_TOL * fps:
        return clip
    m = clip.num_frames
    n = max(2, round(m * fps / clip.fps))
    src = np.arange(n) * (m / n)  # n output frames span exactly one cycle
    i0 = np.floor(src).astype(np.int64) % m
    w = (src - np.floor(src))[:, None]
    i1 = (i0 + 1) % m
    values = (1.0 - w) * clip.values[i0] + w * clip.values[i1]
    return Clip(name=clip.name, role=clip.role, fps=float(fps), values=values, mask=clip.mask)


def _take_groups(creature: Creature, take: TakeSpec) -> list[int]:
    groups = dof_groups(creature.dofs)
    if take.dofs is None:
        return list(range(len(groups)))
    names = creature.dof_names
    return [g for g, grp in enumerate(groups) if any(names[i] in take.dofs for i in grp)]


# -- alignment -------------------------------------------------------------------------------------


def _aligned(take: _Take, frames: int, clip_fps: float, cyclic: bool) -> int | None:
    """Repetitions if the take is frame-aligned with a clip of ``frames`` frames, else None."""
    if abs(take.fps - clip_fps) > _FPS_TOL * clip_fps:
        return None
    n = take.positions.shape[0]
    if not cyclic:
        return 1 if n == frames else None
    return n // frames if n >= frames and n % frames == 0 else None


def _cycle_reps_from_peaks(take: _Take, peaks: Any, m: int, fps: float) -> int:
    from puppetry.design.warp import peak_time_map

    try:
        times = peak_time_map(peaks, 64 * m, fps)
    except ValueError as exc:
        raise DesignError(f"{take.spec.label()}: {exc}") from None
    end = (take.positions.shape[0] - 1) / take.fps
    slack = 0.1
    if times[0] < -slack:
        raise DesignError(
            f"{take.spec.label()}: the peaks put the clip's start {-times[0]:.2f} s before the take's"
        )
    inside = (times >= -slack) & (times <= end + slack)
    first_out = int(np.argmin(inside)) if not inside.all() else inside.size
    reps = first_out // m
    if reps < 1:
        raise DesignError(f"{take.spec.label()}: by its peaks the take covers no whole cycle")
    return reps


def _cyclic_resample(p: FloatArray, src_fps: float, n: int, fps: float) -> FloatArray:
    """n frames at ``fps`` of a take ``p`` holding whole cycles (wraps at its end)."""
    t = p.shape[0]
    src = np.arange(n) * (src_fps / fps)
    i0 = np.floor(src).astype(np.int64)
    w = (src - i0)[:, None, None]
    return (1.0 - w) * p[i0 % t] + w * p[(i0 + 1) % t]  # type: ignore[no-any-return]


def _align(
    take: _Take, values: FloatArray, clip_fps: float, cyclic: bool,
    mask: FloatArray | None = None, prior: Any = None, native: Clip | None = None,
) -> tuple[FloatArray, TakeReport]:
    """The take on the clip's frames, and how (see the module docstring).

    ``native``: the cycle clip at its own rate when ``values`` were resampled from it; a take
    frame-aligned with the native clip is resampled in time, not warped.
    """
    m = values.shape[0]
    s = take.spec
    rep = TakeReport(str(s.file), s.mimics, int(take.positions.shape[0]), float(take.fps),
                     round(take.missing_pct, 3), "as-is", 0)
    native_reps = (
        _aligned(take, native.num_frames, native.fps, cyclic)
        if native is not None and s.peaks is None else None
    )
    if native_reps is not None:
        pos = _cyclic_resample(take.positions, take.fps, native_reps * m, clip_fps)
        rep.method, rep.repetitions = "as-is (resampled)", native_reps
    elif s.peaks is not None:
        reps = _cycle_reps_from_peaks(take, s.peaks, m, clip_fps) if cyclic else 1
        try:
            pos = warp_by_peaks(take.positions, take.fps, s.peaks, reps * m, clip_fps)
        except ValueError as exc:
            raise DesignError(f"{s.label()}: {exc}") from None
        rep.method, rep.repetitions = "peaks", reps
    else:
        reps_opt = _aligned(take, m, clip_fps, cyclic)
        if reps_opt is not None:
            pos = take.positions
            rep.repetitions = reps_opt
        else:
            try:
                res = warp_auto(take.positions, take.fps, values, clip_fps, mask=mask,
                                cyclic=cyclic, prior=prior)
            except ValueError as exc:
                if prior is None:
                    raise DesignError(f"{s.label()}: automatic time warping failed: {exc}") from None
                try:  # a degenerate mimic prior: the PCA route needs none
                    res = warp_auto(take.positions, take.fps, values, clip_fps, mask=mask,
                                    cyclic=cyclic, prior=None)
                except ValueError as exc2:
                    raise DesignError(f"{s.label()}: automatic time warping failed: {exc2}") from None
            pos = res.positions
            rep.method, rep.repetitions, rep.cost = res.method, res.repetitions, float(res.cost)
    rep.aligned_frames = int(pos.shape[0])
    return np.ascontiguousarray(pos), rep


# -- classifier cross-validation -------------------------------------------------------------------


def _cut_block(p: FloatArray, k: int, folds: int, context: int) -> tuple[FloatArray, FloatArray]:
    """(training remainder re-joined cyclically, held-out block k preceded by ``context``
    frames of history) of a take."""
    n = p.shape[0]
    edges = np.linspace(0, n, folds + 1).round().astype(int)
    a, b = int(edges[k]), int(edges[k + 1])
    train = np.concatenate([p[b:], p[:a]], axis=0)
    hist = np.arange(a - context, a) % n
    return train, np.concatenate([p[hist], p[a:b]], axis=0)


def cv_confusion(
    clf: MotionClassifier,
    cycle_positions: dict[str, FloatArray],
    rest_positions: FloatArray,
    fps: float,
    config: Any,
    rng: np.random.Generator,
    none_positions: list[FloatArray] | None = None,
) -> IntArray:
    """Cross-validated confusion counts (K+1, K+1) of the designer's data (module docstring).

    ``none_positions``: free-motion takes, in every fold's training whole, never scored.
    """
    folds = max(2, int(config.cv_folds))
    cfg = dataclasses.replace(
        config, c_grid=(float(clf.info["C"]),), gamma_grid=(float(clf.info["gamma_per_dim"]),)
    )
    names = list(cycle_positions)
    k = len(names)
    counts = np.zeros((k + 1, k + 1), dtype=np.int64)
    warm = clf.features.warmup
    for f in range(folds):
        train_c, test_c = {}, {}
        for name in names:
            train_c[name], test_c[name] = _cut_block(cycle_positions[name], f, folds, warm)
        rest_train, rest_test = _cut_block(rest_positions, f, folds, warm)
        model = train_classifier(train_c, rest_train, fps, cfg, rng, none_takes=none_positions)
        tests = [(c, test_c[name]) for c, name in enumerate(names)] + [(NONE, rest_test)]
        for label, block in tests:
            pred = model.predict(block)[warm:]
            row = k if label == NONE else label
            cols = np.where(pred == NONE, k, pred)
            np.add.at(counts, (np.full(cols.shape, row), cols), 1)
    return counts


# -- the fit ---------------------------------------------------------------------------------------


class _Progress:
    def __init__(self, cb: Progress | None) -> None:
        self.cb = cb
        self.done = 0.0
        self.timings: dict[str, float] = {}
        self._stage = ""
        self._t0 = 0.0

    def start(self, stage: str) -> None:
        self._stage = stage
        self._t0 = time.perf_counter()
        if self.cb:
            self.cb(stage, self.done)

    def part(self, frac: float) -> None:
        if self.cb:
            w = dict(_STAGES)[self._stage]
            self.cb(self._stage, min(1.0, self.done + w * frac))

    def end(self) -> None:
        self.timings[self._stage] = round(time.perf_counter() - self._t0, 4)
        self.done += dict(_STAGES)[self._stage]
        if self.cb:
            self.cb(self._stage, min(1.0, self.done))


def fit_profile(
    spec: DesignSpec, progress: Progress | None = None, cv: bool = True
) -> tuple[Profile, FitReport]:
    """Fit a puppet profile from a design spec (see the module docstring).

    Args:
        spec: the parsed DESIGN.toml (:func:`puppetry.design.spec.load_design`).
        progress: called as ``progress(stage, fraction)``, fraction of the whole fit in 0..1.
        cv: compute the cross-validated confusion matrix (report only; about a fifth of the
            time).

    Raises:
        DesignError: a take that cannot be read or aligned.
    """
    pg = _Progress(progress)
    creature = spec.creature
    rom = creature.rom
    assert rom is not None  # checked by the spec loader
    fps = float(rom.fps)

    # 1. load -------------------------------------------------------------------------------
    pg.start("load")
    loaded: dict[int, _Take] = {}
    for i, t in enumerate(spec.takes):
        loaded[t.index] = _read(t)
        pg.part((i + 1) / len(spec.takes))
    pg.end()

    # 2. warp -------------------------------------------------------------------------------
    pg.start("warp")
    spans = group_spans(creature, rom)
    groups = dof_groups(creature.dofs)
    reports: list[TakeReport] = []
    rom_pieces: list[FloatArray] = []
    rom_idx: list[IntArray] = []
    segments: list[tuple[int, int]] = [(0, 0)] * creature.num_dofs
    offset = 0
    for t in spec.rom_takes:
        gs = _take_groups(creature, t)
        idx = np.concatenate([np.arange(*spans[g]) for g in gs]).astype(np.int64)
        pos, rep = _align(loaded[t.index], rom.values[idx], fps, cyclic=False)
        reports.append(rep)
        at = offset
        for g in gs:
            n_g = spans[g][1] - spans[g][0]
            for i in groups[g]:
                segments[i] = (at, at + n_g)
            at += n_g
        rom_pieces.append(pos)
        rom_idx.append(idx)
        offset += idx.size
    rom_pos = np.concatenate(rom_pieces, axis=0)
    rom_values = rom.values[np.concatenate(rom_idx)]
    prior = None
    try:
        prior = fit_mimic_map(rom_pos, rom_values, [d.tag for d in creature.dofs])
    except (ValueError, np.linalg.LinAlgError):
        prior = None  # warp_auto then uses its PCA route
    cycle_pos: dict[str, FloatArray] = {}
    clips = {t.cycle: clip_at(creature.clip(str(t.cycle)), fps) for t in spec.cycle_takes}
    for t in spec.cycle_takes:
        clip = clips[t.cycle]
        orig = creature.clip(str(t.cycle))
        pos, rep = _align(loaded[t.index], clip.values, fps, cyclic=True,
                          mask=None if clip.mask is None else np.asarray(clip.mask), prior=prior,
                          native=orig if orig is not clip else None)
        reports.append(rep)
        cycle_pos[clip.name] = pos
    rest_spec = spec.rest_take
    if rest_spec is not None:
        rest_pos = _resampled(loaded[rest_spec.index], fps)
        reports.append(TakeReport(str(rest_spec.file), "rest", int(loaded[rest_spec.index].positions.shape[0]),
                                  loaded[rest_spec.index].fps, round(loaded[rest_spec.index].missing_pct, 3),
                                  "rest", int(rest_pos.shape[0])))
    else:
        first = loaded[spec.rom_takes[0].index]
        rest_pos = _resampled(first, fps)[: max(2, round(ROM_REST_S * fps))]
    if rest_pos.shape[0] < 2:
        raise DesignError("the rest take has fewer than 2 frames")
    none_pos: list[FloatArray] = []
    for t in spec.none_takes:
        lt = loaded[t.index]
        p = _resampled(lt, fps)
        none_pos.append(p)
        reports.append(TakeReport(str(t.file), "none", int(lt.positions.shape[0]), lt.fps,
                                  round(lt.missing_pct, 3), "none", int(p.shape[0])))
    # Enrolled performers: their own takes, as recorded (not warped: the classifier's windows
    # see the motion as it was done), for the classifier only.
    performer_pos: list[tuple[dict[str, FloatArray], FloatArray, list[FloatArray]]] = []
    for who, ptakes in spec.performers.items():
        p_cycles: dict[str, FloatArray] = {}
        p_rest: FloatArray | None = None
        p_none: list[FloatArray] = []
        for t in ptakes:
            lt = loaded[t.index]
            p = _resampled(lt, fps)
            if p.shape[0] < 2:
                raise DesignError(f"{t.label()}: fewer than 2 frames")
            if t.kind == "rest":
                p_rest = p
            elif t.kind == "none":
                p_none.append(p)
            else:
                p_cycles[str(t.cycle)] = p
            reports.append(TakeReport(str(t.file), f"{t.mimics} ({who})", int(lt.positions.shape[0]),
                                      lt.fps, round(lt.missing_pct, 3), "enrolment", int(p.shape[0])))
        assert p_rest is not None  # the spec loader requires one
        performer_pos.append((p_cycles, p_rest, p_none))
    pg.end()

    # 3. features ---------------------------------------------------------------------------
    pg.start("features")
    rest_pose = np.median(rest_pos, axis=0)
    floor_y = float(min(rest_pose[INDEX["left_foot"], 1], rest_pose[INDEX["right_foot"], 1]))
    pool = FeaturePool(fps=fps, floor_y=floor_y)
    rom_feats = np.concatenate([pool.evaluate(p) for p in rom_pieces], axis=0)
    pg.part(0.5)
    cycles: list[CycleData] = []
    for name, pos in cycle_pos.items():
        cycles.append(cycle_data_from_take(clips[name], pool.evaluate(pos)))
    pg.end()

    # 4. mapping ----------------------------------------------------------------------------
    pg.start("mapping")
    try:
        mapping = fit_direct_mapping(
            creature, pool, rom_feats, rom_values, cycles, spec.mapping, segments
        )
    except ValueError as exc:
        raise DesignError(f"direct mapping: {exc}") from None
    pg.end()

    # 5. classifier -------------------------------------------------------------------------
    pg.start("classifier")
    rng = np.random.default_rng(spec.seed)
    # The template gate's repetitions: the aligned take's clip cycles when each is at least
    # two gate windows long, else (None) train_classifier's equal chunks.
    cycle_reps: dict[str, list[int]] = {}
    for name, pos in cycle_pos.items():
        m = clips[name].num_frames
        if m >= 2 * spec.classifier.template_window and pos.shape[0] >= 2 * m and pos.shape[0] % m == 0:
            cycle_reps[name] = [m] * (pos.shape[0] // m)
    try:
        clf = train_classifier(cycle_pos, rest_pos, fps, spec.classifier, rng,
                               none_takes=none_pos or None, performer_takes=performer_pos or None,
                               cycle_repetitions=cycle_reps or None)
    except ValueError as exc:
        raise DesignError(f"classifier: {exc}") from None
    pg.end()

    # 6. cross-validated confusion ----------------------------------------------------------
    pg.start("cv")
    conf = (
        cv_confusion(clf, cycle_pos, rest_pos, fps, spec.classifier,
                     np.random.default_rng(spec.seed + 1), none_positions=none_pos or None)
        if cv else None
    )
    pg.end()

    # 7. profile ----------------------------------------------------------------------------
    pg.start("profile")
    cycle_profiles = []
    clf.reset()
    warm = clf.features.warmup
    for name, pos in cycle_pos.items():
        clip = clips[name]
        m = clip.num_frames
        feats = clf.features.transform(pos)
        reps = feats.shape[0] // m
        skip = min(math.ceil(warm / m), reps - 1)
        cycle_profiles.append(
            CycleProfile(
                name=name,
                mask=np.asarray(clip.mask, dtype=np.float64),
                human_features=np.ascontiguousarray(feats[skip * m : reps * m]),
                creature_values=np.ascontiguousarray(np.tile(clip.values, (reps - skip, 1))),
                fps=float(clip.fps),
            )
        )
    a = mapping.A.tocsr()
    a.sort_indices()
    rom_mapped = mapping.apply(rom_feats)
    corr = {}
    for i, d in enumerate(creature.dofs):
        s0, s1 = segments[i]
        y, ref = rom_mapped[s0:s1, i], rom_values[s0:s1, i]
        corr[d.name] = (
            float(np.corrcoef(y, ref)[0, 1]) if y.std() > 1e-12 and ref.std() > 1e-12 else math.nan
        )
    if not any(math.isfinite(v) for v in corr.values()):
        raise DesignError(
            "the direct mapping's output does not vary over the ROM takes on any DOF (no "
            "correlation can be computed): do the ROM takes move?"
        )
    report = FitReport(
        creature=creature.name,
        designer=spec.designer,
        recipe=clf.recipe,
        mapping=mapping,
        classifier_info={**clf.info, "none_take_frames": int(sum(p.shape[0] for p in none_pos)),
                         "enrolled_performers": list(spec.performers)},
        classes=list(clf.classes),
        takes=reports,
        rom_values=rom_values,
        rom_mapped=rom_mapped,
        rom_segments=list(segments),
        rom_correlation=corr,
        cv_confusion=conf,
        timings=pg.timings,
        fps=fps,
        aligned_cycles=dict(cycle_pos),
    )
    profile = Profile(
        creature=creature.name,
        designer=spec.designer,
        dof_names=creature.dof_names,
        dof_lower=creature.lower().astype(np.float64),
        dof_upper=creature.upper().astype(np.float64),
        dof_rest=creature.rest_values().astype(np.float64),
        feature_spec=pool.compile(mapping.feature_names).spec(),
        a_data=np.asarray(a.data, dtype=np.float64),
        a_indices=np.asarray(a.indices, dtype=np.int64),
        a_indptr=np.asarray(a.indptr, dtype=np.int64),
        b=np.asarray(mapping.b, dtype=np.float64),
        classifier=clf.to_arrays(),
        cycles=cycle_profiles,
        rest_pose=np.asarray(rest_pose, dtype=np.float64),
        fps=fps,
        info={},
    )
    pg.end()
    report.timings = dict(pg.timings)
    profile.info = {"design": spec.creature_ref, "report": report.summary(),
                    "performers": list(spec.performers)}
    profile.validate()
    return profile, report
