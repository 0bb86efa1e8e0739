"""A small toolkit that builds a :class:`~puppetry.rig.model.Creature` from code.

What a designer provides in the paper (section 4.1) is a rigged, skinned mesh, the active DOFs
with ranges and tags, 2-3 cyclic keyframe animations with DOF masks, and the range-of-motion
("calisthenics") take. :class:`CreatureBuilder` produces each of these procedurally:

- joints with a parent, an offset and an orientation (rest local transforms);
- body parts (capsules, tapered capsules, ellipsoids) attached to joints, whose surfaces are
  concatenated into one skinned mesh with a colour per part;
- smooth skin weights from the distance of each vertex to the bones near its part, at most four
  influences per vertex, normalised;
- DOFs, cycles given as functions of phase (sampled over exactly one period, so the frame after
  the last is the first again) with their masks, and the ROM clip from
  :func:`puppetry.rig.rom.generate_rom`.

Conventions (the creature modules follow them): metres, y up, the creature faces +z, so its left
side is +x. Names containing a ``left`` token mirror to ``right`` (``left_ear`` <-> ``right_ear``);
``mirror=True`` on :meth:`CreatureBuilder.joint`, :meth:`~CreatureBuilder.part` helpers and
:meth:`~CreatureBuilder.dof` builds the right side as the mirror image of the left, through the
x = 0 plane. Mirroring conjugates rotations by the reflection, so a DOF and its partner produce
mirror-image poses for *equal* values: a rotation axis ``(x, y, z)`` mirrors to ``(x, -y, -z)``
(axes are pseudo-vectors), a translation direction to ``(-x, y, z)``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from puppetry.human import JOINTS, MIRROR
from puppetry.rig.model import (
    Clip,
    Creature,
    Dof,
    DofKind,
    FloatArray,
    IntArray,
    Mesh,
    Rig,
    VertexGroup,
)
from puppetry.rig.rom import generate_rom
from puppetry.rotations import axis_angle_matrix

Vec3 = tuple[float, float, float]
#: A point or direction given as three numbers (a tuple or an array).
Point = Sequence[float] | FloatArray
Color = tuple[float, float, float]
#: A cycle: phase samples (M,) in [0, 1) -> offsets from rest for the DOFs it plays.
CycleFn = Callable[[FloatArray], dict[str, FloatArray]]

#: Reflection through the creature's sagittal plane (x = 0).
MIRROR_X: FloatArray = np.diag([-1.0, 1.0, 1.0])

#: At most this many joint influences per vertex (the rig model's Mesh holds four).
MAX_INFLUENCES = 4


def mirror_name(name: str) -> str:
    """``name`` with its ``left``/``right`` tokens swapped (``left_leg1_hip`` -> ``right_leg1_hip``)."""
    swap = {"left": "right", "right": "left"}
    return "_".join(swap.get(t, t) for t in name.split("_"))


def rotation(axis: Sequence[float], degrees: float) -> FloatArray:
    """A 3x3 rotation about ``axis`` by ``degrees`` (for joint orientations)."""
    return axis_angle_matrix(
        np.asarray(axis, dtype=np.float64), np.asarray(math.radians(degrees), dtype=np.float64)
    )


def mirror_rotation_axis(axis: Sequence[float]) -> Vec3:
    """The partner's axis for a rotation DOF: rotation axes are pseudo-vectors, ``-M a``."""
    return (float(axis[0]), -float(axis[1]), -float(axis[2]))


def mirror_direction(axis: Sequence[float]) -> Vec3:
    """The partner's direction for a translation DOF: an ordinary vector, ``M a``."""
    return (-float(axis[0]), float(axis[1]), float(axis[2]))


def leg_stroke(phase: FloatArray, touchdown: float, duty: float) -> tuple[FloatArray, FloatArray]:
    """Normalised (swing, lift) of one leg over a gait cycle.

    The foot touches down at phase ``touchdown`` with the leg forward (swing = +1), sweeps back
    during the stance (``duty`` of the cycle) to swing = -1, then lifts (lift rises 0 -> 1 -> 0)
    while it swings forward again. Both curves are C1 and 1-periodic in ``phase`` (cosine
    half-waves meet with zero slope), so cycles built from them loop seamlessly.
    """
    p = np.mod(np.asarray(phase, dtype=np.float64) - touchdown, 1.0)
    stance = p < duty
    q = np.where(stance, 0.0, (p - duty) / (1.0 - duty))
    swing = np.where(stance, np.cos(np.pi * p / duty), -np.cos(np.pi * q))
    lift = np.where(stance, 0.0, np.sin(np.pi * q) ** 2)
    return swing, lift


