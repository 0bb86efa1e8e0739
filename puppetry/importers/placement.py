"""Placing an imported skeleton in the stack: its nodes onto the 15 joints, then the figure in
front of the sensor.

Shared by the skeleton importers (:mod:`~puppetry.importers.bvh` and
:mod:`~puppetry.importers.asf_amc`): the options that say where the figure goes
(:class:`Placement`), the joint map's nodes averaged into the 15 stack joints, the
check that no bone collapsed, the facing direction, and the turn about the vertical and the
translation that put the figure on the floor at its distance from the sensor, facing it. Only a
rotation about the vertical and a translation are applied, never a mirror, so left stays left.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from puppetry.human import INDEX, JOINTS, NUM_JOINTS, PARENT_INDEX
from puppetry.importers.errors import PerformanceImportError
from puppetry.importers.joint_maps import JointMap, ResolvedMap
from puppetry.importers.limits import check_performance
from puppetry.performance import Performance

#: ``facing`` values other than ``auto``: the file direction the figure faces, as a heading.
FACING: dict[str, float] = {"+z": 0.0, "-z": math.pi, "+x": math.pi / 2, "-x": -math.pi / 2}
#: Bones shorter than this (median, metres) mean the map put two joints at one node.
MIN_BONE_M = 0.02


@dataclass(frozen=True)
class Placement:
    """How an importer puts the figure in the stack: its size, where it stands, whose it is.

    The options the skeleton importers (BVH, ASF/AMC) share; a skeleton CSV, already in the stack
    convention, uses only ``scale``, ``performer`` and ``source``.

    Attributes:
        scale: metres per file unit; None detects it (each format says how).
        distance: metres from the sensor to the performer along +z (the anchor point).
        floor_y: height of the floor in the stack (the sensor is at y = 0).
        facing: the direction the figure faces in the file's horizontal plane: ``auto``
            (estimated from hips and shoulders over the clip) or one of ``+z``, ``-z``, ``+x``,
            ``-x``. The figure is turned about the vertical so that this direction becomes -z.
        anchor: ``mean`` puts the clip's mean torso floor position at (0, distance); ``first``
            puts the first frame's there (a walk then starts at the distance).
        performer: performer index of the result.
        source: the result's ``source`` string; None for the format's default
            (``<format>:<file name>``).
    """

    scale: float | None = None
    distance: float = 2.5
    floor_y: float = -1.0
    facing: str = "auto"
    anchor: str = "mean"
    performer: int = 0
    source: str | None = None

    def check(self) -> None:
        """Raise ``ValueError`` for a ``facing``, ``anchor``, ``distance`` or ``floor_y`` out of
        range (``scale`` is checked where it is used: :func:`scale_and_unit`)."""
        if self.facing != "auto" and self.facing not in FACING:
            raise ValueError(f"facing must be auto, +z, -z, +x or -x, got {self.facing!r}")
        if self.anchor not in ("mean", "first"):
            raise ValueError(f"anchor must be 'mean' or 'first', got {self.anchor!r}")
        if not (math.isfinite(self.distance) and math.isfinite(self.floor_y)):
            raise ValueError("distance and floor_y must be finite")


#: The defaults: the scale detected, 2.5 m from the sensor, the floor 1 m below it, the facing
#: estimated, the clip's mean torso position anchored, performer 0, the format's source name.
DEFAULT_PLACEMENT = Placement()


def check_positive(name: str, value: float) -> None:
    """Raise ``ValueError`` unless ``value`` (the argument ``name``: a scale, a frame rate) is a
    finite positive number."""
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be positive, got {value}")


def scale_and_unit(scale: float | None, detect: Callable[[], tuple[float, str]]) -> tuple[float, str]:
    """(metres per file unit, where that comes from): a given ``scale``, checked, as ``"given"``;
    for None, what the format's ``detect`` finds (called only then, as a guess may fail)."""
    if scale is None:
        return detect()
    check_positive("scale", scale)
    return scale, "given"


def map_positions(world: np.ndarray, resolved: ResolvedMap) -> np.ndarray:
    """(F, 15, 3) stack joints from (F, J, 3) skeleton nodes: each joint a node or a node mean."""
    out = np.empty((world.shape[0], NUM_JOINTS, 3))
    for name, nodes in resolved.nodes.items():
        out[:, INDEX[name]] = world[:, list(nodes)].mean(axis=1)
    return out


