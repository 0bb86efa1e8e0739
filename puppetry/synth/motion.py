"""Motion generators: pose-parameter trajectories (:class:`~puppetry.synth.body.Pose`).

Mimicking a creature DOF (paper section 4.1). The designer tags each DOF with the most similar
human joint and, while mimicking, moves that body part in time with the DOF. The generative
model here makes that concrete:

1. The DOF's value is normalised to ``s`` in [-1, 1]: 0 at rest, +1 at ``upper``, -1 at
   ``lower`` (each side of rest scaled separately, as the ROM clip visits both extremes).
2. The tag picks a body region: ``arm`` (elbow/hand of one side), ``shoulder``, ``leg``
   (knee/foot of one side), ``hip``, ``head`` (head, neck) or ``torso``. Shoulder and hip tags
   get regions of their own because those joints only move when the shoulder girdle or the
   pelvis moves, not with the limb (the designer makes sure the tagged marker moves, sec. 4.1).
3. The DOF's kind and its axis pick a *movement* of that region (:data:`MOVEMENTS`). The axis is
   taken in world directions, through the creature's rest pose, and classified by its dominant
   component: ``rot_x``/``rot_y``/``rot_z`` for rotations, ``trans_x``/``trans_y``/``trans_z``
   for translations. Each class moves the region differently (e.g. an arm: rot_x swings it
   forward/back, rot_z raises it sideways, rot_y sweeps the bent forearm, trans_y lifts the
   hand, ...), so DOFs tagged to the same joint remain distinguishable by the features they move.
4. A movement is two sets of pose-parameter offsets, one reached at ``s = +1`` and one at
   ``s = -1``; the pose is the designer's rest pose plus ``s+ * pos + s- * neg`` (``s+``, ``s-``
   the positive and negative parts of ``s``), summed over all DOFs being mimicked. Both parts go
   the *opposite* way from rest, so the tagged joint's trajectory is monotonic in ``s``.

Movements are mirrored between sides (positive = outwards/forwards for both arms), so a
symmetric DOF pair, whose ROM segment moves both DOFs together, is mimicked with both limbs at
once and symmetrically. The sign of the creature's axis is ignored: only the feature mapping's
line fit (paper Eq. 2) needs to know it, and it recovers a negative slope as easily as a positive
one.

A cycle is mimicked the same way with every masked DOF at once (weighted by the mask), so a
quadruped walk whose legs are tagged to feet and hands becomes marching with arm swing, a shark
swim with its body tagged to the torso becomes a torso sway, and so on, whatever the creature.

Free motion mimics nothing: random smooth gestures, weight shifts, turns and walking in place at
random tempos, in segments of a few seconds; rest is an idle stand with sway and breathing.
Every random choice is drawn from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from puppetry.human import JOINTS
from puppetry.rig.model import Clip, Creature, Dof, FloatArray
from puppetry.synth.body import DEFAULT_DISTANCE_M, SIDES, Pose


@dataclass(frozen=True)
class Movement:
    """Pose-parameter offsets reached at s = +1 (``pos``) and at s = -1 (``neg``).

    Keys are :class:`Pose` field names; per-limb ones are written without their side
    (``"shoulder_flex"``) and get the side of the tagged joint.
    """

    pos: dict[str, float]
    neg: dict[str, float]


#: Per-limb parameter names (the rest are global).
LIMB_PARAMS: frozenset[str] = frozenset(
    {"shoulder_raise", "shoulder_fwd", "shoulder_flex", "shoulder_abd", "shoulder_rot", "elbow",
     "hip_flex", "hip_abd", "knee"}
)
#: Global parameters whose sign is mirrored for a left-side mimic (positive = outwards).
MIRRORED_GLOBALS: frozenset[str] = frozenset({"sway", "spine_bend", "heading"})

# Amplitudes are what a performer comfortably does (radians, metres): big enough to stand well
# clear of 1-2 cm sensor noise, small enough to stay in a plausible human range from rest.
MOVEMENTS: dict[tuple[str, str], Movement] = {
    # Arm: swing, raise sideways, sweep the forearm, and three hand translations.
    ("arm", "rot_x"): Movement({"shoulder_flex": 1.0}, {"shoulder_flex": -0.6}),
    ("arm", "rot_z"): Movement({"shoulder_abd": 0.9}, {"shoulder_abd": -0.35, "shoulder_flex": 0.1}),
    ("arm", "rot_y"): Movement(
        {"shoulder_rot": 0.8, "elbow": 0.6}, {"shoulder_rot": -0.6, "elbow": 0.6}
    ),
    ("arm", "trans_x"): Movement(
        {"shoulder_abd": 0.6, "elbow": -0.3}, {"shoulder_abd": -0.3, "shoulder_flex": 0.3}
    ),
    ("arm", "trans_y"): Movement(
        {"shoulder_flex": 0.9, "elbow": 0.8}, {"shoulder_flex": -0.15, "elbow": -0.3}
    ),
    ("arm", "trans_z"): Movement(
        {"shoulder_flex": 0.6, "elbow": -0.3}, {"shoulder_flex": -0.5, "elbow": 0.8}
    ),
    # Shoulder tag: the shoulder joint itself must move (paper 4.1: the tagged marker moves),
    # so the girdle shrugs or protracts, and the arm goes along.
    ("shoulder", "rot_x"): Movement(
        {"shoulder_fwd": 0.07, "shoulder_flex": 0.6}, {"shoulder_fwd": -0.05, "shoulder_flex": -0.4}
    ),
    ("shoulder", "rot_y"): Movement(
        {"shoulder_fwd": 0.07, "shoulder_abd": 0.7}, {"shoulder_fwd": -0.05, "shoulder_abd": -0.2}
    ),
    ("shoulder", "rot_z"): Movement(
        {"shoulder_raise": 0.06, "shoulder_abd": 0.6},
        {"shoulder_raise": -0.04, "shoulder_abd": -0.2},
    ),
    ("shoulder", "trans_x"): Movement(
        {"spine_bend": 0.15, "shoulder_abd": 0.4}, {"spine_bend": -0.15, "shoulder_abd": -0.2}
    ),
    ("shoulder", "trans_y"): Movement({"shoulder_raise": 0.07}, {"shoulder_raise": -0.04}),
    ("shoulder", "trans_z"): Movement({"shoulder_fwd": 0.07}, {"shoulder_fwd": -0.05}),
    # Hip tag: the hip joint rides on the pelvis, so the pelvis moves with the leg.
    ("hip", "rot_x"): Movement(
        {"hip_flex": 0.6, "root_z": -0.05}, {"hip_flex": -0.35, "root_z": 0.04}
    ),
    ("hip", "rot_y"): Movement({"heading": -0.5}, {"heading": 0.5}),
    ("hip", "rot_z"): Movement({"hip_abd": 0.4, "sway": 0.06}, {"hip_abd": -0.15, "sway": -0.06}),
    ("hip", "trans_x"): Movement({"sway": 0.1}, {"sway": -0.1}),
    ("hip", "trans_y"): Movement({"crouch": -0.05}, {"crouch": 0.2}),
    ("hip", "trans_z"): Movement({"root_z": -0.12}, {"root_z": 0.12}),
    # Leg: kick forward/back, out/in, lift the heel, lift the knee (marching), step.
    ("leg", "rot_x"): Movement({"hip_flex": 0.7}, {"hip_flex": -0.4}),
    ("leg", "rot_z"): Movement({"hip_abd": 0.55}, {"hip_abd": -0.2}),
    ("leg", "rot_y"): Movement({"knee": 1.3}, {"knee": -0.4, "hip_flex": 0.35}),
    ("leg", "trans_x"): Movement({"hip_abd": 0.45, "knee": 0.3}, {"hip_abd": -0.2}),
    # A foot cannot go below the floor: for "down" it paws backwards along the floor instead,
    # continuing the line of the knee lift (up and forward) the other way.
    ("leg", "trans_y"): Movement({"hip_flex": 0.9, "knee": 1.6}, {"hip_flex": -0.35}),
    ("leg", "trans_z"): Movement({"hip_flex": 0.5, "knee": 0.5}, {"hip_flex": -0.35}),
    # Torso: lean forward/back, sideways, twist; shift sideways, rise/crouch, step forward.
    ("torso", "rot_x"): Movement({"spine_flex": 0.45}, {"spine_flex": -0.2}),
    ("torso", "rot_z"): Movement({"spine_bend": 0.35}, {"spine_bend": -0.35}),
    # Twisting alone leaves the torso joint (on the spine's axis) in place: the hips sway too.
    ("torso", "rot_y"): Movement(
        {"spine_twist": 0.5, "sway": 0.06}, {"spine_twist": -0.5, "sway": -0.06}
    ),
    ("torso", "trans_x"): Movement({"sway": 0.12}, {"sway": -0.12}),
    ("torso", "trans_y"): Movement({"crouch": -0.06}, {"crouch": 0.25}),
    ("torso", "trans_z"): Movement(
        {"root_z": -0.15, "spine_flex": 0.1}, {"root_z": 0.15, "spine_flex": -0.05}
    ),
    # Head: nod, tilt, turn; move the head sideways, up/down, forward/back with the body.
    ("head", "rot_x"): Movement(
        {"neck_flex": 0.5, "spine_flex": 0.1}, {"neck_flex": -0.4, "spine_flex": -0.05}
    ),
    ("head", "rot_z"): Movement(
        {"neck_bend": 0.4, "spine_bend": 0.1}, {"neck_bend": -0.4, "spine_bend": -0.1}
    ),
    # Turning the head alone leaves the head joint (on the neck's axis) in place: a mimicker
    # looks round with the upper body, which carries the head sideways.
    ("head", "rot_y"): Movement(
        {"neck_twist": 0.8, "spine_twist": 0.2, "spine_bend": 0.15},
        {"neck_twist": -0.8, "spine_twist": -0.2, "spine_bend": -0.15},
    ),
    ("head", "trans_x"): Movement(
        {"spine_bend": 0.25, "neck_bend": -0.1}, {"spine_bend": -0.25, "neck_bend": 0.1}
    ),
    ("head", "trans_y"): Movement(
        {"neck_flex": -0.35, "crouch": -0.04}, {"neck_flex": 0.4, "crouch": 0.1}
    ),
    ("head", "trans_z"): Movement(
        {"spine_flex": 0.3, "neck_flex": -0.2}, {"spine_flex": -0.15, "neck_flex": 0.1}
    ),
}


@dataclass(frozen=True)
class Mimic:
    """How one DOF is mimicked: region, side ("left"/"right"/"" on the midline), axis class."""

    dof: str
    region: str
    side: str
    axis_class: str

    @property
    def movement(self) -> Movement:
        return MOVEMENTS[(self.region, self.axis_class)]


def region_of(tag: str) -> tuple[str, str]:
    """Body region and side of a human joint tag; unknown tags fall back to the torso."""
    if tag not in JOINTS:
        return "torso", ""
    side = ""
    base = tag
    for s in SIDES:
        if tag.startswith(s + "_"):
            side, base = s, tag[len(s) + 1 :]
    if base in ("shoulder", "hip"):
        return base, side
    if base in ("elbow", "hand"):
        return "arm", side
    if base in ("knee", "foot"):
        return "leg", side
    if base in ("head", "neck"):
        return "head", ""
    return "torso", ""


def axis_class(creature: Creature, dof: Dof) -> str:
    """``rot_x`` ... ``trans_z``: the DOF's kind and the dominant world axis at rest."""
    rest = creature.rig.rest_global()[creature.rig.index(dof.joint), :3, :3]
    world = rest @ np.asarray(dof.axis, dtype=np.float64)
    # Rig scale must not decide the axis, only its direction does.
    k = int(np.argmax(np.abs(world)))
    return f"{dof.kind}_{'xyz'[k]}"


