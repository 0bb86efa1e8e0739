"""The woolly mammoth: a quadruped with a trunk, tusks, ears and a short tail.

About 3 m at the shoulder, facing +z, feet on y = 0. DOF tags follow what a designer mimicking
a mammoth would move: the arms are the front legs (swing = hand, knee = elbow), the legs are the
hind legs (swing = knee, knee = foot), the right arm doubles as the trunk, shoulder shrugs flap
the ears, and body, tail and bob go to the torso.

Cycles: ``walk`` (a lateral-sequence walk: left hind, left fore, right hind, right fore, a
quarter cycle apart, as elephants walk), ``trunk_swing`` (trunk only) and ``ear_flap`` (ears only).
"""

from __future__ import annotations

import numpy as np

from puppetry.creatures.builder import CreatureBuilder, leg_stroke
from puppetry.rig.model import Creature, FloatArray

FUR = (0.42, 0.27, 0.16)
DARK_FUR = (0.30, 0.19, 0.11)
SKIN = (0.35, 0.30, 0.27)
IVORY = (0.93, 0.89, 0.78)
TOE = (0.25, 0.22, 0.20)
EAR = (0.58, 0.42, 0.30)  # lighter than the coat, so the ears read against the head

#: Touchdown phase of each foot in the lateral-sequence walk (quarter-cycle spacing).
WALK_TOUCHDOWN = {"left_hind": 0.0, "left_front": 0.25, "right_hind": 0.5, "right_front": 0.75}
WALK_DUTY = 0.65  # elephants keep each foot down about two thirds of the cycle


def _skeleton(b: CreatureBuilder) -> None:
    b.joint("hips", None, (0.0, 2.45, -0.9))
    b.joint("chest", "hips", (0.0, 0.25, 1.8))
    b.joint("head", "chest", (0.0, 0.3, 1.1))
    b.joint("trunk_base", "head", (0.0, -0.5, 0.5))
    b.joint("trunk_mid", "trunk_base", (0.0, -0.6, 0.08))
    b.joint("trunk_tip", "trunk_mid", (0.0, -0.55, 0.0))
    b.joint("left_ear", "head", (0.42, 0.12, -0.05), mirror=True)
    b.joint("tail", "hips", (0.0, 0.05, -0.85))
    b.joint("left_shoulder", "chest", (0.6, -0.35, 0.1), mirror=True)
    b.joint("left_front_knee", "left_shoulder", (0.0, -1.05, 0.0), mirror=True)
    b.joint("left_front_foot", "left_front_knee", (0.0, -1.0, 0.05), mirror=True)
    b.joint("left_hip", "hips", (0.55, -0.2, -0.1), mirror=True)
    b.joint("left_hind_knee", "left_hip", (0.0, -0.95, 0.08), mirror=True)
    b.joint("left_hind_foot", "left_hind_knee", (0.0, -1.0, -0.05), mirror=True)


def _body(b: CreatureBuilder) -> None:
    b.ellipsoid("belly", "hips", (0.0, 0.05, 0.9), (0.92, 0.98, 1.7), FUR, belly=DARK_FUR)
    b.ellipsoid("withers", "chest", (0.0, 0.12, 0.0), (0.85, 0.95, 0.9), FUR)
    b.ellipsoid("rump", "hips", (0.0, -0.05, -0.2), (0.8, 0.8, 0.75), FUR)
    b.ellipsoid("skull", "head", (0.0, 0.08, 0.05), (0.48, 0.66, 0.52), FUR)
    b.capsule("trunk_upper", "trunk_base", (0, 0.25, 0.0), (0, -0.6, 0.08), 0.26, SKIN, 0.2)
    b.capsule("trunk_lower", "trunk_mid", (0, 0, 0), (0, -0.55, 0), 0.2, SKIN, 0.14)
    b.capsule("trunk_end", "trunk_tip", (0, 0, 0), (0, -0.4, 0.12), 0.14, SKIN, 0.1)
    # Tusks: two curved segments each, rigid on the head.
    b.capsule(
        "left_tusk_root",
        "head",
        (0.25, -0.45, 0.35),
        (0.4, -1.2, 0.85),
        0.1,
        IVORY,
        0.08,
        mirror=True,
    )
    b.capsule(
        "left_tusk_tip",
        "head",
        (0.4, -1.2, 0.85),
        (0.22, -1.05, 1.45),
        0.08,
        IVORY,
        0.04,
        mirror=True,
    )
    # Ears: flat lobes hinged at their front edge, lying back along the side of the head.
    b.capsule(
        "left_ear_flap",
        "left_ear",
        (0.06, -0.05, -0.12),
        (0.1, -0.45, -0.3),
        0.34,
        EAR,
        0.26,
        squash=(0.16, 1.0),
        up=(0.0, 0.0, 1.0),
        mirror=True,
    )
    b.capsule("tail_hair", "tail", (0, 0, 0), (0, -0.7, -0.15), 0.09, DARK_FUR, 0.05)
    for leg, knee, foot in (
        ("left_shoulder", "left_front_knee", "left_front_foot"),
        ("left_hip", "left_hind_knee", "left_hind_foot"),
    ):
        b.capsule(f"{leg}_upper", leg, (0, 0.1, 0), (0, -1.0, 0.0), 0.36, FUR, 0.3, mirror=True)
        b.capsule(f"{knee}_lower", knee, (0, 0, 0), (0, -0.85, 0.05), 0.3, FUR, 0.28, mirror=True)
        # Feet joints sit 0.3 m up; the round pad reaches the ground.
        b.capsule(f"{foot}_pad", foot, (0, 0.05, 0.0), (0, -0.01, 0.04), 0.29, TOE, mirror=True)


