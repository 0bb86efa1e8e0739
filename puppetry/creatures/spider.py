"""A giant spider: cephalothorax, abdomen, palps and eight legs.

Body about 0.6 m up, facing +z, leg tips on y = 0. A designer has four limbs for eight legs,
so each side's legs share that side's limb markers front to back: leg 1 = hand, leg 2 = elbow,
leg 3 = knee, leg 4 = foot; the palps go to the shoulders, the body to torso and neck.

Cycles: ``walk`` (the alternating tetrapod gait of spiders: legs L1, R2, L3, R4 swing together,
in antiphase with R1, L2, R3, L4), ``wave`` (front legs raised and waving, a threat display)
and ``bob`` (the body dips and rises with the leg tips kept on the ground).
"""

from __future__ import annotations

import numpy as np

from puppetry.creatures.builder import CreatureBuilder, envelope, leg_stroke, rotation
from puppetry.rig.model import Creature, FloatArray

CARAPACE = (0.22, 0.16, 0.12)
ABDOMEN = (0.30, 0.20, 0.12)
MARK = (0.75, 0.55, 0.20)
LEG = (0.26, 0.19, 0.14)
JOINT_BAND = (0.55, 0.40, 0.20)
EYE = (0.05, 0.05, 0.05)

#: Leg direction, degrees from straight ahead (+z) towards the creature's left (+x).
LEG_ANGLES = (35.0, 70.0, 110.0, 145.0)
#: Leg length factors front to back (front and hind legs longest, as in many spiders).
LEG_SCALE = (1.2, 1.0, 0.95, 1.1)
LEG_TAGS = ("left_hand", "left_elbow", "left_knee", "left_foot")
HIP_HEIGHT = 0.58
FEMUR = (0.32, 0.42)  # rise and reach of the femur (before the leg's scale on the reach)
TIBIA = (-0.9, 0.5)  # drop and reach of the tibia, the drop bringing the tip to the ground

#: The tetrapod groups: each swings as one, the two in antiphase.
TETRAPOD_A = ("left_leg1", "right_leg2", "left_leg3", "right_leg4")
TETRAPOD_B = ("right_leg1", "left_leg2", "right_leg3", "left_leg4")


def _reach(i: int) -> float:
    """Horizontal distance from hip to tip of leg ``i`` (0-based) at rest."""
    return (FEMUR[1] + TIBIA[1]) * LEG_SCALE[i]


def _skeleton(b: CreatureBuilder) -> None:
    b.joint("body", None, (0.0, HIP_HEIGHT + 0.02, 0.05))
    b.joint("abdomen", "body", (0.0, 0.06, -0.26))
    b.joint("left_palp", "body", (0.07, -0.04, 0.26), mirror=True)
    for i, angle in enumerate(LEG_ANGLES):
        a = np.radians(angle)
        s = LEG_SCALE[i]
        # Hip frames turned so local +z points out along the leg; swing and lift are then
        # rotations about the frame's y and x whatever the leg's direction.
        b.joint(
            f"left_leg{i + 1}",
            "body",
            (0.17 * np.sin(a), -0.02, 0.17 * np.cos(a)),
            orientation=rotation((0, 1, 0), angle),
            mirror=True,
        )
        b.joint(
            f"left_leg{i + 1}_knee", f"left_leg{i + 1}", (0.0, FEMUR[0], FEMUR[1] * s), mirror=True
        )


def _body(b: CreatureBuilder) -> None:
    b.ellipsoid("cephalothorax", "body", (0.0, 0.02, 0.05), (0.22, 0.12, 0.27), CARAPACE)
    b.ellipsoid("abdomen", "abdomen", (0.0, 0.08, -0.36), (0.3, 0.26, 0.4), ABDOMEN)
    b.ellipsoid("abdomen_mark", "abdomen", (0.0, 0.3, -0.36), (0.12, 0.05, 0.22), MARK)
    b.ellipsoid(
        "left_eye",
        "body",
        (0.05, 0.12, 0.28),
        (0.035, 0.035, 0.035),
        EYE,
        segments=8,
        rings=5,
        mirror=True,
    )
    # Chelicerae with their fangs: hard, curving down and back, rigid on the body.
    b.spike(
        "left_fang",
        "body",
        [(0.045, 0.0, 0.29), (0.05, -0.08, 0.35), (0.04, -0.16, 0.34), (0.025, -0.2, 0.3)],
        [0.045, 0.04, 0.025, 0.01],
        CARAPACE,
        segments=8,
        tip_color=EYE,
    )
    b.capsule(
        "left_palp",
        "left_palp",
        (0, 0, 0),
        (0.04, 0.02, 0.22),
        0.035,
        LEG,
        0.025,
        segments=8,
        mirror=True,
        rigid=True,  # exoskeleton: each segment is hard
    )
    for i in range(4):
        s = LEG_SCALE[i]
        leg, knee = f"left_leg{i + 1}", f"left_leg{i + 1}_knee"
        b.capsule(
            f"{leg}_femur",
            leg,
            (0, 0, 0),
            (0, FEMUR[0], FEMUR[1] * s),
            0.055,
            LEG,
            0.045,
            segments=10,
            mirror=True,
            rigid=True,
        )
        b.ellipsoid(
            f"{leg}_band",
            knee,
            (0, 0, 0),
            (0.055, 0.055, 0.055),
            JOINT_BAND,
            segments=8,
            rings=5,
            mirror=True,
        )
        b.capsule(
            f"{leg}_tibia",
            knee,
            (0, 0, 0),
            (0, TIBIA[0], TIBIA[1] * s),
            0.045,
            LEG,
            0.015,
            segments=10,
            mirror=True,
            rigid=True,
        )
        # A small dark claw at the tip, curving down to the ground.
        t = np.array([0.0, TIBIA[0], TIBIA[1] * s])
        d = t / np.linalg.norm(t)
        b.spike(
            f"{leg}_claw",
            knee,
            [t - 0.05 * d, t + 0.01 * d, t + np.array([0.0, -0.012, 0.03])],
            [0.018, 0.012, 0.004],
            EYE,
        )