def mimics(creature: Creature) -> list[Mimic]:
    """The mimic assignment of every DOF of ``creature``, in DOF order."""
    out = []
    for d in creature.dofs:
        region, side = region_of(d.tag)
        out.append(Mimic(d.name, region, side, axis_class(creature, d)))
    return out


def normalise(creature: Creature, values: FloatArray) -> FloatArray:
    """DOF values (T, N) to [-1, 1]: 0 at rest, +1 at upper, -1 at lower."""
    v = np.asarray(values, dtype=np.float64)
    rest, lo, up = creature.rest_values(), creature.lower(), creature.upper()
    off = v - rest
    # A one-sided range (rest at an extreme) has nothing to normalise on that side.
    span_up = np.where(up - rest > 1e-12, up - rest, 1.0)
    span_lo = np.where(rest - lo > 1e-12, rest - lo, 1.0)
    return np.clip(np.where(off >= 0.0, off / span_up, off / span_lo), -1.0, 1.0)


def add_movement(pose: Pose, mimic: Mimic, s: FloatArray, gain: float = 1.0) -> None:
    """Add the mimic movement for normalised signal ``s`` (T,) to ``pose`` in place."""
    mv = mimic.movement
    sp, sn = np.maximum(s, 0.0), np.maximum(-s, 0.0)
    # Limb parameters go to the tagged side; region_of always gives a limb a side, but a
    # side-less limb mimic (built by hand) moves both limbs alike rather than failing.
    sides = [mimic.side] if mimic.side else list(SIDES)
    for offsets, part in ((mv.pos, sp), (mv.neg, sn)):
        for name, amp in offsets.items():
            targets = [f"{side}_{name}" for side in sides] if name in LIMB_PARAMS else [name]
            # Mirror whole-body parameters for the left side, so "outwards" stays outwards.
            sign = -1.0 if name in MIRRORED_GLOBALS and mimic.side == "left" else 1.0
            for target in targets:
                field = getattr(pose, target)
                field += sign * gain * amp * part


