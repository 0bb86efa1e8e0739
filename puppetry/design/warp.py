"""Time warping of a designer's mimic take onto its creature clip (paper section 4.1).

The design phase needs a one-to-one frame correspondence between a creature clip and the
designer's mimicking take ("frame k of the take mimics clip frame k"). When the take is longer,
slower, faster or out of phase, the paper warps the human motion onto the clip "using manually
marked peak correspondences on graphs of both the motions". This module offers that
(:func:`warp_by_peaks`) and an automatic alternative (:func:`warp_auto`).

Both produce a take *resampled on the clip's frames*: ``M`` frames for a non-cyclic clip (the
ROM clip or a segment of it), or ``R * M`` frames for a cycle of ``M`` frames covered ``R``
whole times by the take, output frame ``k`` mimicking clip frame ``k mod M``.

Automatic method (dynamic time warping; decisions the paper leaves open, all ours):

1. **Common signal.** The human lives in joint space, the creature in DOF space, so they are
   compared through a signal both can produce:

   - with a :class:`MimicMap` (``prior``; recommended for cycles): the clip is mapped into
     the human's space. Each human joint that a DOF is *tagged* with (paper section 4.1's DOF
     tagging) is predicted from the DOFs of its side by a linear model fitted on an already
     aligned pair -- the designer's ROM take and the ROM clip, which the designer records
     first. The tagged joints of the masked DOFs, measured on the take and predicted from the
     clip (unmasked DOFs at rest), are projected on the same principal axes (those of the
     prediction) and z-normalised per component: one space, one sign.
   - without a prior: the take's root-coordinate joint motion and the clip's masked DOFs are
     each reduced to their own principal components and z-normalised. PCA signs are arbitrary
     and the i-th human component need not correspond to the i-th creature component, so every
     assignment of the two leading clip components to the three leading take components, with
     both signs, is tried (24 candidates, one vectorised DTW) and the cheapest path wins.

   Why a prior for cycles: creature cycles are close to sinusoids, and a sinusoid delayed by
   half a period equals its negative (``sin(w t + pi) = -sin(w t)``), more generally any phase
   shift of a (sin, cos) pair is a rotation of it. Without knowing which way the designer moves
   for a positive DOF value, the phase of a cycle is therefore *not identifiable* from the data:
   the PCA route recovers the tempo variations but may land half a cycle off. The ROM clip
   (rest -> upper -> rest -> lower -> rest per DOF group) is not periodic, so its PCA alignment
   is unambiguous, and the ROM pair in turn fixes the signs for the cycles.

2. **Tempo normalisation.** The take signal is resampled on a grid of ``r / clip_fps`` seconds,
   ``r`` = take seconds per clip second. For a cycle ``r`` comes from :func:`estimate_period`
   (the take's autocorrelation peak within 0.6-1.7 clip periods); otherwise 1. The DTW then
   works near slope 1 whatever the take's fps and overall tempo.

3. **DTW.** Sakoe-Chiba symmetric step pattern with slope constraint P = 1 (steps (1,1), (1,2),
   (2,1), weights = steps' lengths, cost normalised by the path's weight), so the local tempo
   stays within 1/2..2 of the nominal one and no frame is held or skipped for long. Band of
   half-width ``band`` (fraction of the query length, at least 8 frames) around the nominal
   diagonal. The query is matched from its first to its last frame; the other sequence is open
   at both ends (subsequence DTW):

   - cycle: query = the take, reference = the clip tiled enough times; the take may start at
     any phase (the band is widened by one cycle at the start);
   - non-cyclic: query = the clip, reference = the take (the take may hold extra frames before
     and after the mimic).

   Rows depend only on the two rows before them (no horizontal steps), so each row is one
   vectorised numpy step over the band and all candidates: O(T * width) work, no Python loop
   over cells.

4. **Time map.** The path gives, per clip frame, the mean take time matched to it; it is
   low-passed (Gaussian, ``smooth_frames``) -- a DTW path is a staircase, the designer's tempo
   is not -- and made strictly increasing. For a cycle the first whole cycle inside the matched
   span (up to 3 frames of extrapolation at the start) and as many whole cycles as follow are
   kept. Positions are interpolated linearly in time at the mapped instants.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import gaussian_filter1d

from puppetry.features.kinematics import ROOT, to_root
from puppetry.human import INDEX, JOINTS, NUM_JOINTS

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Weight of the ridge term in the per-DOF mimic regression (relative to the data's energy).
_RIDGE = 1e-6
#: Tempo ratios (take period / clip period) searched for a cycle's initial tempo.
_TEMPO_RANGE = (0.6, 1.7)
#: Clip frames the time map may be extrapolated at a cycle's start to keep a whole cycle.
_START_SLACK = 3


# -- shared helpers --------------------------------------------------------------------------


def _check_positions(take_positions: FloatArray) -> FloatArray:
    p = np.asarray(take_positions, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] != (NUM_JOINTS, 3):
        raise ValueError(f"take positions must have shape (T, {NUM_JOINTS}, 3), got {p.shape}")
    return p


def _check_fps(fps: float, what: str) -> float:
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"{what} must be positive, got {fps}")
    return float(fps)


def _fill_nan(x: FloatArray) -> FloatArray:
    """Fill NaNs per channel (axis 0 = time) by linear interpolation, holding at the ends."""
    flat = x.reshape(x.shape[0], -1).copy()
    t = np.arange(flat.shape[0])
    for c in range(flat.shape[1]):
        bad = ~np.isfinite(flat[:, c])
        if bad.all():
            flat[:, c] = 0.0
        elif bad.any():
            flat[bad, c] = np.interp(t[bad], t[~bad], flat[~bad, c])
    return flat.reshape(x.shape)


def _interp_positions(positions: FloatArray, fps: float, times: FloatArray) -> FloatArray:
    """Positions (T, 15, 3) at ``times`` (s), linear between frames, clamped to the take.

    A NaN (missing joint) in either neighbour propagates, except on an exact frame instant:
    a warped take keeps the take's missing data missing rather than inventing it.
    """
    t = len(positions)
    f = np.clip(np.asarray(times) * fps, 0.0, t - 1.0)
    i0 = np.minimum(np.floor(f).astype(np.int64), t - 1)
    i1 = np.minimum(i0 + 1, t - 1)
    w = (f - i0)[:, None, None]
    out = (1.0 - w) * positions[i0] + w * positions[i1]
    exact = (w[:, 0, 0] == 0.0)
    out[exact] = positions[i0[exact]]
    return out


def _resample(x: FloatArray, fps: float, times: FloatArray) -> FloatArray:
    """Signal (T, d) sampled at ``fps`` evaluated at ``times`` (s), linear, clamped."""
    src = np.arange(x.shape[0]) / fps
    return np.stack([np.interp(times, src, x[:, c]) for c in range(x.shape[1])], axis=1)


def _znorm(x: FloatArray) -> FloatArray:
    """Zero mean, unit std per column (constant columns become 0)."""
    x = x - x.mean(axis=0)
    sd = x.std(axis=0)
    return x / np.where(sd > 1e-12, sd, 1.0)


def _pca(x: FloatArray, k: int, min_fraction: float = 0.02) -> FloatArray:
    """(d, k') principal axes of the rows of ``x`` (centred), k' <= k axes whose variance is
    at least ``min_fraction`` of the total (noise axes would only add noise to the DTW)."""
    xc = x - x.mean(axis=0)
    _, s, vt = np.linalg.svd(xc, full_matrices=False)
    var = s**2
    total = float(var.sum())
    if total <= 0.0:
        raise ValueError("signal has no motion: cannot align a take to a still clip")
    keep = max(1, min(k, int(np.sum(var / total >= min_fraction))))
    return np.asarray(vt[:keep].T)


# -- peaks -----------------------------------------------------------------------------------


def peak_time_map(
    peaks: Sequence[tuple[float, float]], clip_frames: int, clip_fps: float
) -> FloatArray:
    """Take time (s) of each of ``clip_frames`` clip frames, piecewise linear through ``peaks``.

    ``peaks`` are ``(take time s, clip time s)`` pairs in any order. Sorted by clip time, take
    times must increase strictly (a warp never runs the take backwards), else ValueError naming
    the offending pair. Before the first and after the last pair the map continues with the
    average rate of all pairs (take seconds per clip second); with one pair that rate is 1 (the
    take is only shifted).
    """
    if clip_frames < 1:
        raise ValueError(f"clip_frames must be at least 1, got {clip_frames}")
    clip_fps = _check_fps(clip_fps, "clip fps")
    if len(peaks) == 0:
        raise ValueError("warp_by_peaks needs at least one (take time, clip time) peak pair")
    pairs = np.asarray(peaks, dtype=np.float64).reshape(-1, 2)
    if not np.all(np.isfinite(pairs)):
        raise ValueError("peak times must be finite")
    order = np.argsort(pairs[:, 1], kind="stable")
    take_t, clip_t = pairs[order, 0], pairs[order, 1]
    for a, b in itertools.pairwise(order):
        pa, pb = pairs[a], pairs[b]
        if pb[1] == pa[1]:
            raise ValueError(
                f"peak pairs {int(a)} {tuple(pa)} and {int(b)} {tuple(pb)} mark the same clip "
                f"time {pa[1]:g} s"
            )
        if pb[0] <= pa[0]:
            raise ValueError(
                f"peak pairs are not monotone: pair {int(b)} (take {pb[0]:g} s -> clip "
                f"{pb[1]:g} s) comes after pair {int(a)} (take {pa[0]:g} s -> clip {pa[1]:g} s) "
                f"in clip time but not in take time"
            )
    rate = 1.0 if len(pairs) == 1 else (take_t[-1] - take_t[0]) / (clip_t[-1] - clip_t[0])
    c = np.arange(clip_frames) / clip_fps
    out = np.interp(c, clip_t, take_t)
    out = np.where(c < clip_t[0], take_t[0] + (c - clip_t[0]) * rate, out)
    out = np.where(c > clip_t[-1], take_t[-1] + (c - clip_t[-1]) * rate, out)
    return np.asarray(out)


def warp_by_peaks(
    take_positions: FloatArray,
    take_fps: float,
    peaks: Sequence[tuple[float, float]],
    clip_frames: int,
    clip_fps: float,
    max_extrapolation_s: float = 0.1,
) -> FloatArray:
    """The take resampled on ``clip_frames`` clip frames via marked peak pairs (paper 4.1).

    Args:
        take_positions: (T, 15, 3) joint positions of the designer's take.
        take_fps: the take's frame rate.
        peaks: ``(take time s, clip time s)`` correspondences (see :func:`peak_time_map`).
        clip_frames: frames of the result (a clip's M, or R * M for R repetitions of a cycle).
        clip_fps: the clip's frame rate.
        max_extrapolation_s: how far beyond the take's first/last frame a clip frame may map
            before the take counts as too short (such frames hold the take's end frame).

    Returns:
        (clip_frames, 15, 3) positions, frame k at the take time the map gives clip frame k.
    """
    p = _check_positions(take_positions)
    take_fps = _check_fps(take_fps, "take fps")
    if len(p) < 2:
        raise ValueError(f"take too short: {len(p)} frame(s), need at least 2")
    times = peak_time_map(peaks, clip_frames, clip_fps)
    end = (len(p) - 1) / take_fps
    if times[0] < -max_extrapolation_s or times[-1] > end + max_extrapolation_s:
        bad = np.nonzero((times < -max_extrapolation_s) | (times > end + max_extrapolation_s))[0]
        raise ValueError(
            f"take too short for the peaks: clip frames {int(bad[0])}..{int(bad[-1])} map to take "
            f"times {times[bad[0]]:.3f}..{times[bad[-1]]:.3f} s, outside the take "
            f"(0..{end:.3f} s, {max_extrapolation_s:g} s of slack)"
        )
    return _interp_positions(p, take_fps, times)


# -- the mimic prior -------------------------------------------------------------------------


def _joint_signal(rel: FloatArray, absolute: FloatArray, joint: int) -> FloatArray:
    """(T, 3) signal of one tagged joint: its root-coordinate position, or for the root itself
    (always 0 in root coordinates) its displacement from the take's mean position."""
    if joint == ROOT:
        a = absolute[:, ROOT, :]
        return np.asarray(a - a.mean(axis=0))
    return np.asarray(rel[:, joint, :])


@dataclass(frozen=True)
class MimicMap:
    """How the designer's tagged joints follow the creature's DOFs (a per-joint linear model).

    For each human joint ``joints[g]`` that some DOF is tagged with, its position ``p`` (root
    coordinates; for the torso tag, its displacement from the take mean) is predicted from the
    DOFs ``dofs[g]`` (its own side's and the midline's, see :func:`_same_side`) as
    ``p ~ A_g f + b_g``, ``f`` = each DOF's excursion above and below its rest value taken
    separately (``max(v - rest, 0)``, ``max(rest - v, 0)``): a
    mimicker rarely moves the same way for a DOF's two directions (a leg that swings forward
    for one sign may bend back for the other). Fitted by :func:`fit_mimic_map` on an aligned
    pair; :func:`warp_auto` uses it to map a clip into the human's space, so the clip and the
    take are compared with known signs.
    """

    joints: IntArray  # (G,) human joint indices
    dofs: tuple[IntArray, ...]  # DOF indices each joint is regressed on
    matrices: tuple[FloatArray, ...]  # (3, 2 n_g) per joint
    offsets: FloatArray  # (G, 3)
    rest: FloatArray  # (N,) DOF rest values (the ROM clip's median)
    tags: IntArray  # (N,) human joint index each DOF is tagged with

    def features(self, clip_values: FloatArray) -> list[FloatArray]:
        """Per joint, the (M, 2 n_g) rectified DOF excursions of ``clip_values`` (M, N)."""
        v = np.asarray(clip_values, dtype=np.float64)
        out = []
        for idx in self.dofs:
            off = v[:, idx] - self.rest[idx]
            out.append(np.concatenate([np.maximum(off, 0.0), np.maximum(-off, 0.0)], axis=1))
        return out

    def predict(self, clip_values: FloatArray, joints: Sequence[int] | None = None) -> FloatArray:
        """(M, G', 3) predicted joint signals for DOF values (M, N); ``joints`` selects which of
        :attr:`joints` (by position in it; default all)."""
        sel = range(len(self.joints)) if joints is None else joints
        feats = self.features(clip_values)
        return np.stack([feats[g] @ self.matrices[g].T + self.offsets[g] for g in sel], axis=1)

    def observe(
        self, take_positions: FloatArray, joints: Sequence[int] | None = None
    ) -> FloatArray:
        """(T, G', 3) the same joint signals measured on a take (T, 15, 3), NaNs interpolated."""
        p = _fill_nan(_check_positions(take_positions))
        rel = to_root(p)
        sel = range(len(self.joints)) if joints is None else joints
        return np.stack([_joint_signal(rel, p, int(self.joints[g])) for g in sel], axis=1)


def _side(joint: str) -> str:
    return "left" if joint.startswith("left_") else "right" if joint.startswith("right_") else ""


def _same_side(tag: str, joint: str) -> bool:
    """Whether a DOF tagged ``tag`` may explain ``joint``: a limb joint follows the DOFs of its
    own side and of the midline, a midline joint the midline's only. Mimicking one body part
    moves others too (a leg swing moves the knee and the foot, a lean moves everything), so a
    joint is not fitted on its own tags alone; but the ROM moves symmetric DOFs together, so
    the other side's DOFs are collinear with this side's and must be left out."""
    side = _side(joint)
    return _side(tag) in ("", side) if side else _side(tag) == ""


def fit_mimic_map(
    take_positions: FloatArray, clip_values: FloatArray, tags: Sequence[str]
) -> MimicMap:
    """Fit a :class:`MimicMap` on a frame-aligned pair: the designer's ROM take and ROM clip.

    ``tags[i]`` is DOF i's human joint (``Dof.tag``). Each tagged joint is regressed on the
    rectified excursions of the DOFs tagged with it only (tiny ridge): the ROM moves a left and
    a right DOF together, so a fit on all DOFs could not keep the sides apart, which an
    alternating walk needs. Rest values are the ROM clip's per-DOF median (a ROM clip holds
    every DOF at rest outside its own segment).
    """
    p = _fill_nan(_check_positions(take_positions))
    y = np.asarray(clip_values, dtype=np.float64)
    if y.ndim != 2 or y.shape[0] != len(p):
        raise ValueError(f"clip values {y.shape} must be (T, N) with T = {len(p)} take frames")
    if len(tags) != y.shape[1]:
        raise ValueError(f"{len(tags)} tags for {y.shape[1]} DOFs")
    unknown = [t for t in tags if t not in INDEX]
    if unknown:
        raise ValueError(f"unknown human joint tags {unknown}")
    rest = np.median(y, axis=0)
    tag_idx = np.array([INDEX[t] for t in tags], dtype=np.int64)
    rel = to_root(p)
    joints = sorted({INDEX[t] for t in tags})
    groups = tuple(
        np.array([i for i, t in enumerate(tags) if _same_side(t, JOINTS[j])], dtype=np.int64)
        for j in joints
    )
    proto = MimicMap(
        joints=np.array(joints, dtype=np.int64), dofs=groups, matrices=(),
        offsets=np.zeros((len(joints), 3)), rest=rest, tags=tag_idx,
    )
    feats = proto.features(y)
    matrices = []
    offsets = np.zeros((len(joints), 3))
    for g, j in enumerate(joints):
        x, target = feats[g], _joint_signal(rel, p, j)
        xm, tm = x.mean(axis=0), target.mean(axis=0)
        xc = x - xm
        gram = xc.T @ xc
        gram += _RIDGE * (np.trace(gram) + 1e-12) * np.eye(gram.shape[0])
        a = np.linalg.solve(gram, xc.T @ (target - tm)).T  # (3, 2 n_g)
        matrices.append(a)
        offsets[g] = tm - a @ xm
    return MimicMap(
        joints=proto.joints, dofs=groups, matrices=tuple(matrices), offsets=offsets, rest=rest,
        tags=tag_idx,
    )


# -- period ----------------------------------------------------------------------------------


def estimate_period(
    signal: FloatArray,
    fps: float,
    min_period_s: float | None = None,
    max_period_s: float | None = None,
) -> float:
    """Period (s) of a signal (T,) or (T, d) from its autocorrelation.

    The autocorrelation (summed over channels, unbiased by the overlap length) is searched for
    local maxima between ``min_period_s`` (default 2 frames) and ``max_period_s`` (default half
    the signal). Of those, the shortest lag reaching 85 % of the highest one wins -- a periodic
    signal also peaks at every multiple of its period -- refined to a fraction of a frame by a
    parabola through the peak. ValueError if there is no peak with a normalised
    autocorrelation above 0.2 (not periodic within the range).
    """
    fps = _check_fps(fps, "fps")
    x = np.asarray(signal, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    x = _fill_nan(x)
    n = x.shape[0]
    if n < 8:
        raise ValueError(f"signal too short to estimate a period: {n} samples")
    x = x - x.mean(axis=0)
    size = 1 << int(np.ceil(np.log2(2 * n)))
    spec = np.fft.rfft(x, size, axis=0)
    ac = np.fft.irfft(np.abs(spec) ** 2, size, axis=0)[:n].sum(axis=1)
    if ac[0] <= 0.0:
        raise ValueError("signal is constant: no period")
    ac = ac / ac[0] * n / (n - np.arange(n))
    lo = max(2, int(np.floor(min_period_s * fps)) if min_period_s is not None else 2)
    hi = min(n - 2, int(np.ceil(max_period_s * fps)) if max_period_s is not None else n // 2)
    if hi <= lo:
        raise ValueError(
            f"signal of {n / fps:.2f} s too short for periods {lo / fps:.2f}..{hi / fps:.2f} s"
        )
    lags = np.arange(lo, hi + 1)
    core = ac[lags]
    peak = (core >= ac[lags - 1]) & (core > ac[lags + 1])
    if not peak.any() or core[peak].max() < 0.2:
        raise ValueError("no clear periodicity in the signal within the searched range")
    best = core[peak].max()
    lag = int(lags[peak & (core >= 0.85 * best)][0])
    a, b, c = ac[lag - 1], ac[lag], ac[lag + 1]
    denom = a - 2.0 * b + c
    frac = 0.5 * (a - c) / denom if denom < 0 else 0.0
    return float((lag + np.clip(frac, -0.5, 0.5)) / fps)


# -- DTW -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Dtw:
    cost: FloatArray  # (C,) normalised path cost per candidate
    best: int  # winning candidate
    path: IntArray  # (P, 2) (query frame, reference frame) of the winner, in order


def _band_cost(
    query: FloatArray,
    ref: FloatArray,
    lo: IntArray,
    width: int,
    pairs: Sequence[Sequence[tuple[int, int, float]]],
) -> FloatArray:
    """(C, I, W) banded costs of candidate component pairings.

    Cell (c, i, w) compares query frame i with reference frame ``lo[i] + w`` (inf outside the
    reference): the mean over candidate c's pairs ``(a, b, sign)`` of
    ``(query[i, a] - sign * ref[j, b])**2``. Expanded into squares and cross products computed
    once per component pair, so the sign/assignment candidates cost a few additions each.
    """
    j_len = ref.shape[0]
    idx = lo[:, None] + np.arange(width)[None, :]  # (I, W)
    valid = (idx >= 0) & (idx < j_len)
    rb = ref[np.clip(idx, 0, j_len - 1)]  # (I, W, k_ref)
    sq_q = query**2
    sq_r = rb**2
    cross: dict[tuple[int, int], FloatArray] = {}
    out = np.empty((len(pairs), len(lo), width))
    for c, cand in enumerate(pairs):
        d = np.zeros((len(lo), width))
        for qa, rb_i, sign in cand:
            key = (qa, rb_i)
            if key not in cross:
                cross[key] = query[:, qa, None] * rb[:, :, rb_i]
            d += sq_q[:, qa, None] + sq_r[:, :, rb_i] - (2.0 * sign) * cross[key]
        out[c] = np.maximum(d, 0.0) / len(cand)
    return np.where(valid[None], out, np.inf)


def _dtw(cost: FloatArray, lo: IntArray, start_hi: int) -> _Dtw:
    """Subsequence DTW over a band (see the module docstring, step 3).

    ``cost`` (C, I, W): cell (i, w) is query frame i against reference frame ``lo[i] + w``.
    The path starts in row 0 at a reference frame <= ``start_hi`` and ends anywhere in the
    last row; returns the per-candidate normalised costs and the best candidate's path.
    """
    n_c, n_i, width = cost.shape
    pad = 4
    big = np.inf
    d = np.full((n_c, n_i, width + 2 * pad), big)
    start = np.zeros((n_c, n_i, width + 2 * pad), dtype=np.int64)
    step = np.zeros((n_c, n_i, width), dtype=np.int8)
    cols = np.arange(width)
    cp = np.full((n_c, n_i, width + 2 * pad), big)
    cp[:, :, pad : pad + width] = cost

    j0 = lo[0] + cols
    d[:, 0, pad : pad + width] = np.where(j0 <= start_hi, 2.0 * cost[:, 0], big)
    start[:, 0, pad : pad + width] = j0
    for i in range(1, n_i):
        s1 = int(lo[i] - lo[i - 1])
        if not -pad + 2 < s1 < pad - 1:
            raise AssertionError("band moves too fast for the step pattern")
        here = cost[:, i]
        # (1,1): from (i-1, j-1)
        a = d[:, i - 1, pad + s1 - 1 : pad + s1 - 1 + width] + 2.0 * here
        # (1,2): from (i-1, j-2) through (i, j-1)
        b = (
            d[:, i - 1, pad + s1 - 2 : pad + s1 - 2 + width]
            + 2.0 * cp[:, i, pad - 1 : pad - 1 + width]
            + here
        )
        # Running minimum over the steps (cheaper than stacking and arg-minimising).
        best_v = a
        choice = np.zeros(a.shape, dtype=np.int8)
        src = start[:, i - 1, pad + s1 - 1 : pad + s1 - 1 + width].copy()
        better = b < best_v
        best_v = np.where(better, b, best_v)
        choice[better] = 1
        src = np.where(better, start[:, i - 1, pad + s1 - 2 : pad + s1 - 2 + width], src)
        if i >= 2:
            s2 = int(lo[i] - lo[i - 2])
            # (2,1): from (i-2, j-1) through (i-1, j)
            c = (
                d[:, i - 2, pad + s2 - 1 : pad + s2 - 1 + width]
                + 2.0 * cp[:, i - 1, pad + s1 : pad + s1 + width]
                + here
            )
            better = c < best_v
            best_v = np.where(better, c, best_v)
            choice[better] = 2
            src = np.where(better, start[:, i - 2, pad + s2 - 1 : pad + s2 - 1 + width], src)
        d[:, i, pad : pad + width] = best_v
        step[:, i] = choice
        start[:, i, pad : pad + width] = src

    last = d[:, -1, pad : pad + width]
    j_end = lo[-1] + cols
    weight = (n_i - 1) + (j_end[None, :] - start[:, -1, pad : pad + width]) + 2.0
    norm = np.where(np.isfinite(last), last / np.maximum(weight, 1.0), np.inf)
    w_end = np.argmin(norm, axis=1)
    per_cand = norm[np.arange(n_c), w_end]
    best = int(np.argmin(per_cand))
    if not np.isfinite(per_cand[best]):
        raise ValueError("no admissible warping path (sequences too different in length)")

    i, j = n_i - 1, int(lo[-1] + w_end[best])
    path = [(i, j)]
    while i > 0:
        s = int(step[best, i, j - lo[i]])
        if s == 0:
            i, j = i - 1, j - 1
        elif s == 1:
            path.append((i, j - 1))
            i, j = i - 1, j - 2
        else:
            path.append((i - 1, j))
            i, j = i - 2, j - 1
        path.append((i, j))
    return _Dtw(cost=per_cand, best=best, path=np.array(path[::-1], dtype=np.int64))


def _resample_cyclic(x: FloatArray, n: int) -> FloatArray:
    """A cyclic signal (M, k) resampled to n frames over the same cycle (linear, wrapping)."""
    m = x.shape[0]
    pos = np.arange(n) * (m / n)
    i0 = np.floor(pos).astype(np.int64)
    w = (pos - i0)[:, None]
    return np.asarray((1.0 - w) * x[i0 % m] + w * x[(i0 + 1) % m])


def _solve(
    human: FloatArray,
    clip: FloatArray,
    cands: list[list[tuple[int, int, float]]],
    cyclic: bool,
    band: float,
) -> _Dtw:
    """Banded subsequence DTW of a take signal against a clip signal (module docstring, 3).

    Cycle: rows = the take, columns = the clip tiled, path starting in the first cycle.
    Otherwise: rows = the clip, columns = the take, path starting anywhere in the take.
    Paths are (row, column) pairs.
    """
    n_grid, m = human.shape[0], clip.shape[0]
    if cyclic:
        half = max(8, int(np.ceil(band * n_grid)))
        tiles = int(np.ceil((n_grid + 2 * half) / m)) + 2
        # The band covers every start phase (one cycle) plus the drift either way.
        lo = np.arange(n_grid) - half
        width = m + 2 * half + 1
        flipped = [[(b, a, sg) for a, b, sg in c] for c in cands]  # query = the human
        cost = _band_cost(human, np.tile(clip, (tiles, 1)), lo, width, flipped)
        return _dtw(cost, lo, start_hi=m - 1)  # every phase is in the first cycle
    half = max(8, int(np.ceil(band * m)))
    # Nominal slope 1 (same tempo); a take shorter than the clip must be played slower.
    slope = min(1.0, (n_grid - 1) / max(m - 1, 1))
    lo = np.round(np.arange(m) * slope).astype(np.int64) - half
    width = max(n_grid - m, 0) + 2 * half + 1
    cost = _band_cost(clip, human, lo, width, cands)
    return _dtw(cost, lo, start_hi=max(n_grid - m, 0) + half)


def _per_frame(path: IntArray, key: int, n: int, first: int) -> FloatArray:
    """Mean of the other path coordinate for each value ``first .. first + n - 1`` of column
    ``key`` (every value occurs: the step pattern visits every row and column it crosses)."""
    k = path[:, key] - first
    other = path[:, 1 - key].astype(np.float64)
    sums = np.bincount(k, weights=other, minlength=n)[:n]
    counts = np.bincount(k, minlength=n)[:n]
    return np.asarray(sums / np.maximum(counts, 1))


def _monotone_smooth(x: FloatArray, sigma: float) -> FloatArray:
    """Gaussian low-pass (a positive kernel keeps monotone input monotone), then strictly
    increasing by a hair where the staircase left flats."""
    y = gaussian_filter1d(np.maximum.accumulate(x), sigma, mode="nearest") if sigma > 0 else x
    y = np.maximum.accumulate(y)
    eps = 1e-6 * (abs(y[-1] - y[0]) + 1.0) / max(len(y), 1)
    return np.asarray(y + eps * np.arange(len(y)))


# -- automatic warping -----------------------------------------------------------------------


@dataclass(frozen=True)
class WarpResult:
    """A take warped onto a clip.

    Attributes:
        positions: (M', 15, 3) the take at the clip's frames; frame k mimics clip frame
            ``k mod M`` (M' = M for a non-cyclic clip, ``repetitions * M`` for a cycle).
        time_map: (M',) take time (s) of each output frame.
        cost: normalised DTW cost of the winning path (mean squared z-score distance; 0 for
            identical signals, ~2 for unrelated ones).
        method: ``"dtw-prior"`` (with a :class:`MimicMap`) or ``"dtw-pca"``.
        repetitions: whole cycles in the result (1 for a non-cyclic clip).
    """

    positions: FloatArray
    time_map: FloatArray
    cost: float
    method: str
    repetitions: int = 1


def _clip_signal(clip_values: FloatArray, mask: FloatArray | None) -> tuple[FloatArray, IntArray]:
    """Masked, moving DOF columns of the clip, z-normalised; and the column indices."""
    v = np.asarray(clip_values, dtype=np.float64)
    if v.ndim != 2 or v.shape[0] < 2:
        raise ValueError(f"clip values must be (M >= 2, N), got {v.shape}")
    sel = np.ones(v.shape[1], dtype=bool) if mask is None else np.asarray(mask) > 0
    if sel.shape != (v.shape[1],):
        raise ValueError(f"mask has shape {sel.shape}, clip has {v.shape[1]} DOFs")
    sd = v.std(axis=0)
    sel &= sd > 1e-9 * (np.abs(v).max(initial=0.0) + 1.0)
    if not sel.any():
        raise ValueError("no masked DOF moves in the clip: nothing to align to")
    cols = np.nonzero(sel)[0]
    return _znorm(v[:, cols]), cols


def warp_auto(
    take_positions: FloatArray,
    take_fps: float,
    clip_values: FloatArray,
    clip_fps: float,
    mask: FloatArray | None = None,
    band: float = 0.15,
    *,
    cyclic: bool = True,
    prior: MimicMap | None = None,
    repetitions: int | None = None,
    smooth_frames: float = 2.0,
    max_components: int = 4,
) -> WarpResult:
    """Align a designer take to a creature clip automatically by DTW (see the module docstring).

    Args:
        take_positions: (T, 15, 3) the designer's take (NaNs allowed; filled for the signal).
        take_fps: the take's frame rate.
        clip_values: (M, N) DOF values of the clip (one cycle if ``cyclic``).
        clip_fps: the clip's frame rate.
        mask: (N,) DOFs to align on (> 0); default all. A cycle's mask is the natural choice.
        band: Sakoe-Chiba band half-width as a fraction of the query length (>= 8 frames).
        cyclic: the clip is one cycle of a repeated motion (take may start at any phase and
            cover several cycles); otherwise the whole clip is matched once inside the take.
        prior: per-DOF mimic map (:func:`fit_mimic_map`) giving the common signal a known sign;
            without it PCA components with sign flips are used (cycle phase may be ambiguous).
        repetitions: whole cycles wanted (default: as many as the take covers).
        smooth_frames: Gaussian sigma (clip frames) of the time map's low-pass.
        max_components: principal components of the common signal.

    Raises:
        ValueError: bad shapes, a still clip, or a take too short for one clip (cycle).
    """
    p = _check_positions(take_positions)
    take_fps = _check_fps(take_fps, "take fps")
    clip_fps = _check_fps(clip_fps, "clip fps")
    if not 0.0 <= band:
        raise ValueError(f"band must be non-negative, got {band}")
    clip_sig, cols = _clip_signal(clip_values, mask)
    m = clip_sig.shape[0]
    t_len = p.shape[0]
    take_dur = (t_len - 1) / take_fps
    min_take = (m / 2 if not cyclic else m) / clip_fps  # slope <= 2, or one cycle at 1x
    if t_len < 8 or take_dur < 0.5 * min_take:
        raise ValueError(
            f"take too short: {t_len} frames ({take_dur:.2f} s) for a "
            f"{'cycle' if cyclic else 'clip'} of {m} frames ({m / clip_fps:.2f} s)"
        )
    filled = _fill_nan(p)

    # Common signal: (T, d) on the take, (M, d) on the clip, z-normalised components.
    if prior is not None:
        n_dofs = np.asarray(clip_values).shape[1]
        if len(prior.rest) != n_dofs:
            raise ValueError(f"prior maps {len(prior.rest)} DOFs, clip has {n_dofs}")
        # Joints tagged by a DOF that moves in the clip: those the designer moves in synchrony.
        tagged = set(prior.tags[cols].tolist())
        sel = [g for g, j in enumerate(prior.joints) if int(j) in tagged]
        # Unmasked DOFs do not play the cycle: the designer mimics them at rest.
        only = np.zeros(n_dofs, dtype=bool)
        only[cols] = True
        played = np.where(only, np.asarray(clip_values, dtype=np.float64), prior.rest)
        pred = prior.predict(played, sel).reshape(m, -1)
        axes = _pca(pred, max_components)  # one projection for both: same space, same signs
        centre = pred.mean(axis=0)
        clip_pc = _znorm((pred - centre) @ axes)
        human = (prior.observe(filled, sel).reshape(t_len, -1) - centre) @ axes
        method = "dtw-prior"
    else:
        clip_pc = _znorm(clip_sig @ _pca(clip_sig, max_components))
        rel = to_root(filled).reshape(t_len, -1)
        human = rel @ _pca(rel, max_components)
        method = "dtw-pca"
    # Light low-pass against sensor jitter (about 1/15 s); the mimic itself is slower.
    human = gaussian_filter1d(human, max(take_fps / 30.0, 0.5), axis=0, mode="nearest")

    # Tempo: take seconds per clip second.
    rate = 1.0
    if cyclic:
        period_c = m / clip_fps
        try:
            rate = estimate_period(
                human, take_fps, _TEMPO_RANGE[0] * period_c, _TEMPO_RANGE[1] * period_c
            ) / period_c
        except ValueError:
            rate = 1.0  # no clear period: leave the tempo to the DTW's slope freedom
    dt = rate / clip_fps
    n_grid = int(np.floor(take_dur / dt + 1e-9)) + 1
    grid_t = np.arange(n_grid, dtype=np.float64) * dt
    human_g = _znorm(_resample(human, take_fps, grid_t))

    # Candidates, as (clip component, human component, sign) pairings: the prior's signal as
    # is; or every assignment of the leading clip components to leading human ones, both signs.
    if prior is not None:
        k = min(clip_pc.shape[1], human_g.shape[1])
        cands: list[list[tuple[int, int, float]]] = [[(a, a, 1.0) for a in range(k)]]
    else:
        kb = min(3, human_g.shape[1])
        ka = min(2, clip_pc.shape[1], kb)
        cands = [
            [(a, b, sg) for a, b, sg in zip(range(ka), perm, signs)]
            for perm in itertools.permutations(range(kb), ka)
            for signs in itertools.product((1.0, -1.0), repeat=ka)
        ]

    if len(cands) > 1:
        # Pick the pairing on a half-rate pass (a quarter of the work), then align at full rate.
        half_c = _resample_cyclic(clip_pc, max(4, m // 2)) if cyclic else clip_pc[::2]
        try:
            cands = [cands[_solve(human_g[::2], half_c, cands, cyclic, band).best]]
        except ValueError:
            pass  # too short to halve: decide at full rate
    res = _solve(human_g, clip_pc, cands, cyclic, band)
    if cyclic:
        j_s, j_e = int(res.path[0, 1]), int(res.path[-1, 1])
        span = j_e - j_s + 1
        take_idx = _per_frame(res.path, 1, span, j_s)
        k0 = int(np.ceil((j_s - _START_SLACK) / m)) * m
        k0 = max(k0, 0)
        avail = (j_e + 1 - k0) // m
        if avail < 1:
            raise ValueError(
                f"take too short: it covers {span / m:.2f} cycles of the {m}-frame clip but no "
                f"whole cycle from phase 0"
            )
        reps = avail if repetitions is None else int(repetitions)
        if reps < 1 or reps > avail:
            raise ValueError(f"take covers {avail} whole cycle(s), {repetitions} requested")
        frames = np.arange(j_s, j_e + 1)
        want = np.arange(k0, k0 + reps * m)
        smooth = _monotone_smooth(take_idx, smooth_frames)
        # Before j_s (at most the slack): continue with the average rate of the path.
        slope = (smooth[-1] - smooth[0]) / max(span - 1, 1)
        idx = np.interp(want, frames, smooth)
        idx = np.where(want < j_s, smooth[0] + (want - j_s) * slope, idx)
    else:
        reps = 1
        take_idx = _per_frame(res.path, 0, m, 0)
        idx = _monotone_smooth(take_idx, smooth_frames)
    times = np.clip(idx * dt, 0.0, take_dur)
    return WarpResult(
        positions=_interp_positions(p, take_fps, times),
        time_map=times,
        cost=float(res.cost[res.best]),
        method=method,
        repetitions=reps,
    )