def _dofs(b: CreatureBuilder) -> None:
    b.dof("body_bob", "body", "trans", (0, 1, 0), -0.2, 0.12, tag="torso")
    b.dof("body_pitch", "body", "rot", (-1, 0, 0), -0.3, 0.3, tag="neck")  # + = front up
    b.dof("body_yaw", "body", "rot", (0, 1, 0), -0.35, 0.35, tag="torso")
    b.dof("abdomen_pitch", "abdomen", "rot", (1, 0, 0), -0.4, 0.5, tag="torso")  # + = raised
    b.dof("abdomen_yaw", "abdomen", "rot", (0, 1, 0), -0.35, 0.35, tag="torso")
    b.dof(
        "left_palp_lift",
        "left_palp",
        "rot",
        (-1, 0, 0),
        -0.3,
        0.9,
        tag="left_shoulder",
        mirror=True,
    )
    for i in range(4):
        leg = f"left_leg{i + 1}"
        # swing + = the leg turns forward; lift + = the leg rises about the hip.
        b.dof(f"{leg}_swing", leg, "rot", (0, -1, 0), -0.45, 0.45, tag=LEG_TAGS[i], mirror=True)
        b.dof(
            f"{leg}_lift",
            leg,
            "rot",
            (-1, 0, 0),
            -0.25,
            1.3 if i == 0 else 0.8,
            tag=LEG_TAGS[i],
            mirror=True,
        )


def _walk(phase: FloatArray) -> dict[str, FloatArray]:
    out: dict[str, FloatArray] = {}
    for group, touchdown in ((TETRAPOD_A, 0.0), (TETRAPOD_B, 0.5)):
        # Duty 0.5: each tetrapod is down exactly while the other is in the air.
        swing, lift = leg_stroke(phase, touchdown, 0.5)
        for leg in group:
            out[f"{leg}_swing"] = 0.32 * swing
            out[f"{leg}_lift"] = 0.3 * lift
    out["body_bob"] = 0.015 * np.cos(4.0 * np.pi * phase)  # twice per cycle, once per step
    return out


def _wave(phase: FloatArray) -> dict[str, FloatArray]:
    two = 2.0 * np.pi * phase
    return {
        "left_leg1_lift": 0.9 + 0.3 * np.sin(2.0 * two),
        "right_leg1_lift": 0.9 + 0.3 * np.sin(2.0 * two + np.pi),
        "left_leg1_swing": 0.3 * np.sin(two),
        "right_leg1_swing": -0.3 * np.sin(two),
        "left_palp_lift": 0.4 + 0.3 * np.sin(two + 0.5 * np.pi),
        "right_palp_lift": 0.4 + 0.3 * np.sin(two - 0.5 * np.pi),
        "body_pitch": 0.15 + 0.05 * np.sin(two),
    }


def _bob(phase: FloatArray) -> dict[str, FloatArray]:
    dip = -0.14 * envelope(phase)  # body down and back up
    out: dict[str, FloatArray] = {
        "body_bob": dip,
        "abdomen_pitch": 0.25 * np.sin(2.0 * np.pi * phase),
    }
    for i in range(4):
        # Lifting each leg about its hip by about dip/reach keeps its tip on the ground.
        lift = np.arcsin(np.clip(-dip / _reach(i), -1.0, 1.0))
        out[f"left_leg{i + 1}_lift"] = lift
        out[f"right_leg{i + 1}_lift"] = lift
    return out


def build() -> Creature:
    """The spider, generated deterministically."""
    b = CreatureBuilder("spider")
    _skeleton(b)
    _body(b)
    _dofs(b)
    b.cycle("walk", 1.0, _walk)
    b.cycle("wave", 2.0, _wave)
    b.cycle("bob", 1.6, _bob)
    return b.build()