def mimic_values(
    creature: Creature,
    values: FloatArray,
    rest: Pose,
    weights: FloatArray | None = None,
    gains: FloatArray | None = None,
) -> Pose:
    """The designer's mimic of DOF values (T, N): ``rest`` (T frames) plus every DOF's movement.

    ``weights`` (N,) in 0..1 scale each DOF's contribution (a cycle's mask; default all 1);
    ``gains`` (N,) are the performer's own amplitude per DOF (default 1).
    """
    v = np.asarray(values, dtype=np.float64)
    if v.shape[0] != rest.num_frames:
        raise ValueError(f"{v.shape[0]} frames of values for a {rest.num_frames}-frame rest pose")
    s = normalise(creature, v)
    n = creature.num_dofs
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64)
    g = np.ones(n) if gains is None else np.asarray(gains, dtype=np.float64)
    pose = rest.copy()
    for i, m in enumerate(mimics(creature)):
        if w[i] > 0.0:
            add_movement(pose, m, s[:, i], gain=float(w[i] * g[i]))
    return pose


def cycle_values(clip: Clip, n_frames: int, tempo: float = 1.0, phase: float = 0.0,
                 tempo_wobble: FloatArray | None = None) -> FloatArray:
    """A cyclic clip's values played for ``n_frames`` at ``tempo`` times its speed.

    ``phase`` in cycles is where playback starts; ``tempo_wobble`` (n_frames,) is a relative
    tempo modulation (e.g. 0.05 = 5 % faster at that frame). Interpolation is linear and wraps
    around, since a cycle's last frame leads back into its first.
    """
    m = clip.num_frames
    rate = tempo * (1.0 if tempo_wobble is None else 1.0 + np.asarray(tempo_wobble))
    rate = np.broadcast_to(rate, (n_frames,))
    # Clip frame index advanced per output frame; output and clip share the fps.
    pos = phase * m + np.concatenate([[0.0], np.cumsum(rate[:-1])]) if n_frames else np.zeros(0)
    i0 = np.floor(pos).astype(np.int64)
    w = (pos - i0)[:, None]
    a = clip.values[i0 % m]
    b = clip.values[(i0 + 1) % m]
    return (1.0 - w) * a + w * b


