"""Synthetic takes: :class:`~puppetry.performance.Performance` objects for tests and the demo.

Generative model of a take: a motion generator (:mod:`.motion`) produces pose parameters per
frame, a :class:`~puppetry.synth.body.Body` turns them into the 15 joint positions, and the
sensor model (:mod:`.noise`) adds jitter, dropouts, tracking losses and limb swaps. Every random
choice comes from the generator passed in; the same seed gives the same take, bit for bit.

- :func:`designer_takes`: the paper's designer (section 4.1). One ROM take mimicking the
  creature's ROM clip, and one take per cycle repeating it ``repetitions`` times; all at the
  clip's fps and frame-aligned with it (frame ``k`` of a cycle take mimics clip frame
  ``k mod M``), i.e. what the paper obtains after time-warping the designer's recording onto the
  clip. The designer stands at the default spot facing the sensor; light noise (jitter only)
  plus a faint idle sway, since the designer re-records bad takes.
- :func:`naive_user_take`: a naive user (section 6) mimicking a cycle from the guidelines, at
  their own ``tempo`` (1 = the clip's speed), ``amplitude`` (1 = the designer's) and ``style``,
  standing ``distance_m`` from the sensor, ``offset_m`` to the side and turned ``yaw_deg``
  towards their own left, starting at a random phase, with full sensor noise.

  ``style`` in [0, 1] is how idiosyncratic the user's mimic is. At 0 the user copies the
  designer exactly (up to tempo and amplitude). Larger values randomise, with spreads
  proportional to ``style``: each DOF's gain (log-normal, sd 0.35 style), each DOF's phase lag
  (uniform within +-0.1 style cycles), a slow tempo wobble (sd 8 % style), the user's own rest
  pose (arm, elbow and knee offsets, sd 0.15 style rad) and the idle sway (1 + 2 style times).
- :func:`free_motion_take`: someone moving about without mimicking anything (gestures, weight
  shifts, turns, walking in place at random tempos; see :func:`.motion.free_motion`).
- :func:`rest_take`: standing at rest with idle sway (the rest-pose tuning take, section 5).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from puppetry.performance import Performance
from puppetry.rig.model import Creature
from puppetry.synth import motion
from puppetry.synth.body import DEFAULT_DISTANCE_M, SIDES, Body, Pose, preset
from puppetry.synth.noise import NoiseConfig, NoiseLog, apply_noise


def render(
    body: Body,
    pose: Pose,
    fps: float,
    rng: np.random.Generator,
    noise: NoiseConfig,
    source: str,
    info: dict[str, str] | None = None,
) -> tuple[Performance, NoiseLog]:
    """Pose parameters to a noisy :class:`Performance` (and the noise model's event log)."""
    clean = body.positions(pose)
    pos, conf, log = apply_noise(clean, fps, noise, rng)
    perf = Performance(
        times_s=np.arange(pose.num_frames) / fps,
        positions=pos,
        conf=conf,
        source=source,
        fps=fps,
        info={"body": body.name, "height_m": f"{body.height_m:.3f}", **(info or {})},
    )
    return perf, log


def designer_takes(
    creature: Creature,
    body: Body,
    rng: np.random.Generator,
    repetitions: int = 4,
    noise: NoiseConfig | None = None,
) -> dict[str, Performance]:
    """One designer take per clip of ``creature``, keyed by clip name.

    The ROM take has exactly the ROM clip's frames; a cycle take has ``repetitions`` times the
    cycle's frames, frame ``k`` mimicking clip frame ``k mod M``.
    """
    cfg = noise if noise is not None else NoiseConfig.light()
    out: dict[str, Performance] = {}
    for clip in creature.clips:
        if clip.role == "rom":
            pose = motion.mimic_rom(creature, clip, rng)
            reps = 1
        else:
            reps = repetitions
            pose = motion.mimic_cycle(creature, clip, reps * clip.num_frames, rng)
        out[clip.name], _ = render(
            body, pose, clip.fps, rng, cfg,
            source=f"synth:designer:{creature.name}:{clip.name}",
            info={"creature": creature.name, "clip": clip.name, "role": clip.role,
                  "repetitions": str(reps)},
        )
    return out


def designer_cycle_takes(creature: Creature, seed: int, seconds: float = 10.0,
                         body: str = "designer") -> tuple[dict[str, NDArray[np.float64]], NDArray[np.float64]]:
    """A synthetic designer's session from one seed: per cycle clip, a take of at least 4
    repetitions and about ``seconds`` (positions, frames x 15 x 3), and a 10 s rest take's
    positions. What the classifier's tests and ``bench_classifier`` train on."""
    rng = np.random.default_rng(seed)
    des = preset(body)
    takes: dict[str, NDArray[np.float64]] = {}
    for clip in creature.cycles:
        reps = max(4, math.ceil(seconds * clip.fps / clip.num_frames))
        takes[clip.name] = designer_takes(creature, des, rng, repetitions=reps)[clip.name].positions
    return takes, rest_take(des, 10.0, rng).positions


def naive_user_take(
    creature: Creature,
    cycle_name: str,
    body: Body,
    rng: np.random.Generator,
    tempo: float = 1.0,
    amplitude: float = 1.0,
    style: float = 0.3,
    seconds: float = 5.0,
    distance_m: float = DEFAULT_DISTANCE_M,
    offset_m: float = 0.0,
    yaw_deg: float = 0.0,
    noise: NoiseConfig | None = None,
) -> Performance:
    """A naive user mimicking cycle ``cycle_name`` for ``seconds`` (see the module docstring)."""
    clip = creature.clip(cycle_name)
    if clip.role != "cycle":
        raise ValueError(f"clip {cycle_name!r} is not a cycle")
    if not 0.0 <= style <= 1.0:
        raise ValueError(f"style must lie in 0..1, got {style}")
    if tempo <= 0.0 or amplitude < 0.0:
        raise ValueError("tempo must be positive and amplitude non-negative")
    fps = clip.fps
    n = round(float(seconds * fps))
    nd = creature.num_dofs
    gains = amplitude * np.exp(0.35 * style * rng.standard_normal(nd))
    lags = 0.1 * style * rng.uniform(-1.0, 1.0, nd)
    wobble = 0.08 * style * motion.smooth_noise(n, fps, rng, 0.2)
    rest = Pose.rest(n, distance_m)
    rest.root_x += offset_m
    rest.heading += np.deg2rad(yaw_deg)
    for side in SIDES:
        for name in ("shoulder_flex", "shoulder_abd", "elbow", "knee"):
            getattr(rest, f"{side}_{name}")[:] += 0.15 * style * rng.standard_normal()
    pose = motion.mimic_cycle(
        creature, clip, n, rng, rest=rest, tempo=tempo, phase=float(rng.uniform()),
        gains=gains, lags=lags, tempo_wobble=wobble, sway=0.5 * (1.0 + 2.0 * style),
    )
    perf, _ = render(
        body, pose, fps, rng, noise if noise is not None else NoiseConfig.full(),
        source=f"synth:user:{creature.name}:{cycle_name}",
        info={"creature": creature.name, "clip": cycle_name, "tempo": f"{tempo:g}",
              "amplitude": f"{amplitude:g}", "style": f"{style:g}",
              "distance_m": f"{distance_m:g}", "offset_m": f"{offset_m:g}",
              "yaw_deg": f"{yaw_deg:g}"},
    )
    return perf


def free_motion_take(
    body: Body,
    seconds: float,
    rng: np.random.Generator,
    fps: float = 30.0,
    distance_m: float = DEFAULT_DISTANCE_M,
    noise: NoiseConfig | None = None,
) -> Performance:
    """Free motion mimicking nothing for ``seconds`` (the classifier's None class)."""
    n = round(float(seconds * fps))
    pose = motion.free_motion(n, fps, rng, distance_m=distance_m)
    perf, _ = render(body, pose, fps, rng, noise if noise is not None else NoiseConfig.full(),
                     source="synth:free")
    return perf


def rest_take(
    body: Body,
    seconds: float,
    rng: np.random.Generator,
    fps: float = 30.0,
    distance_m: float = DEFAULT_DISTANCE_M,
    noise: NoiseConfig | None = None,
) -> Performance:
    """Standing at rest (the designer's mimicking rest pose) with idle sway."""
    n = round(float(seconds * fps))
    pose = motion.idle(n, fps, rng, base=Pose.rest(n, distance_m))
    perf, _ = render(body, pose, fps, rng, noise if noise is not None else NoiseConfig.full(),
                     source="synth:rest")
    return perf
