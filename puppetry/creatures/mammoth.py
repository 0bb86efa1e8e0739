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

from puppetry.creatures.builder import CreatureBuilder, leg_stroke, rotation
from puppetry.rig.model import Creature, FloatArray

FUR = (0.42, 0.27, 0.16)
DARK_FUR = (0.30, 0.19, 0.11)
SKIN = (0.35, 0.30, 0.27)
IVORY = (0.93, 0.89, 0.78)
IVORY_TIP = (0.98, 0.96, 0.90)
DARK_SKIN = (0.24, 0.20, 0.18)
NAIL = (0.62, 0.58, 0.50)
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
    # Torso: one smooth loft from rump to withers (the shoulder hump of a mammoth), sloping
    # back, deep in the chest, instead of separate blobs.
    b.tube(
        "torso",
        "hips",
        [
            (0.0, 0.0, -0.95),
            (0.0, 0.08, -0.35),
            (0.0, 0.12, 0.5),
            (0.0, 0.3, 1.35),
            (0.0, 0.4, 2.1),
        ],
        [0.55, 0.88, 1.0, 1.0, 0.74],
        FUR,
        squash=(0.96, 1.0),
        belly=DARK_FUR,
        segments=28,
    )
    b.ellipsoid("withers", "chest", (0.0, 0.35, -0.1), (0.72, 0.78, 0.85), FUR, segments=24)
    # Head: a high domed skull over a deep face, lighter ears lying back along its sides.
    b.ellipsoid("skull", "head", (0.0, 0.12, 0.05), (0.46, 0.62, 0.5), FUR, segments=24, rings=14)
    b.ellipsoid("dome", "head", (0.0, 0.42, -0.08), (0.4, 0.44, 0.42), FUR)
    b.tube(  # the short neck, bending with the head
        "neck",
        "chest",
        [(0.0, 0.4, 0.3), (0.0, 0.35, 0.8), (0.0, 0.3, 1.2)],
        [0.72, 0.6, 0.45],
        FUR,
        squash=(0.75, 1.0),
        chain=["chest", "head"],
        segments=24,
    )
    b.ellipsoid("face", "head", (0.0, -0.28, 0.33), (0.32, 0.4, 0.28), SKIN)
    # Trunk: one tapering tube handed over along its three joints, a slight curl at the end.
    b.tube(
        "trunk",
        "trunk_base",
        [
            (0.0, 0.32, -0.08),
            (0.0, 0.0, 0.02),
            (0.0, -0.32, 0.06),
            (0.0, -0.6, 0.08),
            (0.0, -0.88, 0.08),
            (0.0, -1.15, 0.08),
            (0.0, -1.42, 0.13),
            (0.0, -1.58, 0.25),
        ],
        [0.27, 0.24, 0.2, 0.17, 0.145, 0.12, 0.1, 0.09],
        SKIN,
        chain=["trunk_base", "trunk_mid", "trunk_tip"],
        up=(0.0, 0.0, 1.0),
        squash=(1.0, 0.9),
        tip_color=DARK_SKIN,
        segments=16,
    )
    # Tusks: one rigid, curved piece each on the skull: out, down and forward, then sweeping
    # up and in, tips pointing towards each other.
    b.tube(
        "left_tusk",
        "head",
        [
            (0.2, -0.35, 0.3),
            (0.33, -0.85, 0.6),
            (0.45, -1.2, 1.1),
            (0.4, -1.1, 1.6),
            (0.18, -0.72, 1.85),
        ],
        [0.12, 0.115, 0.1, 0.075, 0.035],
        IVORY,
        start="flat",
        end="point",
        rigid=True,
        tip_color=IVORY_TIP,
        segments=12,
        mirror=True,
    )
    # Ears: big flat lobes hinged at their front edge (the ear joint), lying back along the
    # side of the head; rigid, so a flap swings the whole ear like a door.
    b.ellipsoid(
        "left_ear_flap",
        "left_ear",
        (0.16, -0.22, -0.4),
        (0.44, 0.58, 0.07),
        EAR,
        orientation=rotation((0, 1, 0), 68.0),
        rigid=True,
        segments=22,
        rings=8,
        mirror=True,
    )
    b.tube(
        "tail_hair",
        "tail",
        [(0, 0.05, 0.1), (0, -0.25, -0.08), (0, -0.6, -0.15), (0, -0.78, -0.18)],
        [0.1, 0.07, 0.05, 0.08],
        DARK_FUR,
        segments=10,
    )
    for leg, knee, foot, top in (
        ("left_shoulder", "left_front_knee", "left_front_foot", 0.4),
        ("left_hip", "left_hind_knee", "left_hind_foot", 0.42),
    ):
        # A column from inside the body to a flat sole on the ground, bending at the knee.
        k = b.point(knee, (0, 0, 0)) - b.point(leg, (0, 0, 0))
        f = b.point(foot, (0, 0, 0)) - b.point(leg, (0, 0, 0))
        b.tube(
            f"{leg}_leg",
            leg,
            [
                (0.0, 0.2, 0.0),
                (0.0, -0.1, 0.0),
                tuple(0.5 * k),
                tuple(k),
                tuple(0.5 * (k + f)),
                tuple(f),
                (f[0], f[1] - 0.3, f[2]),
            ],
            [top, top - 0.04, 0.34, 0.3, 0.27, 0.28, 0.31],
            FUR,
            start="round",
            end="flat",
            chain=[leg, knee, foot],
            segments=20,
            mirror=True,
        )
        for n, dx in enumerate((-0.16, 0.0, 0.16)):  # toenails round the front of the sole
            b.ellipsoid(
                f"{foot}_nail{n + 1}",
                foot,
                (dx, -0.24, float(np.sqrt(0.3**2 - dx**2)) + 0.01),
                (0.07, 0.06, 0.05),
                NAIL,
                rigid=True,
                segments=10,
                rings=6,
                mirror=True,
            )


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