def envelope(phase: FloatArray) -> FloatArray:
    """0 -> 1 -> 0 over one cycle, smooth at both ends (for gestures such as a roar)."""
    return 0.5 * (1.0 - np.cos(2.0 * np.pi * np.asarray(phase, dtype=np.float64)))


@dataclass
class _Joint:
    name: str
    parent: int
    local: FloatArray  # (4, 4) rest local transform
    world: FloatArray  # (4, 4) rest global transform


@dataclass
class _Part:
    name: str
    joint: int
    vertices: FloatArray  # (V, 3) bind (model) space
    triangles: IntArray  # (F, 3) indices into this part's vertices
    axis: tuple[FloatArray, FloatArray]  # centre-line ends, model space (a bone for leaf joints)
    blend: float  # width (m) over which weights fade between neighbouring bones
    color: FloatArray  # (3,)
    belly: FloatArray | None  # (3,) colour blended in where the surface faces down
    rigid: bool = False  # skinned 100 % to ``joint``: keeps its shape in every pose
    #: Precomputed (joints, weights) (V, 4), e.g. a tube's hand-over along a joint chain.
    skin: tuple[IntArray, FloatArray] | None = None
    #: (colour (3,), amount (V,) in 0..1): a colour the part fades into, e.g. towards a tip.
    fade: tuple[FloatArray, FloatArray] | None = None


def _sweep(
    p0: FloatArray,
    w: FloatArray,
    rings: Sequence[tuple[float, float]],
    length: float,
    up: FloatArray,
    scale: tuple[float, float],
    segments: int,
) -> tuple[FloatArray, IntArray]:
    """A closed surface of revolution (elliptic cross-sections) along ``w`` from ``p0``.

    ``rings`` are (distance from p0, radius) pairs strictly inside (0, length); poles close the
    surface at ``p0`` and ``p0 + length * w``. The cross-section radius is scaled by
    ``scale = (side, up)`` along the side direction and the part of ``up`` normal to ``w``.
    Triangles wind counter-clockwise seen from outside (outward normals).
    """
    v = up - np.dot(up, w) * w
    if np.linalg.norm(v) < 1e-6:  # up parallel to the axis: any normal will do
        v = np.cross(w, [1.0, 0.0, 0.0])
        if np.linalg.norm(v) < 1e-6:
            v = np.cross(w, [0.0, 1.0, 0.0])
    v = v / np.linalg.norm(v)
    u = np.cross(v, w)  # (u, v, w) right-handed
    phi = 2.0 * np.pi * np.arange(segments) / segments
    ring_dirs = scale[0] * np.cos(phi)[:, None] * u + scale[1] * np.sin(phi)[:, None] * v
    ring_verts = np.stack([p0 + s * w + r * ring_dirs for s, r in rings])
    return _close_rings(p0, ring_verts, p0 + length * w)


def _close_rings(
    pole0: FloatArray, rings: FloatArray, pole1: FloatArray
) -> tuple[FloatArray, IntArray]:
    """A closed triangle surface from rings (R, S, 3) between two poles.

    Rings run from ``pole0`` to ``pole1``; each ring's points go counter-clockwise seen from
    ``pole1``'s side (the (u, v, w) order of :func:`_sweep`), so triangles wind
    counter-clockwise seen from outside (outward normals).
    """
    n_rings, segments = rings.shape[0], rings.shape[1]
    vertices = np.concatenate([pole0[None, :], rings.reshape(-1, 3), pole1[None, :]])
    k = np.arange(segments)
    k1 = (k + 1) % segments
    first, last = 1, 1 + (n_rings - 1) * segments
    end_pole = 1 + n_rings * segments
    zeros = np.zeros(segments, dtype=np.int64)
    caps = [
        np.stack([zeros, first + k1, first + k], axis=1),
        np.stack([zeros + end_pole, last + k, last + k1], axis=1),
    ]
    r0 = 1 + np.arange(n_rings - 1)[:, None] * segments  # (R-1, 1) first vertex of each ring
    r1 = r0 + segments
    quads = [
        np.stack(np.broadcast_arrays(r0 + k, r0 + k1, r1 + k1), axis=-1).reshape(-1, 3),
        np.stack(np.broadcast_arrays(r0 + k, r1 + k1, r1 + k), axis=-1).reshape(-1, 3),
    ]
    return vertices, np.concatenate(caps + quads).astype(np.int64)


def _catmull_rom(points: FloatArray, samples_per_span: int) -> FloatArray:
    """A C1 curve through ``points`` (K, D), K >= 2: uniform Catmull-Rom, ends extrapolated."""
    p = np.asarray(points, dtype=np.float64)
    ext = np.concatenate([2.0 * p[:1] - p[1:2], p, 2.0 * p[-1:] - p[-2:-1]])
    t = np.linspace(0.0, 1.0, samples_per_span, endpoint=False)[:, None]
    t2, t3 = t * t, t * t * t
    out = []
    for i in range(len(p) - 1):
        a, b, c, d = ext[i], ext[i + 1], ext[i + 2], ext[i + 3]
        out.append(
            0.5
            * (
                2.0 * b
                + (c - a) * t
                + (2.0 * a - 5.0 * b + 4.0 * c - d) * t2
                + (3.0 * b - a - 3.0 * c + d) * t3
            )
        )
    out.append(p[-1:])
    return np.concatenate(out)


