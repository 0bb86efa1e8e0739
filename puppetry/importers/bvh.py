"""Biovision Hierarchy (BVH) motion files: parser, forward kinematics, conversion to the stack.

Parsing (:func:`parse_bvh`, :func:`read_bvh`) accepts the usual variations: ``ROOT``/``JOINT``
blocks with ``OFFSET`` and ``CHANNELS`` (any number and order of ``Xposition`` .. ``Zrotation``,
case-insensitive), ``End Site`` blocks, braces on their own line or not, tabs, CRLF, several
roots, and a ``MOTION`` section with ``Frames:`` and ``Frame Time:`` followed by one frame per
line. It rejects, with file and line: a frame count that does not match the lines present, a
motion line whose number of values differs from the hierarchy's channel count, non-numeric or
non-finite values, and malformed hierarchy statements. A UTF-8 byte order mark is skipped.

Bounds (size bombs, absurd values): the file is read line by line, never whole; lines longer
than :data:`MAX_LINE_CHARS`, more than :data:`MAX_FRAMES` frames, :data:`MAX_JOINTS` nodes or
joints nested deeper than :data:`MAX_DEPTH`, and a ``Frame Time`` outside
[:data:`MIN_FRAME_TIME_S`, :data:`MAX_FRAME_TIME_S`] are refused with the limit's name.

Forward kinematics (:meth:`BvhFile.global_positions`) follows the BVH convention: a joint's
local transform is ``T(translation) @ R1 @ R2 @ R3`` with the rotations in the order the
``CHANNELS`` statement lists them (degrees, intrinsic), and a point's world position is the
parent's world transform applied to the local one. End sites are points (named
``"<parent>_end"``) positioned by their ``OFFSET`` in the parent's frame.

Position channels: exporters disagree whether a non-root joint's position channels replace its
``OFFSET`` (Blender-style, the value written is the full local translation) or add to it
(the root of most files, whose channel is the displacement from the rest offset). With
``position_channels="auto"`` each joint is decided from the data: if the median channel value is
closer to the ``OFFSET`` than to zero the channel replaces it, otherwise it adds to it. Both
readings agree when the offset is zero, as for most roots.

Conversion to the stack (:func:`bvh_to_performance`): scale to metres (see
:func:`detect_scale`), map the BVH joints onto the 15 stack joints
(:mod:`puppetry.importers.joint_maps`), then place the figure in front of the sensor: rotate
about the vertical so the performer faces the sensor (looks along -z; their right hand at +x,
per :mod:`puppetry.human`), put the figure's mean floor position at ``distance`` metres along
+z on the sensor axis, and its floor (the feet's soles, estimated from the data) at
``floor_y`` (the sensor 1 m above the floor by default). Only rotations about the vertical and
translations are applied, never a mirror, so left stays left.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from puppetry.importers.errors import PerformanceImportError
from puppetry.importers.joint_maps import JointMap, auto_joint_map, get_joint_map
from puppetry.importers.placement import (
    DEFAULT_PLACEMENT,
    Placement,
    check_bones,
    face_and_place,
    map_positions,
    placed_performance,
    scale_and_unit,
)
from puppetry.performance import Performance
from puppetry.rotations import axis_rotation

# -- limits (size bombs, absurd values) ----------------------------------------------------------
#: Longest line read (characters): a motion line of 100 joints x 6 channels is about 8 KB.
MAX_LINE_CHARS = 1024 * 1024
#: Most motion frames (30 min at 120 Hz).
MAX_FRAMES = 216_000
#: Most hierarchy nodes (joints and end sites).
MAX_JOINTS = 1_000
#: Deepest joint nesting (a human skeleton is under 30 deep).
MAX_DEPTH = 100
#: Shortest and longest ``Frame Time`` (seconds): 10 kHz and one frame per 10 s.
MIN_FRAME_TIME_S = 1e-4
MAX_FRAME_TIME_S = 10.0

#: Unit candidates for :func:`detect_scale`: name -> metres per file unit. ``cmu`` is the unit of
#: the CMU motion capture database (ASF ``length 0.45``: 1 unit = 1/0.45 inch = 0.05644 m).
UNITS: dict[str, float] = {
    "m": 1.0,
    "cm": 0.01,
    "mm": 0.001,
    "in": 0.0254,
    "cmu": 0.0254 / 0.45,
}
#: The figure size :func:`detect_scale` expects (metres): the rest pose's largest extent, which
#: for a standing figure is its height from the soles to the last head joint, a little less than
#: stature (the head's end site seldom reaches the crown).
TYPICAL_FIGURE_M = 1.6

_CHANNEL_NAMES = {
    "xposition": "Xposition",
    "yposition": "Yposition",
    "zposition": "Zposition",
    "xrotation": "Xrotation",
    "yrotation": "Yrotation",
    "zrotation": "Zrotation",
}
_AXIS = {"X": 0, "Y": 1, "Z": 2}


@dataclass
class BvhJoint:
    """One node of the hierarchy (a joint or an end site)."""

    name: str
    parent: int  # index into BvhFile.joints, -1 for a root
    offset: np.ndarray  # (3,) in file units
    channels: tuple[str, ...]  # canonical names, e.g. ("Zrotation", "Yrotation", "Xrotation")
    channel_start: int  # column of the first channel in a motion line
    end_site: bool = False
    line: int = 0  # line of the ROOT/JOINT/End Site statement


@dataclass
class BvhFile:
    """A parsed BVH file: hierarchy plus the (frames, channels) motion matrix in file units."""

    joints: list[BvhJoint]
    frame_time: float
    motion: np.ndarray
    path: str = "<input>"
    motion_line: int = 0  # line of the first motion frame
    _index: dict[str, int] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self._index = {j.name: i for i, j in enumerate(self.joints)}

    @property
    def names(self) -> list[str]:
        """Names of all nodes (joints and ``<parent>_end`` end sites) in file order."""
        return [j.name for j in self.joints]

    @property
    def num_frames(self) -> int:
        """Number of motion frames."""
        return int(self.motion.shape[0])

    @property
    def num_channels(self) -> int:
        """Channels per motion line."""
        return int(self.motion.shape[1])

    @property
    def fps(self) -> float:
        """1 / Frame Time, snapped to a whole number of Hz within 0.01 %.

        Exporters print Frame Time with 5-7 digits (``0.0083333`` for 120 Hz, ``0.041667``
        for 24 Hz); taken literally those give 120.0005 and 23.9998 Hz and time stamps that
        drift by a millisecond a minute.
        """
        raw = 1.0 / self.frame_time
        whole = round(raw)
        return float(whole) if whole > 0 and abs(raw - whole) <= 1e-4 * raw else raw

    def index(self, name: str) -> int:
        """Index of a node by exact name (KeyError if absent)."""
        return self._index[name]

    def rest_positions(self) -> np.ndarray:
        """(J, 3) node positions of the rest pose (offsets only, no motion), file units."""
        pos = np.zeros((len(self.joints), 3))
        for i, j in enumerate(self.joints):
            pos[i] = j.offset if j.parent < 0 else pos[j.parent] + j.offset
        return pos

    def position_modes(self) -> list[str]:
        """Per node how its position channels combine with its OFFSET: ``add`` or ``replace``.

        The ``auto`` rule of the module docstring; nodes without position channels get ``add``
        (irrelevant for them).
        """
        modes = []
        for j in self.joints:
            cols = _position_columns(j)
            if cols is None or self.num_frames == 0:
                modes.append("add")
                continue
            med = np.median(self.motion[:, cols], axis=0)
            closer_to_offset = np.linalg.norm(med - j.offset) < np.linalg.norm(med)
            modes.append("replace" if closer_to_offset else "add")
        return modes

    def global_positions(self, scale: float = 1.0, position_channels: str = "auto") -> np.ndarray:
        """(F, J, 3) world positions of every node per frame, times ``scale``.

        ``position_channels`` is ``auto``, ``add`` or ``replace`` (see the module docstring).
        """
        if position_channels not in ("auto", "add", "replace"):
            raise ValueError(f"position_channels must be auto, add or replace: {position_channels}")
        modes = (
            self.position_modes()
            if position_channels == "auto"
            else [position_channels] * len(self.joints)
        )
        n = self.num_frames
        nj = len(self.joints)
        world_p = np.zeros((n, nj, 3))
        world_r = np.zeros((n, nj, 3, 3))
        eye = np.broadcast_to(np.eye(3), (n, 3, 3))
        for i, j in enumerate(self.joints):
            trans = np.broadcast_to(j.offset, (n, 3)).astype(np.float64)
            rot = eye
            pcols = _position_columns(j)
            if pcols is not None:
                values = self.motion[:, pcols]
                trans = values if modes[i] == "replace" else trans + values
            for k, ch in enumerate(j.channels):
                if ch.endswith("rotation"):
                    angle = np.radians(self.motion[:, j.channel_start + k])
                    rot = rot @ axis_rotation(_AXIS[ch[0]], angle)
            if j.parent < 0:
                world_p[:, i] = trans
                world_r[:, i] = rot
            else:
                pr = world_r[:, j.parent]
                world_p[:, i] = world_p[:, j.parent] + np.einsum("fab,fb->fa", pr, trans)
                world_r[:, i] = pr @ rot
        return world_p * scale


def _position_columns(j: BvhJoint) -> list[int] | None:
    """Motion columns of X, Y, Z position (in that order), or None without a full set.

    A joint with only one or two position channels is not seen in real files; its position
    channels are ignored (the OFFSET alone places it) rather than guessing what they mean.
    """
    cols = {
        ch[0]: j.channel_start + k for k, ch in enumerate(j.channels) if ch.endswith("position")
    }
    if len(cols) != 3:
        return None
    return [cols["X"], cols["Y"], cols["Z"]]


# -- parsing --------------------------------------------------------------------------------------


class _Tokens:
    """Whitespace tokens with their line numbers; braces are always tokens of their own."""

    def __init__(self, lines: list[str], path: str) -> None:
        self.path = path
        self.items: list[tuple[str, int]] = []
        self.line_text: dict[int, list[str]] = {}
        for no, text in enumerate(lines, start=1):
            toks = text.replace("{", " { ").replace("}", " } ").split()
            self.line_text[no] = toks
            self.items.extend((t, no) for t in toks)
        self.pos = 0

    def peek(self) -> tuple[str, int] | None:
        return self.items[self.pos] if self.pos < len(self.items) else None

    def next(self, expected: str) -> tuple[str, int]:
        if self.pos >= len(self.items):
            last = self.items[-1][1] if self.items else 1
            raise PerformanceImportError(self.path, last, f"file ends early; expected {expected}")
        item = self.items[self.pos]
        self.pos += 1
        return item

    def expect(self, word: str) -> int:
        tok, line = self.next(repr(word))
        if tok.lower() != word.lower():
            raise PerformanceImportError(self.path, line, f"expected {word!r}, found {tok!r}")
        return line

    def number(self, what: str) -> tuple[float, int]:
        tok, line = self.next(what)
        try:
            value = float(tok)
        except ValueError:
            raise PerformanceImportError(
                self.path, line, f"expected {what} (a number), found {tok!r}"
            ) from None
        if not math.isfinite(value):
            raise PerformanceImportError(self.path, line, f"{what} is not finite ({tok!r})")
        return value, line

    def rest_of_line(self, line: int) -> str:
        """Consume the remaining tokens of ``line`` (up to a brace) and join them with spaces."""
        words = []
        while self.pos < len(self.items) and self.items[self.pos][1] == line:
            tok = self.items[self.pos][0]
            if tok in "{}":
                break
            words.append(tok)
            self.pos += 1
        return " ".join(words)


def _parse_node(
    toks: _Tokens, joints: list[BvhJoint], parent: int, kind: str, kind_line: int, ncols: int,
    depth: int = 0,
) -> int:
    """Parse one ROOT/JOINT (its keyword already consumed) and its children; returns ncols."""
    if depth >= MAX_DEPTH:
        raise PerformanceImportError(
            toks.path, kind_line, f"joints nest deeper than {MAX_DEPTH} levels (MAX_DEPTH): not a skeleton"
        )
    if len(joints) >= MAX_JOINTS:
        raise PerformanceImportError(
            toks.path, kind_line, f"more than {MAX_JOINTS} joints and end sites (MAX_JOINTS): not a skeleton"
        )
    name = toks.rest_of_line(kind_line)
    if not name:
        raise PerformanceImportError(toks.path, kind_line, f"{kind} needs a joint name")
    if any(j.name == name for j in joints):
        raise PerformanceImportError(toks.path, kind_line, f"duplicate joint name {name!r}")
    toks.expect("{")
    toks.expect("OFFSET")
    offset = np.array([toks.number(f"OFFSET {a}")[0] for a in "xyz"])
    tok, line = toks.next("CHANNELS")
    if tok.lower() != "channels":
        raise PerformanceImportError(
            toks.path, line, f"expected CHANNELS after the OFFSET of joint {name!r}, found {tok!r}"
        )
    count_f, count_line = toks.number("the channel count")
    count = int(count_f)
    if count != count_f or not 0 <= count <= 6:
        raise PerformanceImportError(
            toks.path, count_line, f"channel count must be 0..6: {count_f}"
        )
    channels = []
    for _ in range(count):
        ch, ch_line = toks.next("a channel name")
        canon = _CHANNEL_NAMES.get(ch.lower())
        if canon is None:
            raise PerformanceImportError(
                toks.path,
                ch_line,
                f"unknown channel {ch!r} in joint {name!r}; expected Xposition, Yposition, "
                "Zposition, Xrotation, Yrotation or Zrotation",
            )
        if canon in channels:
            raise PerformanceImportError(toks.path, ch_line, f"channel {canon} given twice")
        channels.append(canon)
    me = len(joints)
    joints.append(BvhJoint(name, parent, offset, tuple(channels), ncols, False, kind_line))
    ncols += count
    while True:
        tok, line = toks.next("JOINT, End Site or '}'")
        low = tok.lower()
        if tok == "}":
            return ncols
        if low == "joint":
            ncols = _parse_node(toks, joints, me, "JOINT", line, ncols, depth + 1)
        elif low == "end":
            toks.expect("Site")
            end_name = f"{name}_end"
            while any(j.name == end_name for j in joints):
                end_name += "_"
            toks.expect("{")
            toks.expect("OFFSET")
            end_offset = np.array([toks.number(f"End Site OFFSET {a}")[0] for a in "xyz"])
            toks.expect("}")
            joints.append(BvhJoint(end_name, me, end_offset, (), ncols, True, line))
        else:
            raise PerformanceImportError(
                toks.path,
                line,
                f"expected JOINT, End Site or '}}' in joint {name!r}, found {tok!r}",
            )


_FRAMES_RE = re.compile(r"^\s*frames\s*:?\s*(\S+)\s*$", re.IGNORECASE)
_FRAME_TIME_RE = re.compile(r"^\s*frame\s+time\s*:?\s*(\S+)\s*$", re.IGNORECASE)


def parse_bvh(text: str, path: str | Path = "<input>") -> BvhFile:
    """Parse BVH text; raises :class:`PerformanceImportError` with the line on any defect."""
    return _parse(iter(text.removeprefix("\ufeff").splitlines()), str(path))


def _file_lines(fh: Iterator[str], path: str) -> Iterator[str]:
    """Lines of an open file (newline stripped), each at most :data:`MAX_LINE_CHARS` long."""
    readline = fh.readline  # type: ignore[attr-defined]
    no = 0
    while True:
        text = readline(MAX_LINE_CHARS + 1)
        if not text:
            return
        no += 1
        if len(text) > MAX_LINE_CHARS and not text.endswith("\n"):
            raise PerformanceImportError(
                path, no, f"line is longer than {MAX_LINE_CHARS} characters (MAX_LINE_CHARS): not a BVH line"
            )
        yield text.rstrip("\r\n")


def _parse(source: Iterator[str], path: str) -> BvhFile:
    """Parse BVH lines (read lazily: the motion section is never held as text)."""
    head: list[str] = []
    motion_at: int | None = None
    for text in source:
        # The hierarchy ends at the MOTION keyword (on a line of its own).
        if text.strip().upper() == "MOTION":
            motion_at = len(head)
            break
        head.append(text)
        if len(head) > 20 * MAX_JOINTS:
            raise PerformanceImportError(
                path, len(head), f"no MOTION within {20 * MAX_JOINTS} lines (MAX_JOINTS = {MAX_JOINTS})"
            )
    toks = _Tokens(head, path)
    first = toks.peek()
    if first is None or first[0].upper() != "HIERARCHY":
        raise PerformanceImportError(
            path, first[1] if first else 1, "expected HIERARCHY at the start of a BVH file"
        )
    toks.next("HIERARCHY")
    joints: list[BvhJoint] = []
    ncols = 0
    while toks.peek() is not None:
        tok, line = toks.next("ROOT")
        if tok.upper() != "ROOT":
            raise PerformanceImportError(path, line, f"expected ROOT or MOTION, found {tok!r}")
        ncols = _parse_node(toks, joints, -1, "ROOT", line, ncols)
    if not joints:
        raise PerformanceImportError(path, len(head) or 1, "no ROOT joint in the HIERARCHY")
    if motion_at is None:
        raise PerformanceImportError(path, len(head) or 1, "expected a MOTION section")

    # MOTION header: "Frames: N" and "Frame Time: dt", skipping blank lines.
    i = motion_at + 1  # lines consumed so far

    def header(regex: re.Pattern[str], what: str) -> tuple[str, int]:
        nonlocal i
        for text in source:
            i += 1
            if not text.strip():
                continue
            m = regex.match(text)
            if not m:
                raise PerformanceImportError(path, i, f"expected {what}, found {text.strip()!r}")
            return m.group(1), i
        raise PerformanceImportError(path, i, f"file ends early; expected {what}")

    frames_tok, frames_line = header(_FRAMES_RE, "'Frames: <count>'")
    try:
        declared = int(frames_tok)
    except ValueError:
        raise PerformanceImportError(
            path, frames_line, f"frame count must be an integer, found {frames_tok!r}"
        ) from None
    if declared < 0:
        raise PerformanceImportError(path, frames_line, f"negative frame count {declared}")
    if declared > MAX_FRAMES:
        raise PerformanceImportError(
            path, frames_line, f"{declared} frames declared, more than {MAX_FRAMES} (MAX_FRAMES): split the take"
        )
    ft_tok, ft_line = header(_FRAME_TIME_RE, "'Frame Time: <seconds>'")
    try:
        frame_time = float(ft_tok)
    except ValueError:
        raise PerformanceImportError(
            path, ft_line, f"frame time must be a number of seconds, found {ft_tok!r}"
        ) from None
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise PerformanceImportError(path, ft_line, f"frame time must be positive: {ft_tok!r}")
    if not MIN_FRAME_TIME_S <= frame_time <= MAX_FRAME_TIME_S:
        raise PerformanceImportError(
            path, ft_line,
            f"frame time {ft_tok} s is outside [{MIN_FRAME_TIME_S:g}, {MAX_FRAME_TIME_S:g}] s "
            "(MIN_FRAME_TIME_S, MAX_FRAME_TIME_S): it is seconds per frame, e.g. 0.0333333 for 30 Hz",
        )

    first_motion = i + 1
    motion = np.empty((declared, ncols))
    count = 0
    for text in source:
        i += 1
        words = text.split()
        if not words:
            continue
        if count == declared:
            raise PerformanceImportError(
                path,
                i,
                f"more motion lines than the {declared} frames declared at line {frames_line}",
            )
        if len(words) != ncols:
            short = "short" if len(words) < ncols else "long"
            raise PerformanceImportError(
                path,
                i,
                f"motion line is {short}: expected {ncols} values (the channels of the "
                f"hierarchy), found {len(words)}",
            )
        motion[count] = _to_float_matrix([words], [i], ncols, path)[0]
        count += 1
    if count < declared:
        raise PerformanceImportError(
            path,
            i,
            f"truncated: {declared} frames declared at line {frames_line}, file ends after "
            f"{count}",
        )
    return BvhFile(joints, frame_time, motion, path, first_motion)


def _to_float_matrix(
    rows: list[list[str]], row_lines: list[int], ncols: int, path: str
) -> np.ndarray:
    """Convert the motion tokens in one go; on failure find the offending cell for the error."""
    if not rows:
        return np.zeros((0, ncols))
    try:
        m = np.array(rows, dtype=np.float64)
    except ValueError:
        m = None
    if m is not None and np.all(np.isfinite(m)):
        return m
    for words, line in zip(rows, row_lines):
        for col, w in enumerate(words, start=1):
            try:
                v = float(w)
            except ValueError:
                v = None
            if v is None or not math.isfinite(v):
                raise PerformanceImportError(
                    path, line, f"value {col} ({w!r}) is not a finite number"
                )
    raise PerformanceImportError(path, row_lines[0], "motion values are not numbers")


def read_bvh(path: str | Path) -> BvhFile:
    """Read and parse a BVH file (UTF-8, undecodable bytes replaced)."""
    p = Path(path)
    try:
        with p.open(encoding="utf-8-sig", errors="replace") as fh:
            return _parse(_file_lines(fh, str(p)), str(p))
    except OSError as e:
        raise PerformanceImportError(p, None, f"cannot read: {e.strerror or e}") from None


# -- units ----------------------------------------------------------------------------------------


def figure_extent(bvh: BvhFile) -> float:
    """Largest side of the rest pose's bounding box (joints and end sites), file units."""
    rest = bvh.rest_positions()
    return float(np.max(rest.max(axis=0) - rest.min(axis=0)))


