"""A parametric human body: 15 NiTE joint positions from a few interpretable pose parameters.

The body is a kinematic tree in the stack's convention (``puppetry.human``): metres, y up, the
sensor at the origin looking along +z, the performer facing the sensor (looking along -z), so the
performer's right is +x. A performer stands by default :data:`DEFAULT_DISTANCE_M` in front of the
sensor with the floor at :data:`FLOOR_Y`.

Body frame. With ``heading = 0`` the body's own axes coincide with the world's: x = the
performer's right, y = up, z = backwards (away from the sensor). ``heading`` rotates the whole
body about +y (right-hand rule), so a positive heading turns the performer towards their own
left (their forward direction gains a -x component).

Segment lengths are fractions of the stature, after Drillis & Contini's classic anthropometric
table (hip 0.53 H, knee 0.285 H, ankle 0.039 H, shoulder 0.82 H, upper arm 0.186 H), adapted to
where NiTE places its joints: the ``torso`` joint on the spine between the hips and the neck,
``hand`` near the palm, ``foot`` near the ankle, ``head`` at the centre of the skull. Proportions
are parameters, so presets can model children (big head, short legs) and broad or slim builds.

Pose parameters (:class:`Pose`, one array per parameter, vectorized over frames) and their sign
conventions, all angles in radians:

- ``root_x``, ``root_z``: horizontal position of the pelvis centre (metres, world);
- ``heading``: yaw of the whole body (see above);
- ``crouch``: metres the pelvis drops by bending both knees and hips (feet stay on the floor);
  negative values rise on the toes (everything lifts, feet included);
- ``sway``: lateral weight shift, metres towards the performer's right, with planted feet;
- ``spine_flex`` (+ leans forward), ``spine_bend`` (+ leans to the performer's right),
  ``spine_twist`` (+ turns the shoulders to the performer's left, like heading); the spine pivots
  at the pelvis, so a lean also moves the ``torso`` joint;
- ``neck_flex`` (+ nods down/forward), ``neck_bend`` (+ tilts to the right), ``neck_twist``
  (+ looks to the left);
- per shoulder girdle ``{side}_shoulder_raise`` (metres, + shrugs up) and ``{side}_shoulder_fwd``
  (metres, + protracts the shoulder forward, towards -z); these move the shoulder joint itself;
- per arm ``{side}_shoulder_flex`` (+ swings the arm forward/up in the sagittal plane, 0 =
  hanging, pi/2 = pointing forward), ``{side}_shoulder_abd`` (+ raises the arm sideways,
  outwards), ``{side}_shoulder_rot`` (+ internal rotation of the upper arm: a bent forearm sweeps
  towards the midline), ``{side}_elbow`` (+ bends; 0 = straight, clamped at 0);
- per leg ``{side}_hip_flex`` (+ swings the thigh forward), ``{side}_hip_abd`` (+ outwards),
  ``{side}_knee`` (+ bends, shank backwards; clamped at 0).

The pelvis height is not a parameter: it follows from the legs, so the lower foot rests on the
floor (a lifted or kicking leg lifts its foot, never the body), then ``crouch`` < 0 lifts.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from puppetry.human import INDEX, NUM_JOINTS
from puppetry.rotations import rot_x, rot_y, rot_z

FloatArray = NDArray[np.float64]

#: Floor height in the stack's frame (the sensor is about a metre above the floor).
FLOOR_Y = -1.0
#: Default distance of the performer's pelvis from the sensor along +z.
DEFAULT_DISTANCE_M = 2.5

SIDES: tuple[str, str] = ("left", "right")


def _apply(r: FloatArray, v: FloatArray) -> FloatArray:
    """Rotate vectors: r (T,3,3) times v (3,) or (T,3) -> (T,3)."""
    if v.ndim == 1:
        return np.einsum("tij,j->ti", r, v)
    return np.einsum("tij,tj->ti", r, v)


# -- pose parameters -------------------------------------------------------------------------------


def _zeros() -> FloatArray:
    return np.zeros(0)


@dataclass
class Pose:
    """Pose parameters over T frames; every field is a float array of shape (T,).

    See the module docstring for units and signs. Arithmetic on fields is plain numpy, so motion
    generators build a pose by adding offsets to :meth:`rest`.
    """

    root_x: FloatArray = field(default_factory=_zeros)
    root_z: FloatArray = field(default_factory=_zeros)
    heading: FloatArray = field(default_factory=_zeros)
    crouch: FloatArray = field(default_factory=_zeros)
    sway: FloatArray = field(default_factory=_zeros)
    spine_flex: FloatArray = field(default_factory=_zeros)
    spine_bend: FloatArray = field(default_factory=_zeros)
    spine_twist: FloatArray = field(default_factory=_zeros)
    neck_flex: FloatArray = field(default_factory=_zeros)
    neck_bend: FloatArray = field(default_factory=_zeros)
    neck_twist: FloatArray = field(default_factory=_zeros)
    left_shoulder_raise: FloatArray = field(default_factory=_zeros)
    left_shoulder_fwd: FloatArray = field(default_factory=_zeros)
    right_shoulder_raise: FloatArray = field(default_factory=_zeros)
    right_shoulder_fwd: FloatArray = field(default_factory=_zeros)
    left_shoulder_flex: FloatArray = field(default_factory=_zeros)
    left_shoulder_abd: FloatArray = field(default_factory=_zeros)
    left_shoulder_rot: FloatArray = field(default_factory=_zeros)
    left_elbow: FloatArray = field(default_factory=_zeros)
    right_shoulder_flex: FloatArray = field(default_factory=_zeros)
    right_shoulder_abd: FloatArray = field(default_factory=_zeros)
    right_shoulder_rot: FloatArray = field(default_factory=_zeros)
    right_elbow: FloatArray = field(default_factory=_zeros)
    left_hip_flex: FloatArray = field(default_factory=_zeros)
    left_hip_abd: FloatArray = field(default_factory=_zeros)
    left_knee: FloatArray = field(default_factory=_zeros)
    right_hip_flex: FloatArray = field(default_factory=_zeros)
    right_hip_abd: FloatArray = field(default_factory=_zeros)
    right_knee: FloatArray = field(default_factory=_zeros)

    def __post_init__(self) -> None:
        n = max(np.size(getattr(self, f.name)) for f in fields(self))
        for f in fields(self):
            v = np.asarray(getattr(self, f.name), dtype=np.float64)
            if v.size == 0:
                v = np.zeros(n)
            elif v.ndim == 0 or v.size == 1:
                v = np.full(n, float(v.reshape(-1)[0]))
            if v.shape != (n,):
                raise ValueError(f"pose parameter {f.name}: shape {v.shape}, expected ({n},)")
            setattr(self, f.name, v)

    @staticmethod
    def names() -> tuple[str, ...]:
        """The parameter names in declaration order."""
        return tuple(f.name for f in fields(Pose))

    @property
    def num_frames(self) -> int:
        return int(self.root_x.shape[0])

    @classmethod
    def zeros(cls, n: int) -> Pose:
        """All parameters zero: arms and legs straight down, at the sensor's origin."""
        return cls(**{name: np.zeros(n) for name in cls.names()})

    @classmethod
    def rest(cls, n: int, distance_m: float = DEFAULT_DISTANCE_M) -> Pose:
        """A relaxed standing pose held for ``n`` frames, ``distance_m`` in front of the sensor.

        Arms hang slightly forward and out with soft elbows, knees are soft: this is also the
        designer's mimicking rest pose, chosen so that every mimic movement (:mod:`.motion`) can
        go both ways from it (e.g. an elbow can still straighten, a knee can still extend).
        """
        p = cls.zeros(n)
        p.root_z[:] = distance_m
        p.crouch[:] = 0.02
        for side in SIDES:
            getattr(p, f"{side}_shoulder_flex")[:] = 0.15
            getattr(p, f"{side}_shoulder_abd")[:] = 0.12
            getattr(p, f"{side}_elbow")[:] = 0.35
        return p

    def copy(self) -> Pose:
        return Pose(**{name: getattr(self, name).copy() for name in self.names()})

    def as_array(self) -> FloatArray:
        """The parameters stacked as (T, P) in :meth:`names` order."""
        return np.stack([getattr(self, name) for name in self.names()], axis=1)

    @classmethod
    def from_array(cls, a: FloatArray) -> Pose:
        """Inverse of :meth:`as_array`."""
        a = np.asarray(a, dtype=np.float64)
        return cls(**{name: a[:, i].copy() for i, name in enumerate(cls.names())})

    @classmethod
    def concat(cls, poses: list[Pose]) -> Pose:
        """Poses one after the other in time."""
        return cls.from_array(np.concatenate([p.as_array() for p in poses], axis=0))

    def side(self, side: str, name: str) -> FloatArray:
        """Per-limb parameter ``name`` of ``side`` ("left"/"right"), e.g. ``side("left", "knee")``."""
        return getattr(self, f"{side}_{name}")  # type: ignore[no-any-return]