def check_bones(j15: np.ndarray, jm: JointMap, path: str | Path, nodes: str) -> None:
    """Reject a map that collapses a bone (e.g. a clavicle mapped as the shoulder).

    ``nodes`` names what the map should tell apart in the message ("BVH joints", "bones").
    """
    for c, p in enumerate(PARENT_INDEX):
        if p < 0:
            continue
        length = float(np.median(np.linalg.norm(j15[:, c] - j15[:, p], axis=1)))
        if length < MIN_BONE_M:
            raise PerformanceImportError(
                path,
                None,
                f"joint map {jm.name!r} puts {JOINTS[c]} and {JOINTS[p]} at the same place "
                f"(bone {length * 100:.1f} cm); map them to different {nodes}",
            )


def heading_of(joints15: np.ndarray) -> float:
    """Mean facing direction of a y-up 15-joint trajectory as an angle about y.

    The performer's left is estimated from (left - right) hips plus shoulders, projected on the
    floor and averaged over frames as unit vectors; facing = left x up. The angle is measured
    from +z towards +x (0 = facing +z).
    """
    lat = (
        joints15[:, INDEX["left_hip"]]
        - joints15[:, INDEX["right_hip"]]
        + joints15[:, INDEX["left_shoulder"]]
        - joints15[:, INDEX["right_shoulder"]]
    )
    lat = lat[:, [0, 2]]
    norm = np.linalg.norm(lat, axis=1, keepdims=True)
    ok = norm[:, 0] > 1e-9
    if not ok.any():
        return 0.0
    lx, lz = (lat[ok] / norm[ok]).mean(axis=0)
    # facing = (lx, 0, lz) x (0, 1, 0) = (-lz, 0, lx)
    return math.atan2(-lz, lx)


def facing_rotation(heading: float) -> np.ndarray:
    """The 3x3 rotation about y that turns ``heading`` onto -z (heading pi): facing the sensor."""
    theta = math.pi - heading
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def anchor_on_floor(
    j15: np.ndarray, lowest: np.ndarray, *, anchor: str, distance: float, floor_y: float
) -> np.ndarray:
    """``j15`` (turned to face the sensor) moved onto the floor in front of the sensor.

    The floor is a low percentile (5 %) of ``lowest``, each frame's lowest point (soles, toes):
    robust to a glitch frame and to hops; the file's own y = 0 is not trusted, as exporters place
    it anywhere. It goes to ``floor_y``; the torso's floor position (its clip mean for ``anchor``
    ``mean``, its first frame's for ``first``) goes to (0, ``distance``).
    """
    floor = float(np.percentile(lowest, 5))
    torso = j15[:, INDEX["torso"], :]
    ref = torso.mean(axis=0) if anchor == "mean" else torso[0]
    return j15 + np.array([-ref[0], floor_y - floor, distance - ref[2]])


def face_and_place(
    j15: np.ndarray, lowest: np.ndarray, place: Placement
) -> tuple[np.ndarray, float]:
    """``j15`` turned about the vertical to face the sensor and put on the floor in front of it
    (:func:`anchor_on_floor`), with the heading it faced in the file: ``place.facing``'s, or for
    ``auto`` the clip's (:func:`heading_of`).

    ``lowest`` is each frame's lowest point; the turn leaves heights alone, so it can come from
    the file's unturned nodes.
    """
    heading = heading_of(j15) if place.facing == "auto" else FACING[place.facing]
    rot = facing_rotation(heading)
    placed = anchor_on_floor(
        j15 @ rot.T, lowest, anchor=place.anchor, distance=place.distance, floor_y=place.floor_y
    )
    return placed, heading


def placed_performance(
    j15: np.ndarray,
    fps: float,
    place: Placement,
    *,
    default_source: str,
    info: dict[str, str],
    path: str | Path,
) -> Performance:
    """The placed joints as a fully confident :class:`Performance` at ``fps``, frame 0 at t = 0,
    of ``place.performer``, named ``place.source`` or else ``default_source``, after the limits
    every importer applies (:func:`~puppetry.importers.limits.check_performance`).
    """
    n = j15.shape[0]
    perf = Performance(
        times_s=np.arange(n, dtype=np.float64) / fps,
        positions=j15,
        conf=np.ones((n, NUM_JOINTS)),
        source=default_source if place.source is None else place.source,
        fps=fps,
        performer=place.performer,
        info=info,
    )
    return check_performance(perf, path)