def detect_scale(bvh: BvhFile) -> tuple[float, str]:
    """(metres per file unit, unit name) guessed from the figure's size.

    The rest pose's largest extent (:func:`figure_extent`, for a standing figure its height) is
    converted with each of :data:`UNITS` and the unit giving the size nearest (by ratio) to
    :data:`TYPICAL_FIGURE_M` wins. Adjacent candidates differ by a factor of at least 2.2, and
    people are 1.0-2.1 m, so the guess is unambiguous for adult and most child figures; pass
    ``scale`` explicitly for anything else (a figure modelled lying down is still fine, as the
    largest extent is used).
    """
    extent = figure_extent(bvh)
    if not extent > 0:
        raise PerformanceImportError(bvh.path, None, "the rest pose has zero size; pass scale")
    best = min(UNITS.items(), key=lambda kv: abs(math.log(extent * kv[1] / TYPICAL_FIGURE_M)))
    return best[1], best[0]


# -- conversion -----------------------------------------------------------------------------------

_UP = {
    # World (file) axes -> a y-up frame, by proper rotations only.
    "y": np.eye(3),
    "z": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
}


def bvh_to_performance(
    bvh: BvhFile,
    joint_map: JointMap | str | Path | Mapping[str, object] | None = None,
    *,
    placement: Placement = DEFAULT_PLACEMENT,
    up: str = "y",
    position_channels: str = "auto",
) -> Performance:
    """Convert a parsed BVH file into a :class:`Performance` in the stack convention.

    Args:
        bvh: the parsed file.
        joint_map: a :class:`JointMap`, a built-in name (``cmu``, ``rigify``, ``mixamo``), a
            TOML file, a mapping like a TOML ``[map]`` table, or None to pick the first built-in
            map whose joints all exist in the file.
        placement: scale, distance, floor, facing, anchor, performer and source
            (:class:`~puppetry.importers.placement.Placement`); a None ``scale`` is detected
            (:func:`detect_scale`), a None ``source`` is ``bvh:<file name>``.
        up: the file's vertical axis, ``y`` (BVH custom) or ``z``.
        position_channels: ``auto``, ``add`` or ``replace`` (module docstring).
    """
    if up not in _UP:
        raise ValueError(f"up must be 'y' or 'z', got {up!r}")
    placement.check()
    if bvh.num_frames == 0:
        raise PerformanceImportError(bvh.path, None, "the BVH file has no motion frames")
    jm = auto_joint_map(bvh.names, bvh.path) if joint_map is None else get_joint_map(joint_map)
    resolved = jm.resolve(bvh.names, bvh.path)
    scale, unit = scale_and_unit(placement.scale, lambda: detect_scale(bvh))
    world = bvh.global_positions(scale, position_channels) @ _UP[up].T
    j15 = map_positions(world, resolved)
    check_bones(j15, jm, bvh.path, "BVH joints")

    j15, heading = face_and_place(j15, world[:, :, 1].min(axis=1), placement)

    n = bvh.num_frames
    name = Path(bvh.path).name
    info = {
        "format": "bvh",
        "file": str(bvh.path),
        "joint_map": jm.name,
        "unit": unit,
        "scale_m_per_unit": f"{scale:.6g}",
        "facing_deg_in_file": f"{math.degrees(heading):.1f}",
        "distance_m": f"{placement.distance:g}",
        "floor_y_m": f"{placement.floor_y:g}",
        "bvh_frames": str(n),
        "bvh_fps": f"{bvh.fps:.6g}",
    }
    return placed_performance(
        j15,
        bvh.fps,
        placement,
        default_source=f"bvh:{name}",
        info=info,
        path=bvh.path,
    )
