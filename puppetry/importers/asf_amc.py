"""Acclaim ASF/AMC motion capture (HDM05, the CMU mocap database): parser, forward kinematics,
conversion to the stack.

An ASF file (:func:`read_asf`) is the performer's skeleton, an AMC file (:func:`read_amc`) the
motion of that skeleton, one block per frame. :func:`load_amc` reads both and returns a
:class:`~puppetry.performance.Performance` like the other importers.

ASF (Acclaim Skeleton File v1.10): ``#`` starts a comment; ``(``, ``)`` and ``,`` are
whitespace; keywords are case-insensitive. Read are ``:units`` (``length`` multiplier,
``mass``, ``angle deg|rad``), ``:root`` (``order`` of the root's AMC values, any arrangement of
``TX TY TZ RX RY RZ``; ``axis``, the order of ``orientation``; ``position``; ``orientation``),
``:bonedata`` (``begin`` ... ``end`` blocks with ``id``, ``name``, ``direction``, ``length``,
``axis a b c ORDER``, ``dof`` (any order and subset of ``rx ry rz tx ty tz l``), ``limits``
(parsed, not enforced: captured values outside them are kept)) and ``:hierarchy``
(``parent child child ...`` lines). ``:version``, ``:name``, ``:documentation`` and unknown
sections or bone keywords are skipped.

AMC: optional ``:FULLY-SPECIFIED`` and ``:DEGREES``/``:RADIANS`` header lines (without either
the ASF's ``angle`` unit applies), then for each frame a line with its number, followed by one
line ``bone v1 v2 ...`` per bone with degrees of freedom, its values in the order of the bone's
``dof`` (the root's in the order of ``:root order``). Frame numbers must count up by one. In a
``:FULLY-SPECIFIED`` file every frame must give every bone that has a dof; otherwise a bone left
out of a frame is at its rest pose in that frame. **AMC files carry no frame rate**: it is a
parameter (``fps``, CLI ``--fps``), 120 Hz by default, the rate of HDM05 and of the CMU
database.

Forward kinematics (:meth:`AsfSkeleton.global_positions`), the Acclaim way, with column
vectors: a rotation given as angles plus an axis order (``axis 0 0 20 XYZ``, ``dof rz rx``,
``order ... RX RY RZ``) turns about the fixed axes in the order listed, so ``XYZ`` is
``Rz @ Ry @ Rx``. Each bone's ``C`` is its ``axis`` rotation and ``M`` its frame's dof
rotations; the bone's world rotation is ``parent_world @ C @ M @ C^-1`` and its end is
``start + world @ (direction * length)``, where ``start`` is the parent's end (``direction`` is
given in the world frame of the rest pose, where every rotation is the identity). A ``tx ty tz``
dof moves the bone's start by ``parent_world @ C @ t``; an ``l`` dof adds to its length. The
root is a zero-length bone at ``position + (TX, TY, TZ)`` whose ``orientation`` plays the part of
a bone's ``axis``; every HDM05 and CMU file sets both to zero. The three ``axis`` angles are
taken one per letter of its order (``axis a b c ZYX``: ``a`` about z first); readers differ
there, but only for orders other than ``XYZ``, which no HDM05 or CMU file uses.

The fixed-axis reading is checked on the data: with it the ankles of all 52 HDM05 squats stay
within 0.05-0.17 m horizontally (the root translation comes from the markers, the feet from the
chain of joint angles), the forearm keeps its length although its ``lwrist`` part twists (dof
``ry`` is then a turn about the bone itself) and a squat's asymmetric Euler triples give a
symmetric pose; the moving-axes reading (``R1 @ R2 @ R3``) lets the ankles wander 0.17-1.7 m.

Nodes: node ``i`` is the END of bone ``i`` (the joint at its tip), named like the bone, and
node ``root`` is the root's position; a bone's start is its parent's node. So ``lfemur`` is the
left knee, ``ltibia`` the left ankle.

Units: per the ASF specification the local unit is the inch and ``:units length L`` means the
file holds ``L`` file units per inch (its example: ``length 2.54``, data in cm), so metres =
value / L * 0.0254. The HDM05 and CMU files give ``length 0.45``: 1 unit = 1/0.45 in =
0.05644 m (the CMU FAQ's factor); the rest poses of the five HDM05 actors then measure
1.59-1.76 m from the toes to the end of the head bone, adult sizes. (Multiplying by ``L``
instead, as some tutorials read it, makes them 0.3 m tall.) Root translations are in the same
unit.

Joint map (:data:`ACCLAIM_MAP`, ``acclaim``; the bone names of the Vicon model that HDM05 and
CMU share). The 15 stack joints are bone ends:

==================  ================================  ===========================================
stack joint         node (bone end)                   why
==================  ================================  ===========================================
head                ``head``                          ~10 cm above the skull base: mid-head,
                                                      like NiTE's head
neck                ``thorax``                        the base of the neck, where the clavicles
                                                      start (lowerneck is the neck itself)
torso               mean(``lowerback``, ``upperback``) about half-way between hips and neck, as
                                                      NiTE's torso (the same nodes as the
                                                      ``cmu`` BVH map's Chest + Chest2)
left_shoulder       ``lclavicle``                     the shoulder joint (humerus head)
left_elbow          ``lhumerus``
left_hand           ``lwrist``, else ``lradius``      the wrist: the Vicon model splits the
                                                      forearm into ``lradius`` (elbow flexion)
                                                      and ``lwrist`` (twist, dof ``ry``);
                                                      ``lhand`` (wrist flexion) starts there
left_hip            ``lhipjoint``                     the femur head
left_knee           ``lfemur``
left_foot           ``ltibia``                        the ankle, like NiTE's foot
==================  ================================  ===========================================

and the mirrors with ``r``. A TOML joint map (:mod:`puppetry.importers.joint_maps`) naming bone
ends works too; ``base`` can only be a BVH map there, so it must list all 15 joints.

Conversion to the stack follows :func:`puppetry.importers.bvh.bvh_to_performance`: the ASF frame
is y up (as in HDM05 and CMU), the figure is turned about the vertical to face the sensor (the
performer's right at +x), its mean torso floor position put at ``distance`` m along +z, its floor
(a low percentile of each frame's lowest node, the toes) at ``floor_y``; only a rotation about
the vertical and a translation, never a mirror. The ASF rest pose has the performer's left at
+x and facing +z, a right-handed figure, so left stays left.

Every defect raises :class:`~puppetry.importers.errors.PerformanceImportError` naming the file
and the line; the result passes :func:`puppetry.importers.limits.check_performance` (positions,
rate) like every importer's. Sizes are bounded: an ASF of at most :data:`MAX_ASF_BYTES` and
:data:`MAX_BONES` bones, an AMC read line by line (at most :data:`MAX_LINE_CHARS` a line) with at
most :data:`MAX_AMC_FRAMES` frames. A UTF-8 byte order mark is accepted, undecodable bytes (the
Latin-1 comments of HDM05) are replaced.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from puppetry.human import NUM_JOINTS
from puppetry.importers.errors import PerformanceImportError
from puppetry.importers.joint_maps import JointMap, get_joint_map
from puppetry.importers.limits import MAX_POSITION_M
from puppetry.importers.placement import (
    DEFAULT_PLACEMENT,
    Placement,
    check_bones,
    check_positive,
    face_and_place,
    map_positions,
    placed_performance,
    scale_and_unit,
)
from puppetry.importers.text_lines import bounded_lines
from puppetry.performance import Performance
from puppetry.rotations import axis_rotation, euler_fixed

#: Frame rate assumed for AMC files, which carry none (HDM05 and CMU record at 120 Hz).
DEFAULT_FPS = 120.0
#: Metres per inch, the ASF local unit.
INCH_M = 0.0254
#: Largest ASF file read (a 31-bone skeleton is ~10 kB).
MAX_ASF_BYTES = 4 * 1024 * 1024
#: Most bones in one skeleton.
MAX_BONES = 1000
#: Most frames read from one AMC file: 50 min at 120 Hz (~180 MB of values for 31 bones).
MAX_AMC_FRAMES = 360_000
#: Longest AMC line (a bone line has at most 7 values).
MAX_LINE_CHARS = 4096
#: Frames per forward-kinematics pass (bounds the temporary rotation matrices).
_FK_CHUNK = 8192

_DOFS = ("rx", "ry", "rz", "tx", "ty", "tz", "l")
_AXIS = {"x": 0, "y": 1, "z": 2}
_ROOT_NAME = "root"


# -- data types -----------------------------------------------------------------------------------


@dataclass
class AsfBone:
    """One bone of an ASF skeleton (the root is bone 0, of zero length)."""

    name: str
    direction: np.ndarray  # (3,) unit vector in the rest pose's world frame
    length: float  # file units
    axis: np.ndarray  # (3,) radians, the ``axis`` angles
    axis_order: str  # e.g. "XYZ"
    dof: tuple[str, ...]  # e.g. ("rx", "ry", "rz"); the root's from ``:root order``
    limits: tuple[tuple[float, float], ...] = ()
    parent: int = -1  # index into AsfSkeleton.bones, -1 for the root
    id: int | None = None
    line: int = 0  # line of ``begin`` (of ``:root`` for the root)

    @property
    def c_matrix(self) -> np.ndarray:
        """(3, 3) the bone's ``C``: its axis rotation."""
        return euler_fixed(self.axis, self.axis_order)