def _dofs(b: CreatureBuilder) -> None:
    b.dof("body_bob", "hips", "trans", (0, 1, 0), -0.12, 0.08, tag="torso")
    b.dof("body_roll", "hips", "rot", (0, 0, 1), -0.12, 0.12, tag="torso")
    b.dof("head_pitch", "head", "rot", (-1, 0, 0), -0.35, 0.3, tag="head")  # + = head up
    b.dof("head_yaw", "head", "rot", (0, 1, 0), -0.45, 0.45, tag="head")  # + = to its left
    b.dof("trunk_yaw", "trunk_base", "rot", (0, 1, 0), -0.6, 0.6, tag="right_hand")
    # Trunk pitches: + curls the trunk forward and up.
    b.dof("trunk_base_pitch", "trunk_base", "rot", (-1, 0, 0), -0.4, 1.1, tag="right_elbow")
    b.dof("trunk_mid_pitch", "trunk_mid", "rot", (-1, 0, 0), -0.3, 1.0, tag="right_hand")
    b.dof("trunk_tip_curl", "trunk_tip", "rot", (-1, 0, 0), -0.3, 1.2, tag="right_hand")
    # + swings the ear's back edge outward (about the ear's front edge).
    b.dof(
        "left_ear_flap", "left_ear", "rot", (0, -1, 0), -0.1, 1.0, tag="left_shoulder", mirror=True
    )
    b.dof("tail_swing", "tail", "rot", (0, 1, 0), -0.6, 0.6, tag="torso")
    b.dof("tail_lift", "tail", "rot", (1, 0, 0), -0.2, 0.9, tag="torso")  # + = tail up, back
    # Legs: swing + = foot forward; knee + = flexes the lower leg back (the foot lifts).
    b.dof(
        "left_front_swing",
        "left_shoulder",
        "rot",
        (-1, 0, 0),
        -0.5,
        0.5,
        tag="left_hand",
        mirror=True,
    )
    b.dof(
        "left_front_knee",
        "left_front_knee",
        "rot",
        (1, 0, 0),
        -0.05,
        1.2,
        tag="left_elbow",
        mirror=True,
    )
    b.dof("left_hind_swing", "left_hip", "rot", (-1, 0, 0), -0.5, 0.5, tag="left_knee", mirror=True)
    b.dof(
        "left_hind_knee",
        "left_hind_knee",
        "rot",
        (1, 0, 0),
        -0.05,
        1.1,
        tag="left_foot",
        mirror=True,
    )


def _walk(phase: FloatArray) -> dict[str, FloatArray]:
    out: dict[str, FloatArray] = {}
    for leg, touchdown in WALK_TOUCHDOWN.items():
        swing, lift = leg_stroke(phase, touchdown, WALK_DUTY)
        front = "front" in leg
        out[f"{leg}_swing"] = (0.3 if front else 0.28) * swing
        out[f"{leg}_knee"] = (0.85 if front else 0.6) * lift
    two = 2.0 * np.pi * phase
    out["body_bob"] = -0.025 * (1.0 - np.cos(2.0 * two))  # lowest twice a cycle, mid-stance
    out["body_roll"] = 0.05 * np.sin(two)  # weight shifts over the side in stance
    out["tail_swing"] = 0.25 * np.sin(two + 0.8)
    out["head_pitch"] = 0.04 * np.sin(2.0 * two)
    return out


def _trunk_swing(phase: FloatArray) -> dict[str, FloatArray]:
    two = 2.0 * np.pi * phase
    # A pendulum: the trunk curls up at either end of its sideways swing, the tip lagging.
    return {
        "trunk_yaw": 0.45 * np.sin(two),
        "trunk_base_pitch": 0.12 + 0.12 * -np.cos(2.0 * two),
        "trunk_mid_pitch": 0.15 + 0.15 * -np.cos(2.0 * two - 0.5),
        "trunk_tip_curl": 0.3 + 0.3 * -np.cos(2.0 * two - 1.0),
    }


def _ear_flap(phase: FloatArray) -> dict[str, FloatArray]:
    flap = 0.35 * (1.0 - np.cos(2.0 * np.pi * phase))  # 0 .. 0.7, both ears together
    return {"left_ear_flap": flap, "right_ear_flap": flap}


def build() -> Creature:
    """The mammoth, generated deterministically."""
    b = CreatureBuilder("mammoth")
    _skeleton(b)
    _body(b)
    _dofs(b)
    b.cycle("walk", 2.4, _walk)
    b.cycle("trunk_swing", 3.0, _trunk_swing)
    b.cycle("ear_flap", 1.6, _ear_flap)
    return b.build()
