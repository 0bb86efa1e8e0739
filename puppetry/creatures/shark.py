"""A shark: a limbless swimmer with a segmented tail, a caudal fin and paired fins.

About 3.3 m long, facing +z, swimming 1.2 m above the origin (it never touches the ground, so
``ground_contact=False``). A performer mimics it with the torso (body and tail: sway and twist),
the head for the head and jaw, the arms for the pectoral fins (pitch = hand, sweep = elbow) and
the feet for the small pelvic fins.

Cycles: ``swim`` (a travelling wave down the tail, growing towards the caudal fin, the head
yawing slightly against it), ``fast_swim`` (quicker, larger, fins swept back) and ``bite``
(head up, jaw open, a thrash).
"""

from __future__ import annotations

import numpy as np

from puppetry.creatures.builder import CreatureBuilder, envelope
from puppetry.rig.model import Creature, FloatArray

BACK = (0.40, 0.48, 0.56)
BELLY = (0.92, 0.92, 0.90)
FIN = (0.34, 0.41, 0.49)
EYE = (0.03, 0.03, 0.04)
MOUTH = (0.62, 0.35, 0.36)
TOOTH = (0.96, 0.95, 0.90)

#: The tail's yaw DOFs from the body backwards; the swim wave travels down this chain.
TAIL_YAWS = ("tail1_yaw", "tail2_yaw", "tail3_yaw", "tail4_yaw", "caudal_yaw")
TAIL_DOFS = TAIL_YAWS + ("tail_pitch",)
#: Per-segment amplitude of the swim wave (radians), growing towards the fin (anguilliform
#: undulation is small at the front of a shark, carangiform sweep large at the back).
SWIM_AMPLITUDE = (0.08, 0.14, 0.2, 0.26, 0.36)
SWIM_LAG = 0.11  # phase lag per segment: the wave runs backwards along the tail


def _skeleton(b: CreatureBuilder) -> None:
    b.joint("body", None, (0.0, 1.2, 0.0))
    b.joint("head", "body", (0.0, 0.0, 0.55))
    b.joint("jaw", "head", (0.0, -0.14, 0.3))
    b.joint("tail1", "body", (0.0, 0.0, -0.45))
    b.joint("tail2", "tail1", (0.0, 0.0, -0.45))
    b.joint("tail3", "tail2", (0.0, 0.02, -0.4))
    b.joint("tail4", "tail3", (0.0, 0.02, -0.35))
    b.joint("caudal", "tail4", (0.0, 0.02, -0.3))
    b.joint("left_pectoral", "body", (0.24, -0.17, 0.3), mirror=True)
    b.joint("left_pelvic", "tail1", (0.12, -0.17, -0.3), mirror=True)


def _body(b: CreatureBuilder) -> None:
    # A fusiform body: taller than wide, tapering to a narrow tail stock.
    b.capsule(
        "snout",
        "head",
        (0.0, 0.0, 0.0),
        (0.0, -0.02, 0.6),
        0.34,
        BACK,
        0.1,
        squash=(0.9, 0.85),
        belly=BELLY,
    )
    b.capsule(
        "jaw", "jaw", (0.0, 0.0, -0.12), (0.0, 0.0, 0.22), 0.14, MOUTH, 0.06, squash=(1.6, 0.5)
    )
    # Teeth: rows of small white cones round both jaws, rigid; they show when it bites.
    for k in range(5):
        a = np.radians(12.0 + 15.0 * k)  # from the front of the mouth round to its corner
        x, z = 0.14 * np.sin(a), 0.17 * np.cos(a)
        b.spike(
            f"left_upper_tooth{k + 1}",
            "head",  # on the skull, above the jaw joint (head-local)
            [(x, 0.02, z + 0.24), (x, -0.05, z + 0.24)],
            [0.016, 0.003],
            TOOTH,
        )
        b.spike(
            f"left_lower_tooth{k + 1}",
            "jaw",
            [(0.9 * x, 0.02, z - 0.08), (0.9 * x, 0.08, z - 0.08)],
            [0.014, 0.003],
            TOOTH,
        )
    b.ellipsoid(
        "left_eye",
        "head",
        (0.2, 0.07, 0.3),
        (0.04, 0.04, 0.04),
        EYE,
        segments=8,
        rings=5,
        mirror=True,
    )
    b.capsule(
        "trunk",
        "body",
        (0.0, 0.0, 0.5),
        (0.0, 0.0, -0.4),
        0.4,
        BACK,
        0.34,
        squash=(0.85, 1.0),
        belly=BELLY,
    )
    b.capsule(
        "tail_front",
        "tail1",
        (0, 0, 0),
        (0, 0, -0.45),
        0.3,
        BACK,
        0.24,
        squash=(0.8, 1.0),
        belly=BELLY,
    )
    b.capsule(
        "tail_middle",
        "tail2",
        (0, 0, 0),
        (0, 0.02, -0.4),
        0.24,
        BACK,
        0.16,
        squash=(0.75, 1.0),
        belly=BELLY,
    )
    b.capsule(
        "tail_rear",
        "tail3",
        (0, 0, 0),
        (0, 0.02, -0.35),
        0.16,
        BACK,
        0.1,
        squash=(0.7, 1.0),
        belly=BELLY,
    )
    b.capsule("tail_stock", "tail4", (0, 0, 0), (0, 0.02, -0.3), 0.1, BACK, 0.07, squash=(0.7, 1.0))
    # Fins: flat tapered capsules (thin across the fin's plane).
    b.capsule(
        "dorsal_fin",
        "body",
        (0.0, 0.3, 0.0),
        (0.0, 0.78, -0.38),
        0.24,
        FIN,
        0.03,
        squash=(0.14, 1.0),
        up=(0, 0, 1),
    )
    b.capsule(
        "second_dorsal",
        "tail3",
        (0.0, 0.13, -0.05),
        (0.0, 0.3, -0.2),
        0.07,
        FIN,
        0.015,
        squash=(0.2, 1.0),
        up=(0, 0, 1),
    )
    b.capsule(
        "caudal_upper",
        "caudal",
        (0.0, 0.0, 0.05),
        (0.0, 0.72, -0.5),
        0.13,
        FIN,
        0.02,
        squash=(0.16, 1.0),
        up=(0, 0, 1),
    )
    b.capsule(
        "caudal_lower",
        "caudal",
        (0.0, 0.0, 0.05),
        (0.0, -0.42, -0.28),
        0.1,
        FIN,
        0.02,
        squash=(0.18, 1.0),
        up=(0, 0, 1),
    )
    b.capsule(
        "left_pectoral_fin",
        "left_pectoral",
        (0, 0, 0),
        (0.62, -0.24, -0.3),
        0.16,
        FIN,
        0.03,
        squash=(0.16, 1.0),
        up=(0, 0, 1),
        belly=BELLY,
        mirror=True,
    )
    b.capsule(
        "left_pelvic_fin",
        "left_pelvic",
        (0, 0, 0),
        (0.18, -0.1, -0.18),
        0.07,
        FIN,
        0.02,
        squash=(0.2, 1.0),
        up=(0, 0, 1),
        mirror=True,
    )


