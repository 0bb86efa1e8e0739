"""Time warping of designer takes onto creature clips (puppetry.design.warp, paper section 4.1).

Ground truth: ``designer_takes`` are frame-aligned with their clips by construction (take frame
k mimics clip frame k mod M). Each test distorts such a take by a known smooth time warp
``w`` (distorted take time s -> original take time w(s)) and resamples it, so the right answer
for output frame k is the distorted time ``w^-1(k / fps)`` (plus whole cycles: for a cycle,
any start at a multiple of M is equally right).
"""

from __future__ import annotations

import time
from functools import cache

import numpy as np
import pytest

from puppetry.creatures import load_creature
from puppetry.design.warp import (
    MimicMap,
    WarpResult,
    _interp_positions,
    estimate_period,
    fit_mimic_map,
    peak_time_map,
    warp_auto,
    warp_by_peaks,
)
from puppetry.rig.model import Creature
from puppetry.rig.rom import rom_segments
from puppetry.synth.body import preset
from puppetry.synth.takes import designer_takes

BODY = preset("designer")
SEED = 1


@cache
def _setup(name: str) -> tuple[Creature, dict[str, np.ndarray], MimicMap]:
    creature = load_creature(name)
    takes = designer_takes(creature, BODY, np.random.default_rng(SEED))
    rom = creature.rom
    assert rom is not None
    prior = fit_mimic_map(takes["rom"].positions, rom.values, [d.tag for d in creature.dofs])
    return creature, {k: v.positions for k, v in takes.items()}, prior