@dataclass
class AsfSkeleton:
    """A parsed ASF file."""

    bones: list[AsfBone]  # bones[0] is the root
    length_unit: float = 1.0  # ``:units length``: file units per inch
    angle_unit: str = "deg"
    mass_unit: float = 1.0
    root_position: np.ndarray = field(default_factory=lambda: np.zeros(3))  # file units
    path: str = "<input>"
    name: str = ""
    _index: dict[str, int] = field(default_factory=dict, repr=False)
    _columns: list[int] = field(default_factory=list, repr=False)
    _order: list[int] = field(default_factory=list, repr=False)
    _c: list[np.ndarray] = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        self._index = {b.name.casefold(): i for i, b in enumerate(self.bones)}
        self._columns = []
        col = 0
        for b in self.bones:
            self._columns.append(col)
            col += len(b.dof)
        children: dict[int, list[int]] = {}
        for i, b in enumerate(self.bones):
            children.setdefault(b.parent, []).append(i)
        order: list[int] = []
        todo = [i for i, b in enumerate(self.bones) if b.parent < 0]
        while todo:
            i = todo.pop(0)
            order.append(i)
            todo.extend(children.get(i, []))
        self._order = order
        self._c = [b.c_matrix for b in self.bones]

    @property
    def names(self) -> list[str]:
        """Node names: ``root`` and every bone's name (its end), in file order."""
        return [b.name for b in self.bones]

    @property
    def metres_per_unit(self) -> float:
        """Metres per file length unit: 0.0254 / ``:units length``."""
        return INCH_M / self.length_unit

    @property
    def num_channels(self) -> int:
        """Values per frame (the sum of the dof counts)."""
        return sum(len(b.dof) for b in self.bones)

    def index(self, name: str) -> int:
        """Index of a bone by name, case-insensitive (KeyError if absent)."""
        return self._index[name.casefold()]

    def column(self, i: int) -> int:
        """Column of bone ``i``'s first dof in a motion row."""
        return self._columns[i]

    def rest_positions(self) -> np.ndarray:
        """(N, 3) node positions of the rest pose, file units."""
        return self.global_positions(np.zeros((1, self.num_channels)))[0]

    def global_positions(
        self, values: np.ndarray, *, degrees: bool | None = None, scale: float = 1.0
    ) -> np.ndarray:
        """(F, N, 3) world positions of every node (bone ends) for (F, channels) dof values.

        ``degrees`` says whether the rotation values are degrees; None takes the ASF's
        ``angle`` unit. Positions are in file units times ``scale``.
        """
        v = np.asarray(values, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != self.num_channels:
            raise ValueError(f"values must be (frames, {self.num_channels}), got {v.shape}")
        deg = (self.angle_unit == "deg") if degrees is None else degrees
        out = np.empty((v.shape[0], len(self.bones), 3))
        for s in range(0, v.shape[0], _FK_CHUNK):
            out[s : s + _FK_CHUNK] = self._fk(v[s : s + _FK_CHUNK], deg)
        return out * scale

    def _fk(self, v: np.ndarray, degrees: bool) -> np.ndarray:
        n = v.shape[0]
        conv = math.pi / 180.0 if degrees else 1.0
        pos = np.empty((n, len(self.bones), 3))
        rot = np.empty((n, len(self.bones), 3, 3))
        for i in self._order:
            b = self.bones[i]
            col = self._columns[i]
            m: np.ndarray | None = None
            t: np.ndarray | None = None
            extra: np.ndarray | float = 0.0
            for k, d in enumerate(b.dof):
                x = v[:, col + k]
                if d[0] == "r":
                    r = axis_rotation(_AXIS[d[1]], x * conv)
                    m = r if m is None else r @ m
                elif d[0] == "t":
                    if t is None:
                        t = np.zeros((n, 3))
                    t[:, _AXIS[d[1]]] += x
                else:  # "l"
                    extra = extra + x
            c = self._c[i]
            local = None if m is None else c @ m @ c.T
            if b.parent < 0:
                start = np.broadcast_to(self.root_position, (n, 3)) + (0.0 if t is None else t)
                world = np.broadcast_to(np.eye(3), (n, 3, 3)) if local is None else local
            else:
                prot = rot[:, b.parent]
                start = pos[:, b.parent]
                if t is not None:
                    start = start + np.einsum("fab,fb->fa", prot, t @ c.T)
                world = prot if local is None else prot @ local
            rot[:, i] = world
            length = b.length + extra
            if np.ndim(length) == 0 and length == 0.0:
                pos[:, i] = start
            else:
                vec = b.direction[None, :] * np.reshape(length, (-1, 1))
                pos[:, i] = start + np.einsum("fab,fb->fa", world, np.broadcast_to(vec, (n, 3)))
        return pos


@dataclass
class AmcMotion:
    """A parsed AMC file: (frames, channels) values in the skeleton's column order, as read."""

    values: np.ndarray
    degrees: bool
    first_frame: int  # the number of the first frame (1 in HDM05 and CMU)
    fully_specified: bool
    path: str = "<input>"

    @property
    def num_frames(self) -> int:
        """Number of frames."""
        return int(self.values.shape[0])


# -- ASF parsing ----------------------------------------------------------------------------------


def _tokens(text: str) -> list[str]:
    """Tokens of one line: comments cut at ``#``; parentheses and commas are whitespace."""
    text = text.split("#", 1)[0]
    return text.replace("(", " ").replace(")", " ").replace(",", " ").split()


def _number(path: str, line: int, tok: str, what: str, *, allow_inf: bool = False) -> float:
    try:
        value = float(tok)
    except ValueError:
        raise PerformanceImportError(
            path, line, f"expected {what} (a number), found {tok!r}"
        ) from None
    if math.isnan(value) or (math.isinf(value) and not allow_inf):
        raise PerformanceImportError(path, line, f"{what} is not finite ({tok!r})")
    return value


class _Stream:
    """(token, line) pairs of a section, consumed in order."""

    def __init__(self, path: str, items: list[tuple[str, int]], end_line: int) -> None:
        self.path = path
        self.items = items
        self.pos = 0
        self.end_line = end_line

    def more(self) -> bool:
        return self.pos < len(self.items)

    def peek(self) -> tuple[str, int] | None:
        return self.items[self.pos] if self.pos < len(self.items) else None

    def next(self, what: str) -> tuple[str, int]:
        if self.pos >= len(self.items):
            raise PerformanceImportError(self.path, self.end_line, f"expected {what}, found none")
        self.pos += 1
        return self.items[self.pos - 1]

    def numbers(self, count: int, what: str, *, allow_inf: bool = False) -> list[float]:
        out = []
        for _ in range(count):
            tok, line = self.next(what)
            out.append(_number(self.path, line, tok, what, allow_inf=allow_inf))
        return out

    def skip_line(self, line: int) -> None:
        while self.pos < len(self.items) and self.items[self.pos][1] == line:
            self.pos += 1


def _read_text(path: Path, limit: int, what: str) -> str:
    try:
        size = path.stat().st_size
        if size > limit:
            raise PerformanceImportError(
                path, None, f"{what} of {size} bytes is larger than the limit of {limit} bytes"
            )
        with path.open("r", encoding="utf-8-sig", errors="replace") as fh:
            text = fh.read(limit + 1)
    except OSError as e:
        raise PerformanceImportError(path, None, f"cannot read: {e.strerror or e}") from None
    if len(text) > limit:
        raise PerformanceImportError(path, None, f"{what} is larger than {limit} characters")
    return text


def _is_order(tok: str, letters: str = "xyz") -> bool:
    low = tok.lower()
    return len(low) == len(letters) and sorted(low) == sorted(letters)


def parse_asf(text: str, path: str | Path = "<input>") -> AsfSkeleton:
    """Parse ASF text; raises :class:`PerformanceImportError` with the line on any defect."""
    path = str(path)
    text = text.removeprefix("\ufeff")
    # Sections: keyword line -> the (token, line) pairs up to the next keyword line.
    sections: list[tuple[str, int, list[str], list[tuple[str, int]]]] = []
    last_line = 1
    for no, raw in enumerate(text.splitlines(), start=1):
        last_line = no
        toks = _tokens(raw)
        if not toks:
            continue
        if toks[0].startswith(":"):
            sections.append((toks[0][1:].lower(), no, toks[1:], []))
        elif sections:
            if sections[-1][0] != "documentation":
                sections[-1][3].extend((t, no) for t in toks)
        else:
            raise PerformanceImportError(
                path,
                no,
                f"expected an ASF keyword such as ':version' or ':root', found {toks[0]!r}",
            )
    kinds = [s[0] for s in sections]
    for need in ("root", "bonedata", "hierarchy"):
        if need not in kinds:
            raise PerformanceImportError(path, last_line, f"not an ASF file: no :{need} section")
    dup = next((k for k in ("units", "root", "bonedata", "hierarchy") if kinds.count(k) > 1), None)
    if dup:
        line = [s[1] for s in sections if s[0] == dup][1]
        raise PerformanceImportError(path, line, f"second :{dup} section")

    length_unit, mass_unit, angle_unit, name = 1.0, 1.0, "deg", ""
    root_order: tuple[str, ...] = ("tx", "ty", "tz", "rx", "ry", "rz")
    root_axis = "XYZ"
    root_pos = np.zeros(3)
    root_orient = np.zeros(3)
    root_line = 0
    bones: list[AsfBone] = []
    hierarchy: list[tuple[str, int]] = []
    hier_line = 0

    def end_of(idx: int) -> int:
        return sections[idx + 1][1] - 1 if idx + 1 < len(sections) else last_line

    for idx, (kind, line, rest, items) in enumerate(sections):
        s = _Stream(path, [(t, line) for t in rest] + items, end_of(idx))
        if kind == "name":
            name = " ".join(rest)
        elif kind == "units":
            while s.more():
                key, kline = s.next("a unit")
                low = key.lower()
                if low in ("length", "mass"):
                    tok, vline = s.next(f"the {low} multiplier")
                    value = _number(path, vline, tok, f"the {low} multiplier")
                    if not value > 0:
                        raise PerformanceImportError(
                            path, vline, f"the {low} multiplier must be positive, got {tok}"
                        )
                    if low == "length":
                        length_unit = value
                    else:
                        mass_unit = value
                elif low == "angle":
                    tok, vline = s.next("the angle unit (deg or rad)")
                    if tok.lower() not in ("deg", "rad"):
                        raise PerformanceImportError(
                            path, vline, f"angle unit must be deg or rad, found {tok!r}"
                        )
                    angle_unit = tok.lower()
                else:
                    s.skip_line(kline)
        elif kind == "root":
            root_line = line
            while s.more():
                key, kline = s.next("a root field")
                low = key.lower()
                if low == "order":
                    toks = []
                    while s.more() and s.items[s.pos][1] == kline:
                        toks.append(s.next("a root channel")[0].lower())
                    bad = [t for t in toks if t not in _DOFS[:6]]
                    if bad or len(set(toks)) != len(toks):
                        raise PerformanceImportError(
                            path,
                            kline,
                            f"root order must list each of TX TY TZ RX RY RZ at most once, "
                            f"found {' '.join(toks).upper() or 'nothing'}",
                        )
                    root_order = tuple(toks)
                elif low == "axis":
                    tok, aline = s.next("the root axis order")
                    if not _is_order(tok):
                        raise PerformanceImportError(
                            path, aline, f"root axis must be an order like XYZ, found {tok!r}"
                        )
                    root_axis = tok.upper()
                elif low == "position":
                    root_pos = np.array(s.numbers(3, "a root position value"))
                elif low == "orientation":
                    root_orient = np.array(s.numbers(3, "a root orientation value"))
                else:
                    s.skip_line(kline)
        elif kind == "bonedata":
            while s.more():
                tok, bline = s.next("begin")
                if tok.lower() != "begin":
                    raise PerformanceImportError(
                        path, bline, f"expected 'begin' of a bone, found {tok!r}"
                    )
                bones.append(_parse_bone(s, bline, angle_unit))
                if len(bones) > MAX_BONES:
                    raise PerformanceImportError(
                        path, bline, f"more than {MAX_BONES} bones (the limit)"
                    )
        elif kind == "hierarchy":
            hierarchy = [(t, ln) for t, ln in s.items]
            hier_line = line

    conv = math.pi / 180.0 if angle_unit == "deg" else 1.0
    root = AsfBone(
        _ROOT_NAME,
        np.zeros(3),
        0.0,
        root_orient * conv,
        root_axis,
        root_order,
        line=root_line,
    )
    all_bones = [root, *bones]
    seen: dict[str, int] = {}
    for i, b in enumerate(all_bones):
        key = b.name.casefold()
        if key in seen:
            raise PerformanceImportError(path, b.line, f"duplicate bone name {b.name!r}")
        seen[key] = i
    _link(path, all_bones, seen, hierarchy, hier_line)
    return AsfSkeleton(
        all_bones,
        length_unit=length_unit,
        angle_unit=angle_unit,
        mass_unit=mass_unit,
        root_position=root_pos,
        path=path,
        name=name,
    )


def _parse_bone(s: _Stream, begin_line: int, angle_unit: str) -> AsfBone:
    path = s.path
    conv = math.pi / 180.0 if angle_unit == "deg" else 1.0
    name: str | None = None
    bone_id: int | None = None
    direction: list[float] | None = None
    length: float | None = None
    axis = [0.0, 0.0, 0.0]
    axis_order = "XYZ"
    dof: tuple[str, ...] = ()
    limits: tuple[tuple[float, float], ...] = ()
    while True:
        key, kline = s.next("'end' of the bone that begins at line " + str(begin_line))
        low = key.lower()
        if low == "end":
            break
        if low == "begin":
            raise PerformanceImportError(
                path, kline, f"'begin' inside the bone that begins at line {begin_line}"
            )
        if low == "id":
            tok, line = s.next("the bone id")
            bone_id = int(_number(path, line, tok, "the bone id"))
        elif low == "name":
            name, _ = s.next("the bone name")
        elif low == "direction":
            direction = s.numbers(3, "a direction value")
        elif low == "length":
            tok, line = s.next("the bone length")
            length = _number(path, line, tok, "the bone length")
            if length < 0:
                raise PerformanceImportError(path, line, f"negative bone length {tok}")
        elif low == "axis":
            axis = s.numbers(3, "an axis angle")
            nxt = s.peek()
            if nxt is not None and nxt[1] == kline and _is_order(nxt[0]):
                axis_order = s.next("the axis order")[0].upper()
            elif nxt is not None and nxt[1] == kline:
                raise PerformanceImportError(
                    path, kline, f"axis order must be like XYZ, found {nxt[0]!r}"
                )
        elif low == "dof":
            toks = []
            while s.more() and s.items[s.pos][1] == kline:
                toks.append(s.next("a dof")[0].lower())
            bad = [t for t in toks if t not in _DOFS]
            if bad:
                raise PerformanceImportError(
                    path, kline, f"unknown dof {bad[0]!r}; expected rx ry rz tx ty tz l"
                )
            if len(set(toks)) != len(toks):
                raise PerformanceImportError(path, kline, "a dof is listed twice")
            dof = tuple(toks)
        elif low == "limits":
            if not dof:
                raise PerformanceImportError(path, kline, "limits before (or without) dof")
            vals = s.numbers(2 * len(dof), "a limit", allow_inf=True)
            limits = tuple((vals[2 * k], vals[2 * k + 1]) for k in range(len(dof)))
        else:
            s.skip_line(kline)
    if name is None:
        raise PerformanceImportError(path, begin_line, "bone without a name")
    if length is None:
        raise PerformanceImportError(path, begin_line, f"bone {name!r} has no length")
    d = np.array(direction if direction is not None else [0.0, 0.0, 0.0])
    norm = float(np.linalg.norm(d))
    if length > 0 and not norm > 1e-9:
        raise PerformanceImportError(
            path, begin_line, f"bone {name!r} has a length but no direction"
        )
    unit = d / norm if norm > 1e-9 else d
    return AsfBone(
        name,
        unit,
        length,
        np.array(axis) * conv,
        axis_order,
        dof,
        limits,
        id=bone_id,
        line=begin_line,
    )


def _link(
    path: str,
    bones: list[AsfBone],
    index: dict[str, int],
    hierarchy: list[tuple[str, int]],
    hier_line: int,
) -> None:
    """Set every bone's parent from the ``:hierarchy`` tokens; the tree must reach all bones."""
    lines: dict[int, list[str]] = {}
    for tok, line in hierarchy:
        lines.setdefault(line, []).append(tok)
    for line, toks in sorted(lines.items()):
        if [t.lower() for t in toks] in (["begin"], ["end"]):
            continue
        if len(toks) < 2:
            raise PerformanceImportError(
                path, line, f"hierarchy line needs a parent and its children, found {toks[0]!r}"
            )
        parent, *children = toks
        if parent.casefold() not in index:
            raise PerformanceImportError(
                path, line, f"hierarchy names bone {parent!r}, which :bonedata does not define"
            )
        p = index[parent.casefold()]
        for child in children:
            c = index.get(child.casefold())
            if c is None:
                raise PerformanceImportError(
                    path, line, f"hierarchy names bone {child!r}, which :bonedata does not define"
                )
            if c == 0:
                raise PerformanceImportError(path, line, "the root cannot be a child")
            if bones[c].parent >= 0:
                raise PerformanceImportError(
                    path, line, f"bone {child!r} is given a second parent ({parent!r})"
                )
            bones[c].parent = p
    # Everything must hang from the root (this also rules out cycles).
    reached = {0}
    changed = True
    while changed:
        changed = False
        for i, b in enumerate(bones):
            if i not in reached and b.parent in reached:
                reached.add(i)
                changed = True
    missing = [b for i, b in enumerate(bones) if i not in reached]
    if missing:
        raise PerformanceImportError(
            path,
            hier_line,
            f"bone {missing[0].name!r} (line {missing[0].line}) is not connected to the root in "
            f":hierarchy",
        )


def read_asf(path: str | Path) -> AsfSkeleton:
    """Read and parse an ASF file (bounded by :data:`MAX_ASF_BYTES`)."""
    p = Path(path)
    if not p.is_file():
        raise PerformanceImportError(p, None, "no such ASF file")
    return parse_asf(_read_text(p, MAX_ASF_BYTES, "ASF file"), p)


# -- AMC parsing ----------------------------------------------------------------------------------


def _lines(path: Path) -> Iterator[tuple[int, str]]:
    """(line number, text) of a text file, one at a time, each at most MAX_LINE_CHARS."""
    try:
        fh = path.open("r", encoding="utf-8-sig", errors="replace", newline=None)
    except OSError as e:
        raise PerformanceImportError(path, None, f"cannot read: {e.strerror or e}") from None
    with fh:
        too_long = f"line longer than {MAX_LINE_CHARS} characters"
        yield from bounded_lines(fh, path, MAX_LINE_CHARS, too_long)


def parse_amc_lines(
    lines: Iterator[tuple[int, str]] | list[tuple[int, str]],
    skeleton: AsfSkeleton,
    path: str | Path = "<input>",
    *,
    max_frames: int = MAX_AMC_FRAMES,
) -> AmcMotion:
    """Parse AMC lines ((number, text) pairs) against ``skeleton``; errors name the line."""
    path = str(path)
    asf_name = Path(skeleton.path).name
    ncols = skeleton.num_channels
    index = skeleton._index
    spans = [(skeleton.column(i), len(b.dof)) for i, b in enumerate(skeleton.bones)]
    with_dof = [i for i, b in enumerate(skeleton.bones) if b.dof]
    flat: array[float] = array("d")
    row = [0.0] * ncols
    given: set[int] = set()
    fully = False
    degrees: bool | None = None
    frame_no: int | None = None
    frame_line = 0
    first_frame = 0
    count = 0
    isfinite = math.isfinite

    def close_frame() -> None:
        if fully and len(given) < len(with_dof):
            lacking = [skeleton.bones[i].name for i in with_dof if i not in given]
            raise PerformanceImportError(
                path,
                frame_line,
                f"frame {frame_no} lacks bone(s) {', '.join(lacking)} (the file is "
                ":FULLY-SPECIFIED)",
            )
        flat.extend(row)

    for no, raw in lines:
        s = raw.strip()
        if not s or s[0] == "#":
            continue
        if s[0] == ":":
            if frame_no is not None:
                raise PerformanceImportError(
                    path, no, f"keyword {s.split()[0]!r} after the first frame"
                )
            key = s.split()[0].upper()
            if key == ":FULLY-SPECIFIED":
                fully = True
            elif key == ":DEGREES":
                degrees = True
            elif key == ":RADIANS":
                degrees = False
            continue
        toks = s.split()
        head = toks[0]
        if len(toks) == 1 and head.isdigit():
            n = int(head)
            if frame_no is None:
                first_frame = n
            else:
                if n != frame_no + 1:
                    raise PerformanceImportError(
                        path,
                        no,
                        f"frame number {n} after frame {frame_no} (expected {frame_no + 1})",
                    )
                close_frame()
            count += 1
            if count > max_frames:
                raise PerformanceImportError(
                    path, no, f"more than {max_frames} frames (the limit of one file)"
                )
            frame_no, frame_line = n, no
            row = [0.0] * ncols
            given = set()
            continue
        i = index.get(head.casefold())
        if i is None:
            raise PerformanceImportError(
                path, no, f"bone {head!r} is not in the skeleton {asf_name}"
            )
        if frame_no is None:
            raise PerformanceImportError(
                path, no, f"values of bone {head!r} before the first frame number"
            )
        col, k = spans[i]
        if len(toks) - 1 != k:
            what = "no dof" if k == 0 else f"{k} dof ({' '.join(skeleton.bones[i].dof)})"
            raise PerformanceImportError(
                path,
                no,
                f"bone {head!r} has {what} in {asf_name}, but {len(toks) - 1} values are given",
            )
        if i in given:
            raise PerformanceImportError(path, no, f"bone {head!r} given twice in frame {frame_no}")
        given.add(i)
        try:
            vals = [float(t) for t in toks[1:]]
            total = sum(vals)
        except ValueError:
            total = math.nan
        if not isfinite(total):  # a NaN, an infinity or a word among the values
            for j, tok in enumerate(toks[1:], start=1):
                try:
                    value = float(tok)
                except ValueError:
                    value = math.nan
                if not isfinite(value):
                    raise PerformanceImportError(
                        path, no, f"value {j} of bone {head!r} ({tok!r}) is not a finite number"
                    )
            raise PerformanceImportError(path, no, f"values of bone {head!r} are absurdly large")
        row[col : col + k] = vals
    if frame_no is None:
        raise PerformanceImportError(path, None, "no frames in the AMC file")
    close_frame()
    values = np.frombuffer(flat, dtype=np.float64).reshape(count, ncols)  # no copy: peak memory
    return AmcMotion(
        values,
        degrees=(skeleton.angle_unit == "deg") if degrees is None else degrees,
        first_frame=first_frame,
        fully_specified=fully,
        path=path,
    )


def read_amc(
    path: str | Path, skeleton: AsfSkeleton, *, max_frames: int = MAX_AMC_FRAMES
) -> AmcMotion:
    """Read an AMC file line by line against its skeleton."""
    p = Path(path)
    if not p.is_file():
        raise PerformanceImportError(p, None, "no such AMC file")
    return parse_amc_lines(_lines(p), skeleton, p, max_frames=max_frames)


def find_asf(amc_path: str | Path) -> Path:
    """The skeleton of an AMC file when none is given.

    Looked for in the AMC's folder, then in ``../asf/`` beside it (the HDM05 layout). In each,
    the ``.asf`` whose stem is the longest prefix of the AMC's stem wins (``HDM_bd.asf`` for
    ``HDM_bd_squat1Reps_001_120.amc``, ``01.asf`` for CMU's ``01_02.amc``); failing that, the
    folder's only ``.asf``. Raises :class:`PerformanceImportError` when nothing or nothing
    unambiguous is found.
    """
    amc = Path(amc_path)
    stem = amc.stem.casefold()
    folders = [amc.parent, amc.parent.parent / "asf"]
    looked = []
    for folder in folders:
        if not folder.is_dir() or folder in looked:
            continue
        looked.append(folder)
        try:
            asfs = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".asf" and p.is_file())
        except OSError:
            continue
        prefixed = [p for p in asfs if stem.startswith(p.stem.casefold())]
        if prefixed:
            best = max(len(p.stem) for p in prefixed)
            top = [p for p in prefixed if len(p.stem) == best]
            if len(top) == 1:
                return top[0]
        if len(asfs) == 1:
            return asfs[0]
        if len(asfs) > 1:
            raise PerformanceImportError(
                amc,
                None,
                f"{len(asfs)} .asf files in {folder} and none is named like the AMC file; "
                "give the skeleton (--asf)",
            )
    where = " or ".join(str(f) for f in folders)
    raise PerformanceImportError(
        amc, None, f"no .asf skeleton found in {where}; give the skeleton (--asf)"
    )