# -- smooth random signals -----------------------------------------------------------------------


def smooth_noise(n: int, fps: float, rng: np.random.Generator, bandwidth_hz: float) -> FloatArray:
    """Gaussian noise low-passed to about ``bandwidth_hz`` (n,), zero mean and unit std.

    Mean and std are normalised over the ``n`` samples, so a short window of very slow noise
    does not carry an offset (a tempo wobble must not change the average tempo).
    """
    if n == 0:
        return np.zeros(0)
    sigma = fps / (2.0 * np.pi * bandwidth_hz)  # Gaussian kernel whose -3 dB point is ~bandwidth
    pad = int(4 * sigma) + 1
    x = gaussian_filter1d(rng.standard_normal(n + 2 * pad), sigma)[pad : pad + n]
    x = x - x.mean()
    sd = float(np.std(x))
    return x / sd if sd > 0 else x


def idle(n: int, fps: float, rng: np.random.Generator, amplitude: float = 1.0,
         base: Pose | None = None) -> Pose:
    """Standing at rest: slow postural sway, breathing, small head and arm drift.

    Postural sway of quiet standing is about a centimetre at 0.1-0.5 Hz; breathing at about
    0.25 Hz moves the chest by a few millimetres. ``amplitude`` scales all of it.
    """
    pose = (base if base is not None else Pose.rest(n)).copy()
    a = amplitude
    pose.sway += 0.012 * a * smooth_noise(n, fps, rng, 0.3)
    pose.root_z += 0.008 * a * smooth_noise(n, fps, rng, 0.3)
    t = np.arange(n) / fps
    breath = 2 * np.pi * rng.uniform(0.2, 0.3)
    pose.spine_flex += 0.01 * a * np.sin(breath * t + rng.uniform(0, 2 * np.pi))
    pose.spine_bend += 0.01 * a * smooth_noise(n, fps, rng, 0.2)
    pose.neck_flex += 0.03 * a * smooth_noise(n, fps, rng, 0.3)
    pose.neck_twist += 0.04 * a * smooth_noise(n, fps, rng, 0.2)
    pose.heading += 0.015 * a * smooth_noise(n, fps, rng, 0.1)
    for side in SIDES:
        for name, amp in (("shoulder_flex", 0.03), ("shoulder_abd", 0.02), ("elbow", 0.04)):
            getattr(pose, f"{side}_{name}")[:] += amp * a * smooth_noise(n, fps, rng, 0.4)
    return pose


