"""A theropod dinosaur: a biped with a tilted, near-horizontal torso and a long tail.

Hips about 2.1 m up, facing +z, toes on y = 0. The designer's mapping is the obvious one for a
biped: human legs drive its legs (hip swing = knee marker, knee and ankle = foot marker), the
arms its small arms, head and neck their namesakes; pelvis and tail go to the torso, whose sway
a performer uses for the tail.

Cycles: ``walk`` (alternating legs, the pelvis yawing with the stride and the tail swinging
against it, as a counterbalance), ``run`` (shorter stance with a flight phase, torso pitched
forward) and ``roar`` (head up, jaw open, a shake).
"""

from __future__ import annotations

import numpy as np

from puppetry.creatures.builder import CreatureBuilder, envelope, leg_stroke
from puppetry.rig.model import Creature, FloatArray

HIDE = (0.36, 0.45, 0.28)
BELLY = (0.78, 0.74, 0.58)
STRIPE = (0.27, 0.33, 0.20)
CLAW = (0.20, 0.18, 0.16)
MOUTH = (0.55, 0.25, 0.22)
TOOTH = (0.92, 0.89, 0.80)

TAIL_YAWS = ("tail_base_yaw", "tail_mid_yaw", "tail_tip_yaw")


def _skeleton(b: CreatureBuilder) -> None:
    b.joint("pelvis", None, (0.0, 2.1, 0.0))
    b.joint("chest", "pelvis", (0.0, 0.18, 1.1))  # the torso rises ~9 degrees to the front
    b.joint("neck", "chest", (0.0, 0.25, 0.45))
    b.joint("head", "neck", (0.0, 0.45, 0.35))
    b.joint("jaw", "head", (0.0, -0.12, 0.05))
    b.joint("tail_base", "pelvis", (0.0, 0.05, -0.6))
    b.joint("tail_mid", "tail_base", (0.0, -0.05, -0.9))
    b.joint("tail_tip", "tail_mid", (0.0, -0.1, -0.9))
    b.joint("left_shoulder", "chest", (0.28, -0.25, 0.22), mirror=True)
    b.joint("left_elbow", "left_shoulder", (0.03, -0.32, 0.06), mirror=True)
    b.joint("left_hip", "pelvis", (0.32, -0.1, 0.0), mirror=True)
    b.joint("left_knee", "left_hip", (0.03, -0.85, 0.35), mirror=True)
    b.joint("left_ankle", "left_knee", (0.0, -0.8, -0.45), mirror=True)
    b.joint("left_toe", "left_ankle", (0.0, -0.28, 0.15), mirror=True)