# -- the body ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Body:
    """A performer's body: stature in metres and proportions as fractions of it.

    ``leg`` is the hip-joint height, ``head`` the span from the neck joint to the top of the
    skull, ``shoulder_half``/``hip_half`` the lateral offsets of shoulder and hip joints from the
    midline, ``upper_arm``/``forearm`` the segment lengths shoulder-elbow and elbow-hand joint.
    """

    height_m: float = 1.75
    leg: float = 0.53
    head: float = 0.155
    shoulder_half: float = 0.105
    hip_half: float = 0.062
    upper_arm: float = 0.186
    forearm: float = 0.17
    name: str = "custom"

    #: Ankle (NiTE foot joint) height above the floor, fraction of stature.
    ANKLE: ClassVar[float] = 0.039

    def __post_init__(self) -> None:
        if not 0.5 <= self.height_m <= 2.5:
            raise ValueError(f"implausible height {self.height_m} m")
        if not 0.35 <= self.leg <= 0.6 or not 0.1 <= self.head <= 0.25:
            raise ValueError("implausible leg/head proportions")

    # Derived lengths in metres (properties, so a frozen body stays consistent).

    @property
    def thigh_m(self) -> float:
        return 0.5 * (self.leg - self.ANKLE) * self.height_m

    @property
    def shank_m(self) -> float:
        return 0.5 * (self.leg - self.ANKLE) * self.height_m

    @property
    def leg_m(self) -> float:
        """Hip joint to foot joint, straight."""
        return self.thigh_m + self.shank_m

    @property
    def ankle_m(self) -> float:
        return self.ANKLE * self.height_m

    @property
    def hip_height_m(self) -> float:
        return self.leg * self.height_m

    @property
    def neck_height_m(self) -> float:
        return (1.0 - self.head) * self.height_m

    @property
    def lower_trunk_m(self) -> float:
        """Pelvis centre to the torso joint (NiTE puts torso about 48% of the way to the neck)."""
        return 0.476 * (self.neck_height_m - self.hip_height_m)

    @property
    def trunk_m(self) -> float:
        """Pelvis centre to the neck joint."""
        return self.neck_height_m - self.hip_height_m

    @property
    def neck_to_head_m(self) -> float:
        return 0.58 * self.head * self.height_m

    @property
    def head_top_m(self) -> float:
        """Head joint to the top of the skull (the stature is measured to it)."""
        return self.head * self.height_m - self.neck_to_head_m

    @property
    def shoulder_drop_m(self) -> float:
        """Shoulder joints sit this far below the neck joint."""
        return 0.027 * self.height_m

    @property
    def upper_arm_m(self) -> float:
        return self.upper_arm * self.height_m

    @property
    def forearm_m(self) -> float:
        return self.forearm * self.height_m

    @property
    def shoulder_half_m(self) -> float:
        return self.shoulder_half * self.height_m

    @property
    def hip_half_m(self) -> float:
        return self.hip_half * self.height_m

    def bone_lengths(self) -> dict[str, float]:
        """Named segment lengths in metres (for checks and docs)."""
        return {
            "thigh": self.thigh_m,
            "shank": self.shank_m,
            "upper_arm": self.upper_arm_m,
            "forearm": self.forearm_m,
            "shoulder_width": 2.0 * self.shoulder_half_m,
            "hip_width": 2.0 * self.hip_half_m,
            "trunk": self.trunk_m,
            "neck_to_head": self.neck_to_head_m,
        }

    def scaled(self, height_m: float) -> Body:
        """The same proportions at another stature."""
        return dataclasses.replace(self, height_m=height_m)

    # -- kinematics --------------------------------------------------------------------------------

    def _leg_offsets(self, pose: Pose, side: str, crouch_angle: FloatArray) -> FloatArray:
        """Foot and knee offsets from the hip joint in the pelvis frame: (2, T, 3)."""
        sgn = 1.0 if side == "right" else -1.0
        flex = pose.side(side, "hip_flex") + crouch_angle
        knee = np.maximum(pose.side(side, "knee") + 2.0 * crouch_angle, 0.0)
        abd = pose.side(side, "hip_abd")
        r_thigh = rot_z(sgn * abd) @ rot_x(flex)
        down = np.array([0.0, -1.0, 0.0])
        knee_off = _apply(r_thigh, down * self.thigh_m)
        # The knee bends the shank backwards (+z in the thigh's frame).
        foot_off = knee_off + _apply(r_thigh @ rot_x(-knee), down * self.shank_m)
        return np.stack([knee_off, foot_off])

    def positions(self, pose: Pose) -> FloatArray:
        """Joint positions (T, 15, 3) in the stack's convention, in ``puppetry.human.JOINTS`` order."""
        n = pose.num_frames
        out = np.zeros((n, NUM_JOINTS, 3))
        r_pelvis = rot_y(pose.heading)

        # Crouching: hips flex by theta and knees by 2 theta keep each foot under its hip and drop
        # the hip by 2 l (1 - cos theta); invert that so ``crouch`` is metres of drop.
        half = 0.5 * self.leg_m
        drop = np.clip(pose.crouch, 0.0, 0.9 * self.leg_m)
        crouch_angle = np.arccos(np.clip(1.0 - drop / (2.0 * half), -1.0, 1.0))
        lift = np.maximum(-pose.crouch, 0.0)

        # Weight shift with planted feet: the pelvis moves sideways and each leg tilts to keep its
        # foot where it was (right leg adducts, left leg abducts for a shift to the right).
        # The tilt uses the crouched hip-foot distance, so feet stay put exactly for a plain
        # crouch (kicks and knee lifts on top move the foot anyway).
        reach = self.leg_m - drop
        shift = np.clip(pose.sway, -0.5 * reach, 0.5 * reach)
        tilt = np.arcsin(shift / reach)
        legs = pose.copy()
        legs.right_hip_abd = pose.right_hip_abd - tilt
        legs.left_hip_abd = pose.left_hip_abd + tilt

        offs = {s: self._leg_offsets(legs, s, crouch_angle) for s in SIDES}  # pelvis frame
        support = np.maximum(-offs["left"][1, :, 1], -offs["right"][1, :, 1])
        pelvis = np.zeros((n, 3))
        pelvis[:, 1] = FLOOR_Y + self.ankle_m + support + lift
        pelvis += _apply(r_pelvis, np.stack([shift, np.zeros(n), np.zeros(n)], axis=1))
        pelvis[:, 0] += pose.root_x
        pelvis[:, 2] += pose.root_z

        for side in SIDES:
            sgn = 1.0 if side == "right" else -1.0
            hip = pelvis + _apply(r_pelvis, np.array([sgn * self.hip_half_m, 0.0, 0.0]))
            out[:, INDEX[f"{side}_hip"]] = hip
            out[:, INDEX[f"{side}_knee"]] = hip + _apply(r_pelvis, offs[side][0])
            out[:, INDEX[f"{side}_foot"]] = hip + _apply(r_pelvis, offs[side][1])

        # The spine pivots at the pelvis: flex (forward = towards -z), lateral bend, then twist
        # about the bent spine's own axis.
        r_chest = (
            r_pelvis @ rot_x(-pose.spine_flex) @ rot_z(-pose.spine_bend) @ rot_y(pose.spine_twist)
        )
        up = np.array([0.0, 1.0, 0.0])
        out[:, INDEX["torso"]] = pelvis + _apply(r_chest, up * self.lower_trunk_m)
        neck = pelvis + _apply(r_chest, up * self.trunk_m)
        out[:, INDEX["neck"]] = neck
        r_head = r_chest @ rot_x(-pose.neck_flex) @ rot_z(-pose.neck_bend) @ rot_y(pose.neck_twist)
        out[:, INDEX["head"]] = neck + _apply(r_head, up * self.neck_to_head_m)

        down = -up
        for side in SIDES:
            sgn = 1.0 if side == "right" else -1.0
            girdle = np.stack(
                [
                    np.full(n, sgn * self.shoulder_half_m),
                    pose.side(side, "shoulder_raise") - self.shoulder_drop_m,
                    -pose.side(side, "shoulder_fwd"),
                ],
                axis=1,
            )
            shoulder = neck + _apply(r_chest, girdle)
            r_upper = (
                r_chest
                @ rot_z(sgn * pose.side(side, "shoulder_abd"))
                @ rot_x(pose.side(side, "shoulder_flex"))
                @ rot_y(sgn * pose.side(side, "shoulder_rot"))
            )
            elbow = shoulder + _apply(r_upper, down * self.upper_arm_m)
            # Elbow flexion brings the forearm forward (-z) when the arm hangs.
            r_fore = r_upper @ rot_x(np.maximum(pose.side(side, "elbow"), 0.0))
            hand = elbow + _apply(r_fore, down * self.forearm_m)
            out[:, INDEX[f"{side}_shoulder"]] = shoulder
            out[:, INDEX[f"{side}_elbow"]] = elbow
            out[:, INDEX[f"{side}_hand"]] = hand
        return out

    def rest_positions(self, distance_m: float = DEFAULT_DISTANCE_M) -> FloatArray:
        """Joint positions (15, 3) of the relaxed rest pose."""
        return self.positions(Pose.rest(1, distance_m))[0]

    def stature(self, positions: FloatArray) -> FloatArray:
        """Top-of-skull height above the floor for upright poses (T,) from positions (T, 15, 3)."""
        return positions[..., INDEX["head"], 1] + self.head_top_m - FLOOR_Y


#: Named bodies. "designer" is the paper's designer; the others model naive users of other sizes.
PRESETS: dict[str, Body] = {
    "designer": Body(height_m=1.75, name="designer"),
    "child": Body(
        height_m=1.30,
        leg=0.47,
        head=0.20,
        shoulder_half=0.098,
        hip_half=0.06,
        upper_arm=0.178,
        forearm=0.16,
        name="child",
    ),
    "tall": Body(height_m=1.95, leg=0.54, upper_arm=0.19, forearm=0.172, name="tall"),
    "short": Body(height_m=1.55, leg=0.52, name="short"),
    "broad": Body(height_m=1.80, shoulder_half=0.122, hip_half=0.072, name="broad"),
    "slim": Body(height_m=1.70, shoulder_half=0.094, hip_half=0.056, name="slim"),
}


def preset(name: str) -> Body:
    """A preset body by name; KeyError listing the presets otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise KeyError(f"no body preset {name!r}; presets: {', '.join(PRESETS)}") from None