def _dofs(b: CreatureBuilder) -> None:
    b.dof("body_yaw", "body", "rot", (0, 1, 0), -0.5, 0.5, tag="torso")
    b.dof("body_pitch", "body", "rot", (-1, 0, 0), -0.4, 0.4, tag="torso")  # + = nose up
    b.dof("body_roll", "body", "rot", (0, 0, 1), -0.5, 0.5, tag="torso")
    b.dof("head_yaw", "head", "rot", (0, 1, 0), -0.35, 0.35, tag="head")
    b.dof("head_pitch", "head", "rot", (-1, 0, 0), -0.3, 0.3, tag="head")
    b.dof("jaw_open", "jaw", "rot", (1, 0, 0), 0.0, 0.6, tag="head")
    for name, limit in zip(TAIL_YAWS, (0.35, 0.4, 0.45, 0.5, 0.6)):
        joint = name.removesuffix("_yaw")
        b.dof(name, joint, "rot", (0, 1, 0), -limit, limit, tag="torso")
    b.dof("tail_pitch", "tail1", "rot", (1, 0, 0), -0.3, 0.3, tag="torso")  # + = tail up
    # Pectorals: pitch + = fin tip up; sweep + = fin swept back.
    b.dof(
        "left_pectoral_pitch",
        "left_pectoral",
        "rot",
        (0, 0, 1),
        -0.5,
        0.5,
        tag="left_hand",
        mirror=True,
    )
    b.dof(
        "left_pectoral_sweep",
        "left_pectoral",
        "rot",
        (0, 1, 0),
        -0.4,
        0.6,
        tag="left_elbow",
        mirror=True,
    )
    b.dof(
        "left_pelvic_pitch",
        "left_pelvic",
        "rot",
        (0, 0, 1),
        -0.4,
        0.4,
        tag="left_foot",
        mirror=True,
    )


def _undulate(phase: FloatArray, gain: float) -> dict[str, FloatArray]:
    two = 2.0 * np.pi * phase
    out = {
        name: gain * amp * np.sin(two - k * 2.0 * np.pi * SWIM_LAG)
        for k, (name, amp) in enumerate(zip(TAIL_YAWS, SWIM_AMPLITUDE))
    }
    # The head swings against the tail's front (recoil), much smaller.
    out["head_yaw"] = -0.06 * gain * np.sin(two)
    out["body_yaw"] = 0.03 * gain * np.sin(two + 0.4)
    return out


def _swim(phase: FloatArray) -> dict[str, FloatArray]:
    out = _undulate(phase, 1.0)
    # Pectorals trim gently, in phase on both sides (they steer, they do not row).
    trim = 0.06 * np.sin(2.0 * np.pi * phase)
    out["left_pectoral_pitch"] = trim
    out["right_pectoral_pitch"] = trim
    return out


def _fast_swim(phase: FloatArray) -> dict[str, FloatArray]:
    out = _undulate(phase, 1.5)
    for side in ("left", "right"):
        out[f"{side}_pectoral_sweep"] = np.full_like(phase, 0.45)  # folded back, streamlined
        out[f"{side}_pectoral_pitch"] = np.full_like(phase, -0.1)
    return out


def _bite(phase: FloatArray) -> dict[str, FloatArray]:
    e = envelope(phase)
    thrash = np.sin(4.0 * np.pi * phase) * e
    return {
        "body_pitch": 0.15 * e,
        "head_pitch": 0.22 * e,
        "jaw_open": 0.55 * e**2,
        "head_yaw": 0.2 * thrash,
        "tail1_yaw": -0.2 * thrash,
        "left_pectoral_pitch": -0.3 * e,
        "right_pectoral_pitch": -0.3 * e,
    }


def build() -> Creature:
    """The shark, generated deterministically."""
    b = CreatureBuilder("shark", ground_contact=False)
    _skeleton(b)
    _body(b)
    _dofs(b)
    b.cycle("swim", 1.6, _swim)
    b.cycle("fast_swim", 0.8, _fast_swim)
    b.cycle("bite", 2.0, _bite)
    return b.build()