def _body(b: CreatureBuilder) -> None:
    b.capsule(
        "torso",
        "pelvis",
        (0.0, 0.0, -0.15),
        (0.0, 0.12, 1.15),
        0.6,
        HIDE,
        0.48,
        squash=(0.85, 1.0),
        belly=BELLY,
    )
    b.capsule("neck", "neck", (0.0, -0.1, -0.05), (0.0, 0.42, 0.3), 0.3, HIDE, 0.24, belly=BELLY)
    b.capsule(
        "skull",
        "head",
        (0.0, 0.05, -0.05),
        (0.0, 0.0, 0.8),
        0.3,
        HIDE,
        0.17,
        squash=(0.8, 1.0),
        belly=BELLY,
    )
    b.capsule(
        "jaw", "jaw", (0.0, -0.02, -0.05), (0.0, -0.05, 0.78), 0.17, MOUTH, 0.1, squash=(0.85, 0.7)
    )
    b.ellipsoid(
        "left_eye_ridge", "head", (0.17, 0.18, 0.18), (0.08, 0.06, 0.12), STRIPE, mirror=True
    )
    # Tail: one tube tapering to a point, bending smoothly along its three joints.
    b.tube(
        "tail",
        "tail_base",
        [
            (0.0, 0.0, 0.25),
            (0.0, -0.02, -0.4),
            (0.0, -0.05, -0.9),
            (0.0, -0.1, -1.35),
            (0.0, -0.15, -1.8),
            (0.0, -0.2, -2.25),
            (0.0, -0.25, -2.75),
        ],
        [0.45, 0.4, 0.3, 0.23, 0.16, 0.1, 0.03],
        HIDE,
        squash=(0.8, 1.0),
        chain=["tail_base", "tail_mid", "tail_tip"],
        end="point",
        belly=BELLY,
        tip_color=STRIPE,
        segments=18,
    )
    b.capsule(
        "left_upper_arm",
        "left_shoulder",
        (0, 0, 0),
        (0.03, -0.32, 0.06),
        0.07,
        HIDE,
        0.06,
        mirror=True,
    )
    b.capsule(
        "left_forearm", "left_elbow", (0, 0, 0), (0.0, -0.1, 0.28), 0.06, HIDE, 0.04, mirror=True
    )
    b.capsule(
        "left_thigh",
        "left_hip",
        (0, 0.05, -0.05),
        (0.03, -0.85, 0.35),
        0.3,
        HIDE,
        0.2,
        squash=(0.8, 1.0),
        up=(0, 0, 1),
        mirror=True,
    )
    b.capsule("left_shin", "left_knee", (0, 0, 0), (0.0, -0.8, -0.45), 0.17, HIDE, 0.1, mirror=True)
    b.capsule(
        "left_foot", "left_ankle", (0, 0, 0), (0.0, -0.28, 0.15), 0.1, HIDE, 0.08, mirror=True
    )
    for dx, name in ((-0.09, "inner"), (0.0, "mid"), (0.09, "outer")):
        b.capsule(
            f"left_toe_{name}",
            "left_toe",
            (dx * 0.3, 0.0, 0.0),
            (dx, -0.04, 0.32),
            0.06,
            HIDE,
            0.035,
            mirror=True,
        )
        # A hooked claw on each toe, rigid on the toe bone.
        b.spike(
            f"left_toe_{name}_claw",
            "left_toe",
            [(dx, -0.01, 0.3), (dx * 1.05, 0.0, 0.4), (dx * 1.1, -0.05, 0.47)],
            [0.035, 0.025, 0.008],
            CLAW,
            segments=8,
        )
    for k, dx in enumerate((-0.025, 0.025)):  # two fingers, each with a claw
        b.spike(
            f"left_hand_claw{k + 1}",
            "left_elbow",
            [(dx, -0.1, 0.27), (dx, -0.13, 0.34), (dx, -0.19, 0.37)],
            [0.022, 0.016, 0.005],
            CLAW,
        )
    # Teeth along both jaws: short cones, rigid on the skull and on the jaw.
    for k in range(6):
        t = 0.18 + 0.1 * k
        half = 0.2 * (1.0 - 0.55 * (t - 0.18) / 0.5)  # the snout narrows to the front
        b.spike(
            f"left_upper_tooth{k + 1}",
            "head",
            [(half, -0.13, t), (half, -0.21, t + 0.01)],
            [0.022, 0.004],
            TOOTH,
        )
        b.spike(
            f"left_lower_tooth{k + 1}",
            "jaw",
            [(0.85 * half, 0.0, t - 0.04), (0.85 * half, 0.07, t - 0.03)],
            [0.018, 0.004],
            TOOTH,
        )


def _dofs(b: CreatureBuilder) -> None:
    b.dof("pelvis_bob", "pelvis", "trans", (0, 1, 0), -0.15, 0.08, tag="torso")
    b.dof("pelvis_yaw", "pelvis", "rot", (0, 1, 0), -0.3, 0.3, tag="torso")
    b.dof("chest_pitch", "chest", "rot", (-1, 0, 0), -0.35, 0.3, tag="neck")  # + = rears up
    b.dof("neck_pitch", "neck", "rot", (-1, 0, 0), -0.5, 0.5, tag="neck")
    b.dof("head_pitch", "head", "rot", (-1, 0, 0), -0.5, 0.5, tag="head")
    b.dof("head_yaw", "head", "rot", (0, 1, 0), -0.6, 0.6, tag="head")
    b.dof("jaw_open", "jaw", "rot", (1, 0, 0), 0.0, 0.8, tag="head")
    b.dof(
        "left_arm_swing",
        "left_shoulder",
        "rot",
        (-1, 0, 0),
        -0.6,
        0.8,
        tag="left_elbow",
        mirror=True,
    )
    b.dof(
        "left_elbow_bend", "left_elbow", "rot", (-1, 0, 0), -0.3, 1.0, tag="left_hand", mirror=True
    )
    # Leg: swing + = thigh forward; knee + = flexes (shin back); ankle + = toes up.
    b.dof("left_hip_swing", "left_hip", "rot", (-1, 0, 0), -0.6, 0.7, tag="left_knee", mirror=True)
    b.dof("left_knee_bend", "left_knee", "rot", (1, 0, 0), -0.4, 1.0, tag="left_foot", mirror=True)
    b.dof(
        "left_ankle_bend", "left_ankle", "rot", (-1, 0, 0), -0.7, 0.8, tag="left_foot", mirror=True
    )
    # Tail: yaw + = towards its left; lift + = up.
    b.dof("tail_base_yaw", "tail_base", "rot", (0, 1, 0), -0.4, 0.4, tag="torso")
    b.dof("tail_mid_yaw", "tail_mid", "rot", (0, 1, 0), -0.4, 0.4, tag="torso")
    b.dof("tail_tip_yaw", "tail_tip", "rot", (0, 1, 0), -0.5, 0.5, tag="torso")
    b.dof("tail_lift", "tail_base", "rot", (1, 0, 0), -0.3, 0.4, tag="torso")