# -- conversion -----------------------------------------------------------------------------------


def _lr(joint: str, *alts: tuple[str, ...]) -> dict[str, list[tuple[str, ...]]]:
    """``left_<joint>``/``right_<joint>`` entries from bone names without their l/r prefix."""
    return {
        f"{side}_{joint}": [tuple(side[0] + n for n in a) for a in alts]
        for side in ("left", "right")
    }


#: The Vicon/CMU/HDM05 bone ends -> the 15 stack joints (module docstring).
ACCLAIM_MAP = JointMap(
    "acclaim",
    {
        "head": [("head",)],
        "neck": [("thorax",)],
        "torso": [("lowerback", "upperback")],
        **_lr("shoulder", ("clavicle",)),
        **_lr("elbow", ("humerus",)),
        **_lr("hand", ("wrist",), ("radius",)),
        **_lr("hip", ("hipjoint",)),
        **_lr("knee", ("femur",)),
        **_lr("foot", ("tibia",)),
    },
)

def _check_translations(skeleton: AsfSkeleton, motion: AmcMotion, scale: float) -> None:
    """Refuse translation and length values beyond MAX_POSITION_M before the FK loses precision."""
    cols = [
        skeleton.column(i) + k
        for i, b in enumerate(skeleton.bones)
        for k, d in enumerate(b.dof)
        if d[0] in "tl"
    ]
    if not cols or motion.num_frames == 0:
        return
    far = np.abs(motion.values[:, cols]) * scale > MAX_POSITION_M
    if far.any():
        frame, c = (int(v) for v in np.argwhere(far)[0])
        raise PerformanceImportError(
            motion.path,
            None,
            f"frame {motion.first_frame + frame}: a translation of "
            f"{abs(float(motion.values[frame, cols[c]])) * scale:g} m, beyond MAX_POSITION_M = "
            f"{MAX_POSITION_M:g} m (wrong units?)",
        )