def _smoothstep(x: FloatArray) -> FloatArray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _segment_distance(points: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    """Distance of each point (V, 3) to the segment a-b."""
    ab = b - a
    denom = float(np.dot(ab, ab))
    if denom < 1e-12:
        return np.linalg.norm(points - a, axis=1)
    t = np.clip((points - a) @ ab / denom, 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * ab), axis=1)


def vertex_normals(vertices: FloatArray, triangles: IntArray) -> FloatArray:
    """Area-weighted unit vertex normals of a triangle mesh."""
    tri = vertices[triangles]
    face = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros_like(vertices)
    for c in range(3):
        np.add.at(normals, triangles[:, c], face)
    norm = np.linalg.norm(normals, axis=1, keepdims=True)
    return normals / np.maximum(norm, 1e-12)


class CreatureBuilder:
    """Accumulates joints, parts, DOFs and cycles; :meth:`build` returns the Creature."""

    def __init__(self, name: str, fps: float = 30.0, ground_contact: bool = True) -> None:
        self.name = name
        self.fps = fps
        self.ground_contact = ground_contact
        self._joints: list[_Joint] = []
        self._parts: list[_Part] = []
        self._dofs: list[Dof] = []
        self._cycles: list[tuple[str, float, CycleFn]] = []

    # -- skeleton ----------------------------------------------------------------------------

    def _joint_index(self, name: str) -> int:
        for i, j in enumerate(self._joints):
            if j.name == name:
                return i
        raise KeyError(f"no joint {name!r}; joints: {', '.join(j.name for j in self._joints)}")

    def joint(
        self,
        name: str,
        parent: str | None,
        offset: Point,
        orientation: FloatArray | None = None,
        mirror: bool = False,
    ) -> str:
        """Add joint ``name`` at ``offset`` in its parent's frame, rotated by ``orientation``.

        With ``mirror=True`` the mirrored joint (name via :func:`mirror_name`, parent likewise)
        is added too, its offset reflected and its orientation conjugated by the reflection.
        """
        if any(j.name == name for j in self._joints):
            raise ValueError(f"joint {name!r} added twice")
        p = -1 if parent is None else self._joint_index(parent)
        local = np.eye(4)
        local[:3, :3] = np.eye(3) if orientation is None else np.asarray(orientation, float)
        local[:3, 3] = np.asarray(offset, dtype=np.float64)
        world = local if p < 0 else self._joints[p].world @ local
        self._joints.append(_Joint(name, p, local, world))
        if mirror:
            other = mirror_name(name)
            if other == name:
                raise ValueError(f"joint {name!r} has no left/right token to mirror")
            rot = None if orientation is None else MIRROR_X @ local[:3, :3] @ MIRROR_X
            self.joint(
                other,
                None if parent is None else mirror_name(parent),
                MIRROR_X @ local[:3, 3],
                rot,
            )
        return name

    def point(self, joint: str, local: Point) -> FloatArray:
        """A point given in ``joint``'s rest frame, in model space."""
        m = self._joints[self._joint_index(joint)].world
        return m[:3, :3] @ np.asarray(local, dtype=np.float64) + m[:3, 3]

    def direction(self, joint: str, local: Point) -> FloatArray:
        """A direction given in ``joint``'s rest frame, in model space."""
        m = self._joints[self._joint_index(joint)].world
        return m[:3, :3] @ np.asarray(local, dtype=np.float64)

    # -- body parts ----------------------------------------------------------------------------

    def capsule(
        self,
        name: str,
        joint: str,
        start: Point,
        end: Point,
        radius: float,
        color: Color,
        end_radius: float | None = None,
        squash: tuple[float, float] = (1.0, 1.0),
        up: Point = (0.0, 1.0, 0.0),
        belly: Color | None = None,
        blend: float = 0.6,
        segments: int = 14,
        mirror: bool = False,
        rigid: bool = False,
    ) -> None:
        """A (tapered) capsule from ``start`` to ``end`` (``joint``-local), rounded at both ends.

        ``radius`` at the start, ``end_radius`` (default the same) at the end: a tapered cylinder
        with spherical caps. ``squash = (side, up)`` scales the cross-section along the side
        direction and along ``up`` (joint-local, made normal to the axis): flat parts such as
        fins and ears are capsules with a small side scale. ``blend`` (times the mean radius) is
        how far skin weights fade into neighbouring bones; ``rigid=True`` skins the part 100 %
        to ``joint`` instead (bone-hard parts: it turns with the bone and never bends).
        """
        r0 = float(radius)
        r1 = r0 if end_radius is None else float(end_radius)
        a, b = self.point(joint, start), self.point(joint, end)
        axis = b - a
        span = float(np.linalg.norm(axis))
        if span < 1e-9:
            raise ValueError(f"part {name!r}: start and end coincide")
        w = axis / span
        n_cap = 4
        rings: list[tuple[float, float]] = []
        for i in range(1, n_cap + 1):  # start cap, pole excluded
            th = 0.5 * np.pi * i / n_cap
            rings.append((r0 * (1.0 - math.cos(th)), r0 * math.sin(th)))
        # Body rings about as far apart as the circumference segments, so quads stay square-ish.
        pitch = 2.0 * np.pi * 0.5 * (r0 + r1) / segments
        n_body = int(np.clip(round(span / max(pitch, 1e-6)), 1, 14))
        for i in range(1, n_body):
            t = i / n_body
            rings.append((r0 + t * span, r0 + t * (r1 - r0)))
        for i in range(n_cap, 0, -1):  # end cap
            th = 0.5 * np.pi * i / n_cap
            rings.append((r0 + span + r1 * math.cos(th), r1 * math.sin(th)))
        p0 = a - r0 * w
        verts, tris = _sweep(
            p0, w, rings, r0 + span + r1, self.direction(joint, up), squash, segments
        )
        self._add_part(
            name, joint, verts, tris, (a, b), blend * 0.5 * (r0 + r1), color, belly, rigid
        )
        if mirror:
            self.capsule(
                mirror_name(name),
                mirror_name(joint),
                MIRROR_X @ np.asarray(start, float),
                MIRROR_X @ np.asarray(end, float),
                radius,
                color,
                end_radius,
                squash,
                MIRROR_X @ np.asarray(up, float),
                belly,
                blend,
                segments,
                rigid=rigid,
            )

    def ellipsoid(
        self,
        name: str,
        joint: str,
        center: Point,
        radii: Sequence[float],
        color: Color,
        orientation: FloatArray | None = None,
        belly: Color | None = None,
        blend: float = 0.6,
        segments: int = 18,
        rings: int = 12,
        mirror: bool = False,
        rigid: bool = False,
    ) -> None:
        """An ellipsoid with semi-axes ``radii`` along ``joint``'s (optionally rotated) x, y, z.

        The poles lie on the z semi-axis (a body's length axis), so the ellipsoid's centre line
        from pole to pole is the bone it offers a leaf joint. ``rigid`` as for :meth:`capsule`.
        """
        rx, ry, rz = (float(r) for r in radii)
        rot = np.eye(3) if orientation is None else np.asarray(orientation, float)
        c = self.point(joint, center)
        w = self.direction(joint, rot @ np.array([0.0, 0.0, 1.0]))
        up = self.direction(joint, rot @ np.array([0.0, 1.0, 0.0]))
        profile = []
        for i in range(1, rings):
            th = np.pi * i / rings
            profile.append((rz * (1.0 - math.cos(th)), math.sin(th)))
        p0 = c - rz * w
        verts, tris = _sweep(p0, w, profile, 2.0 * rz, up, (rx, ry), segments)
        # The inner 60 % of the long axis is the bone: ends of a long ellipsoid should not
        # claim the whole part from the neighbouring joints.
        a, b = c - 0.6 * rz * w, c + 0.6 * rz * w
        self._add_part(
            name, joint, verts, tris, (a, b), blend * (rx + ry) / 2.0, color, belly, rigid
        )
        if mirror:
            self.ellipsoid(
                mirror_name(name),
                mirror_name(joint),
                MIRROR_X @ np.asarray(center, float),
                radii,
                color,
                None if orientation is None else MIRROR_X @ rot @ MIRROR_X,
                belly,
                blend,
                segments,
                rings,
                rigid=rigid,
            )

    def tube(
        self,
        name: str,
        joint: str,
        path: Sequence[Point],
        radii: Sequence[float],
        color: Color,
        squash: tuple[float, float] = (1.0, 1.0),
        up: Point = (0.0, 1.0, 0.0),
        start: str = "round",
        end: str = "round",
        chain: Sequence[str] | None = None,
        rigid: bool = False,
        belly: Color | None = None,
        tip_color: Color | None = None,
        blend: float = 0.6,
        segments: int = 14,
        mirror: bool = False,
    ) -> None:
        """A smooth tube along a curve: a tapering trunk, leg, tail, or a curved tusk or horn.

        ``path`` are points (``joint``-local) the centre line passes through (a Catmull-Rom
        curve); ``radii`` the radius at each of them, interpolated smoothly between. The
        cross-sections are ellipses scaled by ``squash = (side, up)``, ``up`` carried along the
        curve without twisting. Each end is ``"round"`` (a half-ellipsoid cap), ``"point"``
        (closed on the centre line a little beyond the end: a tip) or ``"flat"`` (a flat disc,
        e.g. a foot's sole).

        Skinning: ``rigid=True`` skins the whole tube to ``joint`` (tusks, horns, claws);
        ``chain`` (joint names from the base outwards, e.g. ``trunk_base, trunk_mid,
        trunk_tip``) hands the tube over from bone to bone along its length, each
        cross-section wholly to the bone it lies on, blended over ``blend`` times the radius
        around each joint, so it bends like a hose instead of folding; otherwise the weights
        are distance-based, as for :meth:`capsule`. ``tip_color`` fades the colour towards
        the end (an ivory tip, a dark claw point).
        """
        pts = np.stack([self.point(joint, q) for q in path])
        rad = np.asarray(radii, dtype=np.float64)
        if pts.shape[0] < 2 or rad.shape != (pts.shape[0],):
            raise ValueError(f"part {name!r}: need >= 2 path points and one radius per point")
        for kind in (start, end):
            if kind not in ("round", "point", "flat"):
                raise ValueError(
                    f"part {name!r}: an end is 'round', 'point' or 'flat', not {kind!r}"
                )
        # Dense curve, then rings spaced by arc length about as far apart as the segments.
        dense = _catmull_rom(np.concatenate([pts, rad[:, None]], axis=1), 48)
        curve, r_dense = dense[:, :3], np.maximum(dense[:, 3], 1e-4)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(curve, axis=0), axis=1))])
        length = float(arc[-1])
        if length < 1e-9:
            raise ValueError(f"part {name!r}: the path has no length")
        # Sections 1.5 times as far apart as the segments: a tube bends gently between them.
        pitch = 1.5 * 2.0 * np.pi * float(np.mean(r_dense)) / segments
        n_body = int(np.clip(round(length / max(pitch, 1e-6)), 3, 64))
        s_body = np.linspace(0.0, length, n_body + 1)
        centers = np.stack([np.interp(s_body, arc, curve[:, c]) for c in range(3)], axis=1)
        radius = np.interp(s_body, arc, r_dense)
        tang = np.gradient(centers, axis=0)
        tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-12)
        # Parallel transport of `up`: project the previous normal onto each new section.
        v = np.asarray(self.direction(joint, up), dtype=np.float64)
        vs = []
        for t in tang:
            v = v - np.dot(v, t) * t
            if np.linalg.norm(v) < 1e-6:
                v = np.cross(t, [1.0, 0.0, 0.0])
                if np.linalg.norm(v) < 1e-6:
                    v = np.cross(t, [0.0, 1.0, 0.0])
            v = v / np.linalg.norm(v)
            vs.append(v)
        vn = np.stack(vs)
        un = np.cross(vn, tang)
        # Caps: extra sections past each end (s < 0 or s > length): a quarter ellipse.
        n_cap = 4

        def cap(r: float, kind: str) -> list[tuple[float, float]]:
            """(distance past the end, section radius) of a round cap's sections."""
            if kind != "round":
                return []
            ths = [0.5 * np.pi * k / n_cap for k in range(1, n_cap)]
            return [(r * math.sin(th), r * math.cos(th)) for th in ths]

        sec_s: list[float] = []
        sec_c: list[FloatArray] = []
        sec_r: list[float] = []
        sec_f: list[int] = []  # which body section lends its frame
        for ds, rr in reversed(cap(float(radius[0]), start)):  # farthest first
            sec_s.append(-ds)
            sec_c.append(centers[0] - ds * tang[0])
            sec_r.append(rr)
            sec_f.append(0)
        for i in range(len(s_body)):
            sec_s.append(float(s_body[i]))
            sec_c.append(centers[i])
            sec_r.append(float(radius[i]))
            sec_f.append(i)
        for ds, rr in cap(float(radius[-1]), end):
            sec_s.append(length + ds)
            sec_c.append(centers[-1] + ds * tang[-1])
            sec_r.append(rr)
            sec_f.append(len(s_body) - 1)
        u_arr, v_arr = un[sec_f], vn[sec_f]
        phi = 2.0 * np.pi * np.arange(segments) / segments
        cs, sn = squash[0] * np.cos(phi), squash[1] * np.sin(phi)
        c_arr, r_arr = np.stack(sec_c), np.asarray(sec_r)
        rings = c_arr[:, None, :] + r_arr[:, None, None] * (
            cs[None, :, None] * u_arr[:, None, :] + sn[None, :, None] * v_arr[:, None, :]
        )

        def pole(i: int, sign: float, kind: str) -> FloatArray:
            r = float(radius[i])
            reach = {"round": r, "point": 1.5 * r, "flat": 0.0}[kind]
            return np.asarray(centers[i] + sign * reach * tang[i], dtype=np.float64)

        pole0, pole1 = pole(0, -1.0, start), pole(len(s_body) - 1, 1.0, end)
        verts, tris = _close_rings(pole0, rings, pole1)
        s_vert = np.concatenate(
            [
                [float(np.dot(pole0 - centers[0], tang[0]))],
                np.repeat(np.asarray(sec_s), segments),
                [length + float(np.dot(pole1 - centers[-1], tang[-1]))],
            ]
        )
        skin = None
        if chain is not None and not rigid:
            skin = self._chain_skin(list(chain), curve, arc, s_vert, float(np.mean(rad)) * blend)
        col_end = None if tip_color is None else np.asarray(tip_color, dtype=np.float64)
        self._add_part(
            name,
            joint,
            verts,
            tris,
            (pts[0], pts[-1]),
            blend * float(np.mean(rad)),
            color,
            belly,
            rigid,
            skin,
            None if col_end is None else (col_end, np.clip(s_vert / length, 0.0, 1.0)),
        )
        if mirror:
            self.tube(
                mirror_name(name),
                mirror_name(joint),
                [MIRROR_X @ np.asarray(q, float) for q in path],
                radii,
                color,
                squash,
                MIRROR_X @ np.asarray(up, float),
                start,
                end,
                None if chain is None else [mirror_name(c) for c in chain],
                rigid,
                belly,
                tip_color,
                blend,
                segments,
            )

    def spike(
        self, name: str, joint: str, path: Sequence[Point], radii: Sequence[float], color: Color,
        segments: int = 6, tip_color: Color | None = None,
    ) -> None:
        """A claw, tooth or fang: a :meth:`tube` (same ``path``, ``radii``, ``color``) with a
        round base and a point, skinned rigidly to ``joint``, on the left (``name`` has a
        ``left`` token) and mirrored to the right."""
        self.tube(
            name, joint, path, radii, color, start="round", end="point", rigid=True,
            tip_color=tip_color, segments=segments, mirror=True,
        )

    def _chain_skin(
        self,
        chain: list[str],
        curve: FloatArray,
        arc: FloatArray,
        s_vert: FloatArray,
        width: float,
    ) -> tuple[IntArray, FloatArray]:
        """Weights handing a tube over along ``chain`` by arc length ``s_vert`` of each vertex.

        Joint k's position projects to arc length sigma_k on the centre line; a section between
        sigma_k and sigma_k+1 follows joint k (the bone from k to k+1), blended smoothly with
        joint k-1 over +-``width`` around sigma_k (less if the joints are closer).
        """
        idx = [self._joint_index(c) for c in chain]
        sig = []
        for j in idx:
            pos = self._joints[j].world[:3, 3]
            sig.append(float(arc[int(np.argmin(np.linalg.norm(curve - pos, axis=1)))]))
        if any(b <= a for a, b in itertools.pairwise(sig)):
            raise ValueError(f"chain {chain}: joints must lie in order along the tube's path")
        n = s_vert.shape[0]
        joints = np.tile(np.asarray([idx[0]] * MAX_INFLUENCES, dtype=np.int64), (n, 1))
        weights = np.zeros((n, MAX_INFLUENCES))
        weights[:, 0] = 1.0
        for k in range(1, len(idx)):
            gap = min(sig[k] - sig[k - 1], sig[k + 1] - sig[k] if k + 1 < len(idx) else np.inf)
            h = max(min(width, 0.45 * gap), 1e-4)
            t = _smoothstep((s_vert - (sig[k] - h)) / (2.0 * h))
            past = s_vert >= sig[k] - h
            # Where this joint takes over: (1 - t) to the previous bone, t to this one.
            joints[past, 0] = idx[k - 1]
            joints[past, 1] = idx[k]
            weights[past, 0] = 1.0 - t[past]
            weights[past, 1] = t[past]
        weights[:, 2:] = 0.0
        done = weights[:, 1] >= 1.0  # wholly on the next bone: one influence
        joints[done, 0], weights[done, 0], weights[done, 1] = joints[done, 1], 1.0, 0.0
        joints = np.where(weights > 0.0, joints, joints[:, :1])
        return joints, weights

    def _add_part(
        self,
        name: str,
        joint: str,
        vertices: FloatArray,
        triangles: IntArray,
        axis: tuple[FloatArray, FloatArray],
        blend: float,
        color: Color,
        belly: Color | None,
        rigid: bool = False,
        skin: tuple[IntArray, FloatArray] | None = None,
        fade: tuple[FloatArray, FloatArray] | None = None,
    ) -> None:
        if any(p.name == name for p in self._parts):
            raise ValueError(f"part {name!r} added twice")
        part = _Part(
            name,
            self._joint_index(joint),
            vertices,
            triangles,
            axis,
            max(blend, 1e-3),
            np.asarray(color, dtype=np.float64),
            None if belly is None else np.asarray(belly, dtype=np.float64),
            rigid,
            skin,
            fade,
        )
        self._parts.append(part)

    # -- DOFs and cycles ----------------------------------------------------------------------------

    def dof(
        self,
        name: str,
        joint: str,
        kind: DofKind,
        axis: Sequence[float],
        lower: float,
        upper: float,
        tag: str,
        rest: float = 0.0,
        mirror: bool = False,
    ) -> None:
        """Add an active DOF; ``mirror=True`` adds its mirrored partner and pairs the two.

        ``tag`` must be one of the 15 human joints (:data:`puppetry.human.JOINTS`); the partner
        is tagged with the mirrored human joint.
        """
        if tag not in JOINTS:
            raise ValueError(
                f"DOF {name!r}: tag {tag!r} is not a human joint ({', '.join(JOINTS)})"
            )
        self._joint_index(joint)
        if any(d.name == name for d in self._dofs):
            raise ValueError(f"DOF {name!r} added twice")
        other = mirror_name(name) if mirror else None
        if mirror and other == name:
            raise ValueError(f"DOF {name!r} has no left/right token to mirror")
        ax = tuple(float(a) for a in axis)
        self._dofs.append(
            Dof(name, joint, kind, ax, lower, upper, rest, tag, symmetric=other)  # type: ignore[arg-type]
        )
        if other is not None:
            m_axis = mirror_rotation_axis(ax) if kind == "rot" else mirror_direction(ax)
            self._dofs.append(
                Dof(other, mirror_name(joint), kind, m_axis, lower, upper, rest, MIRROR[tag], name)
            )

    def dof_names(self) -> list[str]:
        """Names of the DOFs added so far, in order."""
        return [d.name for d in self._dofs]

    def cycle(self, name: str, period_s: float, fn: CycleFn) -> None:
        """Add a cyclic clip: ``fn(phase)`` gives offsets from rest for the DOFs it plays.

        The DOFs ``fn`` returns form the mask (1); all others hold their rest value (0).
        Sampling is ``phase = k / M``, k = 0..M-1 with M = round(period * fps), so the frame
        after the last would be phase 1 = phase 0: the clip loops without a seam.
        """
        if any(c[0] == name for c in self._cycles):
            raise ValueError(f"cycle {name!r} added twice")
        self._cycles.append((name, float(period_s), fn))

    # -- assembly ----------------------------------------------------------------------------

    def _bones(self) -> list[list[tuple[FloatArray, FloatArray]]]:
        """Per joint, the segments standing for its bone in the weight computation.

        A joint's bone runs to each child; a leaf joint uses the centre lines of its parts (or
        its own position), so e.g. a trunk tip still gets a bone along its length.
        """
        n = len(self._joints)
        bones: list[list[tuple[FloatArray, FloatArray]]] = [[] for _ in range(n)]
        pos = [j.world[:3, 3] for j in self._joints]
        for i, j in enumerate(self._joints):
            if j.parent >= 0:
                bones[j.parent].append((pos[j.parent], pos[i]))
        for i in range(n):
            if not bones[i]:
                bones[i] = [p.axis for p in self._parts if p.joint == i] or [(pos[i], pos[i])]
        return bones

    def _weights(
        self, part: _Part, bones: list[list[tuple[FloatArray, FloatArray]]]
    ) -> tuple[IntArray, FloatArray]:
        """Joint indices and weights (V, 4) for one part's vertices.

        Only the part's joint, its parent and its children compete, so a vertex never follows
        an unrelated bone that happens to be near (the other front leg, say). Each candidate's
        weight falls off as a Gaussian of how much farther its bone is than the nearest one,
        over the part's blend width: a smooth hand-over around joints, rigid elsewhere.
        """
        j = part.joint
        cands = [j] + ([self._joints[j].parent] if self._joints[j].parent >= 0 else [])
        cands += [i for i, jt in enumerate(self._joints) if jt.parent == j]
        dist = np.stack(
            [
                np.min(
                    np.stack([_segment_distance(part.vertices, a, b) for a, b in bones[c]]), axis=0
                )
                for c in cands
            ],
            axis=1,
        )  # (V, C)
        w = np.exp(-(((dist - dist.min(axis=1, keepdims=True)) / part.blend) ** 2))
        order = np.argsort(-w, axis=1, kind="stable")[:, :MAX_INFLUENCES]
        top_w = np.take_along_axis(w, order, axis=1)
        top_w[top_w < 1e-3] = 0.0  # negligible influences only cost time downstream
        top_w /= top_w.sum(axis=1, keepdims=True)
        idx = np.asarray(cands, dtype=np.int64)[order]
        if idx.shape[1] < MAX_INFLUENCES:  # fewer candidates than slots: pad with zero weight
            pad = MAX_INFLUENCES - idx.shape[1]
            idx = np.concatenate([idx, np.full((idx.shape[0], pad), j)], axis=1)
            top_w = np.concatenate([top_w, np.zeros((top_w.shape[0], pad))], axis=1)
        idx = np.where(top_w > 0.0, idx, j)
        return idx, top_w

    def _mesh(self) -> Mesh:
        if not self._parts:
            raise ValueError(f"creature {self.name!r} has no body parts")
        bones = self._bones()
        verts, tris, joints, weights, colors = [], [], [], [], []
        groups: list[VertexGroup] = []
        base = 0
        for part in self._parts:
            verts.append(part.vertices)
            tris.append(part.triangles + base)
            nv = part.vertices.shape[0]
            groups.append(VertexGroup(part.name, base + np.arange(nv), part.joint, part.rigid))
            base += nv
            if part.rigid:
                idx = np.full((nv, MAX_INFLUENCES), part.joint, dtype=np.int64)
                w = np.zeros((nv, MAX_INFLUENCES))
                w[:, 0] = 1.0
            elif part.skin is not None:
                idx, w = part.skin
            else:
                idx, w = self._weights(part, bones)
            joints.append(idx)
            weights.append(w)
            col = np.tile(part.color, (nv, 1))
            if part.fade is not None:
                f = (part.fade[1] ** 2)[:, None]  # mostly near the end
                col = (1.0 - f) * col + f * part.fade[0]
            if part.belly is not None:
                n = vertex_normals(part.vertices, part.triangles)
                # Countershading: lighter where the surface faces the ground.
                t = np.clip(-n[:, 1] * 1.4, 0.0, 1.0)[:, None] ** 1.5
                col = (1.0 - t) * col + t * part.belly
            colors.append(col)
        vertices = np.concatenate(verts)
        triangles = np.concatenate(tris)
        return Mesh(
            vertices=vertices,
            triangles=triangles,
            joints=np.concatenate(joints),
            weights=np.concatenate(weights),
            normals=vertex_normals(vertices, triangles),
            colors=np.clip(np.concatenate(colors), 0.0, 1.0),
            groups=groups,
        )

    def _cycle_clip(self, name: str, period_s: float, fn: CycleFn) -> Clip:
        m = max(2, round(period_s * self.fps))
        phase = np.arange(m) / m
        index = {d.name: i for i, d in enumerate(self._dofs)}
        rest = np.array([d.rest for d in self._dofs])
        values = np.tile(rest, (m, 1))
        mask = np.zeros(len(self._dofs))
        for dof_name, offset in fn(phase).items():
            if dof_name not in index:
                raise KeyError(f"cycle {name!r}: no DOF {dof_name!r}; DOFs: {', '.join(index)}")
            i = index[dof_name]
            d = self._dofs[i]
            col = d.rest + np.broadcast_to(np.asarray(offset, dtype=np.float64), (m,))
            # A designer's keyframes never leave the rig's limits; fail loudly rather than clip,
            # since clipping would put flat spots into the cycle.
            if col.min() < d.lower - 1e-9 or col.max() > d.upper + 1e-9:
                raise ValueError(
                    f"cycle {name!r}: DOF {dof_name!r} spans [{col.min():.3f}, {col.max():.3f}], "
                    f"outside its range [{d.lower}, {d.upper}]"
                )
            values[:, i] = col
            mask[i] = 1.0
        if not mask.any():
            raise ValueError(f"cycle {name!r} plays no DOF")
        return Clip(name=name, role="cycle", fps=self.fps, values=values, mask=mask)

    def build(self) -> Creature:
        """The finished creature: rig, skinned mesh, DOFs, ROM clip and cycles."""
        if not self._joints:
            raise ValueError(f"creature {self.name!r} has no joints")
        rest_local = np.stack([j.local for j in self._joints])
        rest_world = np.stack([j.world for j in self._joints])
        rig = Rig(
            joint_names=[j.name for j in self._joints],
            parents=np.array([j.parent for j in self._joints], dtype=np.int64),
            rest_local=rest_local,
            inverse_bind=np.linalg.inv(rest_world).astype(np.float64),
        )
        clips = [generate_rom(self._dofs, fps=self.fps)]
        clips += [self._cycle_clip(n, p, f) for n, p, f in self._cycles]
        return Creature(
            name=self.name,
            rig=rig,
            mesh=self._mesh(),
            dofs=list(self._dofs),
            clips=clips,
            ground_contact=self.ground_contact,
        )