def _gait(phase: FloatArray, duty: float, scale: float) -> dict[str, FloatArray]:
    """Alternating legs, pelvis yaw with the stride and the tail counter-swinging."""
    out: dict[str, FloatArray] = {}
    swings = {}
    for side, touchdown in (("left", 0.0), ("right", 0.5)):
        swing, lift = leg_stroke(phase, touchdown, duty)
        swings[side] = swing
        out[f"{side}_hip_swing"] = 0.42 * scale * swing
        out[f"{side}_knee_bend"] = 0.1 + 0.65 * scale * lift  # stance knee stays a bit flexed
        # The foot rolls: toes up before touchdown, down at push-off.
        out[f"{side}_ankle_bend"] = 0.25 * swing * scale - 0.35 * lift * scale
        out[f"{side}_arm_swing"] = -0.12 * swing  # small arms swing against their leg
    # Stride difference: + when the left leg is forward. Positive pelvis yaw would turn the
    # left hip back, so the pelvis yaws by -stride (the forward leg's hip leads), and the tail
    # yaws the other way (+stride): the counter-swing that balances the turning hips.
    stride = 0.5 * (swings["left"] - swings["right"])
    out["pelvis_yaw"] = -0.1 * scale * stride
    lag = np.roll(stride, round(0.04 * len(phase)))  # each tail segment slightly behind
    out["tail_base_yaw"] = 0.12 * scale * stride
    out["tail_mid_yaw"] = 0.16 * scale * stride
    out["tail_tip_yaw"] = 0.2 * scale * lag
    two = 2.0 * np.pi * phase
    out["pelvis_bob"] = -0.03 * scale * (1.0 - np.cos(2.0 * two))  # lowest at mid-stance
    out["neck_pitch"] = 0.05 * np.cos(2.0 * two)  # the head stays level as the body bobs
    return out


def _walk(phase: FloatArray) -> dict[str, FloatArray]:
    return _gait(phase, duty=0.62, scale=1.0)


def _run(phase: FloatArray) -> dict[str, FloatArray]:
    out = _gait(phase, duty=0.38, scale=1.35)
    out["chest_pitch"] = -0.15 + 0.03 * np.cos(4.0 * np.pi * phase)  # leaning into the run
    out["tail_lift"] = np.full_like(phase, 0.1)  # tail held up as a counterweight
    return out


def _roar(phase: FloatArray) -> dict[str, FloatArray]:
    e = envelope(phase)
    shake = np.sin(6.0 * np.pi * phase) * e  # three shakes, fading in and out with the roar
    return {
        "chest_pitch": 0.2 * e,
        "neck_pitch": 0.35 * e,
        "head_pitch": 0.3 * e - 0.05 * shake,
        "head_yaw": 0.25 * shake,
        "jaw_open": 0.75 * e**1.5,
        "left_arm_swing": 0.5 * e,
        "right_arm_swing": 0.5 * e,
        "left_elbow_bend": 0.6 * e,
        "right_elbow_bend": 0.6 * e,
        "tail_lift": 0.25 * e,
    }


def build() -> Creature:
    """The dinosaur, generated deterministically."""
    b = CreatureBuilder("dinosaur")
    _skeleton(b)
    _body(b)
    _dofs(b)
    b.cycle("walk", 1.4, _walk)
    b.cycle("run", 0.8, _run)
    b.cycle("roar", 3.0, _roar)
    return b.build()