def acclaim_to_performance(
    skeleton: AsfSkeleton,
    motion: AmcMotion,
    *,
    fps: float = DEFAULT_FPS,
    joint_map: JointMap | str | Path | Mapping[str, object] | None = None,
    placement: Placement = DEFAULT_PLACEMENT,
) -> Performance:
    """Convert a parsed ASF skeleton and AMC motion into a :class:`Performance`.

    Args:
        skeleton, motion: the parsed files.
        fps: the frame rate (AMC files carry none).
        joint_map: None or ``"acclaim"`` for :data:`ACCLAIM_MAP`; otherwise a
            :class:`JointMap`, a TOML file or a ``[map]``-like table naming bone ends.
        placement: scale, distance, floor, facing, anchor, performer and source
            (:class:`~puppetry.importers.placement.Placement`); a None ``scale`` uses
            ``:units length`` (module docstring), a None ``source`` is ``amc:<file name>``.
    """
    check_positive("fps", fps)
    placement.check()
    scale, unit = scale_and_unit(
        placement.scale,
        lambda: (
            skeleton.metres_per_unit,
            f"acclaim length {skeleton.length_unit:g} (1/{skeleton.length_unit:g} in)",
        ),
    )
    if motion.values.shape[1] != skeleton.num_channels:
        raise ValueError("the motion does not belong to this skeleton")
    if joint_map is None or (isinstance(joint_map, str) and joint_map == "acclaim"):
        jm = ACCLAIM_MAP
    else:
        jm = get_joint_map(joint_map)
    resolved = jm.resolve(skeleton.names, skeleton.path)
    _check_translations(skeleton, motion, scale)

    # Forward kinematics in chunks; only the 15 joints and each frame's lowest point are kept.
    n = motion.num_frames
    j15 = np.empty((n, NUM_JOINTS, 3))
    lowest = np.empty(n)
    for s in range(0, n, _FK_CHUNK):
        world = skeleton.global_positions(
            motion.values[s : s + _FK_CHUNK], degrees=motion.degrees, scale=scale
        )
        j15[s : s + _FK_CHUNK] = map_positions(world, resolved)
        lowest[s : s + _FK_CHUNK] = world[:, :, 1].min(axis=1)
    check_bones(j15, jm, skeleton.path, "bones")

    j15, heading = face_and_place(j15, lowest, placement)

    rest = skeleton.rest_positions() * scale
    info = {
        "format": "amc",
        "file": str(motion.path),
        "asf": str(skeleton.path),
        "joint_map": jm.name,
        "unit": unit,
        "scale_m_per_unit": f"{scale:.6g}",
        "figure_height_m": f"{float(rest[:, 1].max() - rest[:, 1].min()):.3f}",
        "facing_deg_in_file": f"{math.degrees(heading):.1f}",
        "distance_m": f"{placement.distance:g}",
        "floor_y_m": f"{placement.floor_y:g}",
        "amc_frames": str(n),
        "amc_fps": f"{fps:g}",
        "amc_fps_from": "given (AMC files carry no frame rate)",
    }
    return placed_performance(
        j15,
        fps,
        placement,
        default_source=f"amc:{Path(motion.path).name}",
        info=info,
        path=motion.path,
    )


def load_amc(
    amc_path: str | Path,
    asf_path: str | Path | None = None,
    fps: float = DEFAULT_FPS,
    *,
    joint_map: JointMap | str | Path | Mapping[str, object] | None = None,
    placement: Placement = DEFAULT_PLACEMENT,
    max_frames: int = MAX_AMC_FRAMES,
) -> Performance:
    """Import an AMC motion with its ASF skeleton as a :class:`Performance` (stack convention).

    ``asf_path`` None finds the skeleton beside the motion (:func:`find_asf`). ``fps`` is the
    capture rate, which AMC files do not record (120 Hz for HDM05 and CMU). The other
    arguments are those of :func:`acclaim_to_performance`.
    """
    amc = Path(amc_path)
    if not amc.is_file():
        raise PerformanceImportError(amc, None, "no such AMC file")
    check_positive("fps", fps)  # before reading two files for nothing
    asf = find_asf(amc) if asf_path is None else Path(asf_path)
    skeleton = read_asf(asf)
    motion = read_amc(amc, skeleton, max_frames=max_frames)
    return acclaim_to_performance(
        skeleton, motion, fps=fps, joint_map=joint_map, placement=placement
    )
