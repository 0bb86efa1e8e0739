"""The human skeleton: the 15 OpenNI/NiTE joints and the stack's coordinate convention.

Convention (every skeleton inside the stack): metres; right-handed; y up; z is the distance from
the sensor (the sensor at the origin looking along +z); x = y cross z, which is the sensor's LEFT
as seen from the sensor. The performer faces the sensor, i.e. looks along -z, so the performer's
own right hand is at larger x than their left hand and "performer's right" = +x.

OpenNI/NiTE report x positive to the sensor's right (a left-handed frame as seen from the
sensor), so converting OpenNI coordinates into the stack negates x (:func:`from_openni`); the
Kinect SDK's skeleton space already has x mirrored and needs no negation.

Joint order is NiTE's (``nite2.JointType``), which is also the order of ``Skeleton.pos``.
"""

from __future__ import annotations

JOINTS: tuple[str, ...] = (
    "head",
    "neck",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_hand",
    "right_hand",
    "torso",
    "left_hip",
    "right_hip",
    "left_knee",
    "right_knee",
    "left_foot",
    "right_foot",
)
NUM_JOINTS = len(JOINTS)
INDEX: dict[str, int] = {name: i for i, name in enumerate(JOINTS)}

#: Parent of each joint (the tree is rooted at the torso); ``None`` for the root.
PARENT: dict[str, str | None] = {
    "torso": None,
    "neck": "torso",
    "head": "neck",
    "left_shoulder": "neck",
    "right_shoulder": "neck",
    "left_elbow": "left_shoulder",
    "right_elbow": "right_shoulder",
    "left_hand": "left_elbow",
    "right_hand": "right_elbow",
    "left_hip": "torso",
    "right_hip": "torso",
    "left_knee": "left_hip",
    "right_knee": "right_hip",
    "left_foot": "left_knee",
    "right_foot": "right_knee",
}
#: Parent indices in JOINTS order (-1 for the root).
PARENT_INDEX: tuple[int, ...] = tuple(
    -1 if PARENT[j] is None else INDEX[PARENT[j]] for j in JOINTS  # type: ignore[index]
)
ROOT = "torso"
#: The five end effectors (paper Table 1).
END_EFFECTORS: tuple[str, ...] = ("head", "left_hand", "right_hand", "left_foot", "right_foot")

#: Left/right mirror of each joint (a joint on the midline mirrors to itself).
MIRROR: dict[str, str] = {
    j: (
        j.replace("left_", "right_")
        if j.startswith("left_")
        else j.replace("right_", "left_")
        if j.startswith("right_")
        else j
    )
    for j in JOINTS
}
MIRROR_INDEX: tuple[int, ...] = tuple(INDEX[MIRROR[j]] for j in JOINTS)


def from_openni(xyz: list[float] | tuple[float, float, float]) -> tuple[float, float, float]:
    """One OpenNI-convention point (metres) into the stack's convention (negate x)."""
    return (-float(xyz[0]), float(xyz[1]), float(xyz[2]))