def _window(n: int, ramp: int) -> FloatArray:
    """1 inside, raised-cosine ramps of ``ramp`` frames at both ends (n,)."""
    w = np.ones(n)
    r = min(ramp, n // 2)
    if r > 0:
        e = 0.5 - 0.5 * np.cos(np.pi * np.arange(r) / r)
        w[:r] = e
        w[n - r :] = e[::-1]
    return w


ACTIVITIES: tuple[str, ...] = ("gesture", "weight_shift", "turn", "walk_in_place", "idle")


def free_motion(
    n: int,
    fps: float,
    rng: np.random.Generator,
    distance_m: float = DEFAULT_DISTANCE_M,
    segment_s: tuple[float, float] = (2.0, 6.0),
    activities: tuple[str, ...] = ACTIVITIES,
) -> Pose:
    """Motion that mimics nothing: a sequence of random activities of random length.

    Each segment (``segment_s`` seconds, uniform) draws one of ``activities`` uniformly and
    fades in and out over half a second, so consecutive segments overlap smoothly:

    - ``gesture``: every arm parameter and the head follow independent smooth noise (0.3-1.2 Hz);
    - ``weight_shift``: a slow sideways shift of 4-10 cm with a matching lean;
    - ``turn``: the body turns by up to 45 degrees towards a random side and back, head leading;
    - ``walk_in_place``: alternating knee lifts at 0.6-1.3 steps/s per leg with random height
      and random (possibly no) arm swing;
    - ``idle``: nothing beyond the sway that runs all along.

    Under it all the body idles, wanders slowly about its spot (+-15 cm) and drifts in heading.
    """
    pose = idle(n, fps, rng, amplitude=1.5, base=Pose.rest(n, distance_m))
    pose.root_x += 0.15 * smooth_noise(n, fps, rng, 0.05)
    pose.root_z += 0.15 * smooth_noise(n, fps, rng, 0.05)
    pose.heading += 0.15 * smooth_noise(n, fps, rng, 0.05)
    ramp = round(float(0.5 * fps))
    start = 0
    while start < n:
        length = round(float(rng.uniform(*segment_s) * fps))
        stop = min(n, start + length + ramp)
        seg = stop - start
        w = _window(seg, ramp)
        kind = activities[int(rng.integers(len(activities)))]
        sl = slice(start, stop)
        t = np.arange(seg) / fps
        if kind == "gesture":
            for side in SIDES:
                for name, amp in (
                    ("shoulder_flex", 0.6), ("shoulder_abd", 0.4), ("shoulder_rot", 0.4),
                    ("elbow", 0.5),
                ):
                    bw = rng.uniform(0.3, 1.2)
                    sig = smooth_noise(seg, fps, rng, bw)
                    # Flexions go mostly one way from rest: fold the noise to stay plausible.
                    if name in ("shoulder_flex", "elbow"):
                        sig = np.abs(sig)
                    getattr(pose, f"{side}_{name}")[sl] += amp * rng.uniform(0.3, 1.0) * sig * w
            pose.neck_twist[sl] += 0.3 * smooth_noise(seg, fps, rng, 0.5) * w
            pose.neck_flex[sl] += 0.15 * smooth_noise(seg, fps, rng, 0.5) * w
        elif kind == "weight_shift":
            amp = rng.uniform(0.04, 0.10) * rng.choice([-1.0, 1.0])
            sig = np.sin(2 * np.pi * rng.uniform(0.1, 0.3) * t + rng.uniform(0, 2 * np.pi))
            pose.sway[sl] += amp * sig * w
            pose.spine_bend[sl] += -1.5 * amp * sig * w
        elif kind == "turn":
            ang = rng.uniform(0.2, 0.8) * rng.choice([-1.0, 1.0])
            prof = np.sin(np.pi * np.arange(seg) / max(seg - 1, 1))
            pose.heading[sl] += ang * prof
            pose.neck_twist[sl] += 0.3 * ang * prof
        elif kind == "walk_in_place":
            f = rng.uniform(0.6, 1.3)
            ph = 2 * np.pi * f * t + rng.uniform(0, 2 * np.pi)
            lift = rng.uniform(0.3, 0.8)
            swing = rng.uniform(0.0, 0.6)
            for side, sgn in (("left", 1.0), ("right", -1.0)):
                up = np.maximum(sgn * np.sin(ph), 0.0)
                getattr(pose, f"{side}_hip_flex")[sl] += lift * up * w
                getattr(pose, f"{side}_knee")[sl] += 2.0 * lift * up * w
                # Arms swing opposite to the same-side leg.
                getattr(pose, f"{side}_shoulder_flex")[sl] += -sgn * swing * np.sin(ph) * w
        start += length
    return pose


def mimic_rom(creature: Creature, clip: Clip, rng: np.random.Generator,
              distance_m: float = DEFAULT_DISTANCE_M, sway: float = 0.5) -> Pose:
    """The designer's ROM take: the ROM clip mimicked frame by frame over an idle stand."""
    base = idle(clip.num_frames, clip.fps, rng, amplitude=sway,
                base=Pose.rest(clip.num_frames, distance_m))
    return mimic_values(creature, clip.values, base)


def mimic_cycle(
    creature: Creature,
    clip: Clip,
    n_frames: int,
    rng: np.random.Generator,
    rest: Pose | None = None,
    tempo: float = 1.0,
    phase: float = 0.0,
    gains: FloatArray | None = None,
    lags: FloatArray | None = None,
    tempo_wobble: FloatArray | None = None,
    sway: float = 0.5,
) -> Pose:
    """A cycle mimicked for ``n_frames``: every DOF of the clip's mask at once.

    ``lags`` (N,) delay each DOF's signal by a fraction of a cycle (a performer's imprecise
    coordination); ``gains`` scale each DOF's movement. The rest pose idles underneath.
    """
    if clip.mask is None:
        raise ValueError(f"clip {clip.name!r} has no mask; only cycles can be mimicked")
    base = idle(n_frames, clip.fps, rng, amplitude=sway,
                base=rest if rest is not None else Pose.rest(n_frames))
    if lags is None:
        values = cycle_values(clip, n_frames, tempo, phase, tempo_wobble)
    else:
        values = np.empty((n_frames, creature.num_dofs))
        for i in range(creature.num_dofs):
            values[:, i] = cycle_values(clip, n_frames, tempo, phase - float(lags[i]),
                                        tempo_wobble)[:, i]
    return mimic_values(creature, values, base, weights=clip.mask, gains=gains)