def distort(
    pos: np.ndarray, fps: float, out_fps: float, start_s: float, tempo_amp: float = 0.22,
    mean: float = 1.05, wobble_s: float = 3.1, end_s: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resample ``pos`` (at ``fps``) along a smooth warp; returns (positions, s, w(s)).

    The original is played at a local rate of 1 / (mean + tempo_amp sin(...)) original seconds
    per second (0.83x .. 1.27x for the defaults), starting ``start_s`` into it, sampled at
    ``out_fps`` until ``end_s`` (default its end).
    """
    end = (len(pos) - 1) / fps if end_s is None else end_s
    s = np.arange(0.0, 4.0 * end + 1.0, 1.0 / out_fps)
    rate = 1.0 / (mean + tempo_amp * np.sin(2.0 * np.pi * s / wobble_s + 0.7))
    w = start_s + np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) / out_fps)])
    n = int(np.searchsorted(w, end, side="right"))
    return _interp_positions(pos, fps, w[:n]), s[:n], w[:n]


def cycle_error_frames(res: WarpResult, s: np.ndarray, w: np.ndarray, m: int, fps: float,
                       n_orig: int) -> float:
    """Mean |time map - truth| in clip frames, for the best whole-cycle start."""
    k = len(res.time_map)
    errs = []
    for k0 in range(0, n_orig - k + 1, m):
        true = np.interp((k0 + np.arange(k)) / fps, w, s)
        errs.append(np.mean(np.abs(true - res.time_map)) * fps)
    return float(min(errs))


# -- peaks -----------------------------------------------------------------------------------


def test_peak_time_map_piecewise_linear_and_extrapolated_with_average_rate() -> None:
    peaks = [(1.0, 0.5), (3.0, 1.5), (4.0, 2.5)]  # given out of clip order on purpose below
    tm = peak_time_map(peaks[::-1], clip_frames=31, clip_fps=10.0)
    assert tm[5] == pytest.approx(1.0) and tm[15] == pytest.approx(3.0)
    assert tm[10] == pytest.approx(2.0)  # halfway between the first two pairs
    assert tm[20] == pytest.approx(3.5)
    rate = (4.0 - 1.0) / (2.5 - 0.5)
    assert tm[0] == pytest.approx(1.0 - 0.5 * rate)
    assert tm[30] == pytest.approx(4.0 + 0.5 * rate)
    # one pair: a pure shift at rate 1
    assert np.allclose(np.diff(peak_time_map([(2.0, 1.0)], 5, 10.0)), 0.1)


def test_warp_by_peaks_recovers_the_aligned_take() -> None:
    creature, takes, _ = _setup("mammoth")
    clip = creature.clip("walk")
    m, fps = clip.num_frames, clip.fps
    orig = takes["walk"]
    dpos, s, w = distort(orig, fps, 25.0, start_s=0.4 * m / fps)
    # The designer marks the peaks and troughs of two curves, four marks per cycle: original
    # time o <-> distorted time w^-1(o).
    marks = np.arange(m, len(orig) - m // 2, m // 4) / fps
    peaks = [(float(np.interp(o, w, s)), float(o - m / fps)) for o in marks]
    reps = 2
    out = warp_by_peaks(dpos, 25.0, peaks, reps * m, fps)
    truth = orig[m : m + reps * m]
    err = np.linalg.norm(out - truth, axis=-1).mean()
    print(f"warp_by_peaks mean joint error {100 * err:.2f} cm")
    assert out.shape == (reps * m, 15, 3)
    assert err < 0.01
    # Not trivially true: the distorted take itself is far from the clip's timing.
    raw = dpos[: reps * m]
    assert np.linalg.norm(raw - truth[: len(raw)], axis=-1).mean() > 5 * err


def test_warp_by_peaks_rejects_non_monotone_pairs() -> None:
    pos = np.zeros((100, 15, 3))
    with pytest.raises(ValueError, match=r"not monotone.*pair 2.*take 1\.5 s.*pair 1"):
        warp_by_peaks(pos, 30.0, [(0.5, 0.1), (2.0, 1.0), (1.5, 1.5)], 60, 30.0)
    with pytest.raises(ValueError, match="same clip time"):
        warp_by_peaks(pos, 30.0, [(0.5, 1.0), (2.0, 1.0)], 60, 30.0)
    with pytest.raises(ValueError, match="at least one"):
        warp_by_peaks(pos, 30.0, [], 60, 30.0)


def test_warp_by_peaks_rejects_a_take_too_short_for_the_clip() -> None:
    pos = np.zeros((30, 15, 3))  # 0.97 s
    with pytest.raises(ValueError, match=r"take too short.*clip frames 33\.\.59"):
        warp_by_peaks(pos, 30.0, [(0.0, 0.0), (0.5, 0.5)], 60, 30.0)


# -- period ----------------------------------------------------------------------------------


def test_estimate_period_of_a_sinusoid_with_harmonic_and_noise() -> None:
    rng = np.random.default_rng(3)
    t = np.arange(400) / 30.0
    x = np.sin(2 * np.pi * t / 1.37) + 0.6 * np.sin(4 * np.pi * t / 1.37 + 1.0)
    x = np.stack([x, np.cos(2 * np.pi * t / 1.37)], axis=1) + 0.1 * rng.standard_normal((400, 2))
    assert estimate_period(x, 30.0) == pytest.approx(1.37, abs=0.02)
    # Bounds select among candidates; a range without a period is an error.
    assert estimate_period(x[:, 0], 30.0, 1.0, 2.0) == pytest.approx(1.37, abs=0.02)
    with pytest.raises(ValueError, match="no clear periodicity"):
        estimate_period(rng.standard_normal(400), 30.0)


def test_estimate_period_of_designer_cycle_takes() -> None:
    for name, clip_name in (("mammoth", "walk"), ("shark", "swim")):
        creature, takes, _ = _setup(name)
        clip = creature.clip(clip_name)
        pos = takes[clip_name]
        rel = (pos - pos[:, 8:9]).reshape(len(pos), -1)
        p = estimate_period(rel, clip.fps, 0.6 * clip.duration_s, 1.7 * clip.duration_s)
        assert p == pytest.approx(clip.duration_s, rel=0.03)


# -- automatic -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, clip_name, out_fps, start",
    [("mammoth", "walk", 30.0, 0.37), ("spider", "walk", 25.0, 0.61),
     ("shark", "swim", 30.0, 0.15)],
)
def test_warp_auto_recovers_cycle_time_maps(
    name: str, clip_name: str, out_fps: float, start: float
) -> None:
    creature, takes, prior = _setup(name)
    clip = creature.clip(clip_name)
    m, fps = clip.num_frames, clip.fps
    orig = takes[clip_name]
    dpos, s, w = distort(orig, fps, out_fps, start_s=start * m / fps)
    res = warp_auto(dpos, out_fps, clip.values, fps, clip.mask, prior=prior)
    err = cycle_error_frames(res, s, w, m, fps, len(orig))
    print(f"{name} {clip_name}: {res.repetitions} cycles, time map error {err:.2f} frames, "
          f"cost {res.cost:.3f}")
    assert res.method == "dtw-prior"
    assert res.repetitions >= 2 and res.positions.shape == (res.repetitions * m, 15, 3)
    assert err < 2.0
    assert np.all(np.diff(res.time_map) > 0)
    # The time map is smooth: no staircase (second differences well under a frame).
    assert np.abs(np.diff(res.time_map, 2)).max() * out_fps < 0.5
    # A constant shift by half a cycle (the PCA route's ambiguity) would be far worse.
    shifted = WarpResult(res.positions, res.time_map + 0.5 * m / fps, res.cost, res.method)
    assert cycle_error_frames(shifted, s, w, m, fps, len(orig)) > 5 * err


def test_warp_auto_without_prior_recovers_the_tempo_of_a_cycle() -> None:
    """PCA route on a cycle: the local tempo is right, even where the phase is ambiguous."""
    creature, takes, _ = _setup("mammoth")
    clip = creature.clip("walk")
    m, fps = clip.num_frames, clip.fps
    dpos, s, w = distort(takes["walk"], fps, 30.0, start_s=0.3 * m / fps, tempo_amp=0.3,
                         wobble_s=8.0)
    res = warp_auto(dpos, 30.0, clip.values, fps, clip.mask)
    assert res.method == "dtw-pca"
    # Output frame k points at original frame o_k = w(time_map[k]) * fps. Right tempo means
    # o_k - k is constant (whatever the constant, i.e. the phase).
    resid = np.interp(res.time_map, s, w) * fps - np.arange(len(res.time_map))
    print(f"PCA route: phase residual std {resid.std():.2f} frames, "
          f"phase {np.median(resid) % m:.1f} of {m}")
    assert resid.std() < 2.0
    # The same measure for a uniform resampling at the average tempo: the warp matters.
    uniform = np.linspace(res.time_map[0], res.time_map[-1], len(res.time_map))
    naive = np.interp(uniform, s, w) * fps - np.arange(len(uniform))
    assert naive.std() > 3 * resid.std()


@pytest.mark.parametrize("name, group", [("mammoth", 2), ("spider", 5)])
def test_warp_auto_recovers_a_rom_group(name: str, group: int) -> None:
    creature, takes, _ = _setup(name)
    rom = creature.rom
    assert rom is not None
    dofs, a, b = rom_segments(creature.dofs, rom.fps)[group]
    fps = rom.fps
    clip_values = rom.values[a:b]
    mask = np.zeros(creature.num_dofs)
    mask[dofs] = 1.0
    # The take starts early and ends late: the designer's neighbouring segments are in it.
    pad = 20
    window = takes["rom"][a - pad : b + pad]
    dpos, s, w = distort(window, fps, 30.0, start_s=0.0, wobble_s=1.7)
    res = warp_auto(dpos, 30.0, clip_values, fps, mask, cyclic=False)
    true = np.interp((pad + np.arange(b - a)) / fps, w, s)
    err = np.mean(np.abs(true - res.time_map)) * fps
    print(f"{name} ROM group {group}: time map error {err:.2f} frames, cost {res.cost:.3f}")
    assert res.positions.shape == (b - a, 15, 3) and res.repetitions == 1
    assert err < 2.0
    truth = takes["rom"][a:b]
    assert np.linalg.norm(res.positions - truth, axis=-1).mean() < 0.02


def test_warp_auto_rejects_a_take_shorter_than_a_cycle() -> None:
    creature, takes, prior = _setup("mammoth")
    clip = creature.clip("walk")
    short = takes["walk"][: clip.num_frames // 3]
    with pytest.raises(ValueError, match="take too short"):
        warp_auto(short, clip.fps, clip.values, clip.fps, clip.mask, prior=prior)
    almost = takes["walk"][: int(0.8 * clip.num_frames)]
    with pytest.raises(ValueError, match="take too short"):
        warp_auto(almost, clip.fps, clip.values, clip.fps, clip.mask, prior=prior)
    with pytest.raises(ValueError, match="whole cycle"):
        warp_auto(takes["walk"][:150], clip.fps, clip.values, clip.fps, clip.mask,
                  prior=prior, repetitions=5)


def test_warp_auto_runtime_600_frame_take_300_frame_clip() -> None:
    creature, takes, prior = _setup("mammoth")
    rom = creature.rom
    assert rom is not None
    clip_values = rom.values[:300]
    dpos, _, _ = distort(takes["rom"][:600], rom.fps, 30.0, 0.0)
    dpos = dpos[:600]
    assert len(dpos) == 600
    for pr in (None, prior):
        t0 = time.perf_counter()
        warp_auto(dpos, 30.0, clip_values, rom.fps, None, cyclic=False, prior=pr)
        el = time.perf_counter() - t0
        print(f"warp_auto 600x300 {'prior' if pr else 'pca'}: {1000 * el:.0f} ms")
    cycle = np.tile(creature.clip("trunk_swing").values, (3, 1))[:300]  # a 300-frame "cycle"
    t0 = time.perf_counter()
    warp_auto(dpos, 30.0, cycle, rom.fps, None, cyclic=True)
    print(f"warp_auto 600x300 cyclic pca: {1000 * (time.perf_counter() - t0):.0f} ms")


@pytest.mark.parametrize("name", ["mammoth", "spider"])
def test_warp_auto_rom_every_group(name: str) -> None:
    """Every DOF group's ROM segment, the take starting and ending 8 frames early/late."""
    creature, takes, _ = _setup(name)
    rom = creature.rom
    assert rom is not None
    fps, pad = rom.fps, 8
    errs = []
    for dofs, a, b in rom_segments(creature.dofs, fps):
        if a - pad < 0 or b + pad > rom.num_frames:
            continue
        mask = np.zeros(creature.num_dofs)
        mask[dofs] = 1.0
        dpos, s, w = distort(takes["rom"][a - pad : b + pad], fps, 30.0, 0.0, wobble_s=1.7)
        res = warp_auto(dpos, 30.0, rom.values[a:b], fps, mask, cyclic=False)
        true = np.interp((pad + np.arange(b - a)) / fps, w, s)
        errs.append(float(np.mean(np.abs(true - res.time_map)) * fps))
    print(f"{name} ROM groups: time map errors (frames) {np.round(errs, 1).tolist()}")
    assert len(errs) >= 10
    assert np.median(errs) < 2.0 and max(errs) < 4.0
