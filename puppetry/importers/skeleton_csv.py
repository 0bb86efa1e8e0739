"""Skeleton CSV files: joint positions as a depth sensor reports them, one row per frame.

Two layouts are read, chosen from the header (or forced with ``variant``):

``openni`` (the documented skeleton CSV): a ``t`` column (seconds), then
``<joint>_x,<joint>_y,<joint>_z`` and optionally ``<joint>_conf`` (0..1) for the 15 joint names
of :mod:`puppetry.human` (``head``, ``left_shoulder``, ...).

``kinect`` (Kinect SDK v1, 20 joints): ``t``, then ``<name>_x,_y,_z`` and optionally
``<name>_conf`` (0..1) or ``<name>_state`` (the SDK's tracking state: 0 not tracked, 1 inferred,
2 tracked -> conf 0, 0.5, 1) for hip_center, spine, shoulder_center, head, shoulder_left,
elbow_left, wrist_left, hand_left, shoulder_right, elbow_right, wrist_right, hand_right,
hip_left, knee_left, ankle_left, foot_left, hip_right, knee_right, ankle_right, foot_right.
Mapped onto the 15 joints as (:data:`KINECT_MAP`): head = head, neck = shoulder_center, torso =
spine, shoulder/elbow/hip/knee = the same-named joints, hand = hand (NiTE's hand joint is the
hand too; where a row's hand cells are empty the wrist is used), foot = ankle (NiTE's foot joint
is at the ankle; Kinect's foot is the toe end). hip_center, wrists and Kinect feet are otherwise
unused.

Column names match case-insensitively and ignoring underscores, so ``HipCenter_X``,
``hip_center_x`` and ``HIP_CENTER_X`` are one column. Extra columns are ignored. An empty cell
(or a joint whose columns are absent) means the joint is missing in that row: its position is
NaN and its conf 0. The delimiter is a comma, a tab or a semicolon (from the header line).

Coordinates: metres (millimetres are detected: a median |z| above 20 can only be mm, since depth
sensors see 0.5-8 m), origin at the sensor, y up, z the distance. OpenNI/NiTE put x to the
sensor's right, a left-handed frame, so x is negated into the stack's convention
(:func:`puppetry.human.from_openni`). ``mirror_x=True`` is for data whose x is already mirrored
(the Kinect SDK's own skeleton space) and keeps x as is.

Numbers are plain decimals (``-1.5``, ``2e-3``); Python-only spellings such as ``1_0`` are
refused. The file is read line by line, never whole: a line longer than
:data:`MAX_LINE_CHARS` or more than :data:`MAX_ROWS` rows is refused with the limit's name,
and the result must pass :func:`puppetry.importers.limits.check_performance` (times, rate,
positions).
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from puppetry.human import INDEX, JOINTS, NUM_JOINTS
from puppetry.importers.errors import PerformanceImportError
from puppetry.importers.limits import check_performance
from puppetry.importers.text_lines import bounded_lines
from puppetry.performance import Performance

# -- limits (size bombs) -------------------------------------------------------------------------
#: Longest line read (characters); a row of 81 numbers is about 2 KB.
MAX_LINE_CHARS = 64 * 1024
_TOO_LONG = (
    f"line is longer than {MAX_LINE_CHARS} characters (MAX_LINE_CHARS): not a skeleton CSV row"
)
#: Most data rows (an hour at 100 Hz, three at 30 Hz).
MAX_ROWS = 360_000
#: A plain decimal number (no underscores, no hex, no nan/inf).
_NUMBER_RE = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")

#: Kinect SDK v1 joint names in the SDK's order.
KINECT_JOINTS: tuple[str, ...] = (
    "hip_center",
    "spine",
    "shoulder_center",
    "head",
    "shoulder_left",
    "elbow_left",
    "wrist_left",
    "hand_left",
    "shoulder_right",
    "elbow_right",
    "wrist_right",
    "hand_right",
    "hip_left",
    "knee_left",
    "ankle_left",
    "foot_left",
    "hip_right",
    "knee_right",
    "ankle_right",
    "foot_right",
)

#: Stack joint -> Kinect joints tried in order per row (the first one present is used).
KINECT_MAP: dict[str, tuple[str, ...]] = {
    "head": ("head",),
    "neck": ("shoulder_center",),
    "torso": ("spine",),
    "left_shoulder": ("shoulder_left",),
    "right_shoulder": ("shoulder_right",),
    "left_elbow": ("elbow_left",),
    "right_elbow": ("elbow_right",),
    "left_hand": ("hand_left", "wrist_left"),
    "right_hand": ("hand_right", "wrist_right"),
    "left_hip": ("hip_left",),
    "right_hip": ("hip_right",),
    "left_knee": ("knee_left",),
    "right_knee": ("knee_right",),
    "left_foot": ("ankle_left",),
    "right_foot": ("ankle_right",),
}

#: Kinect tracking state -> confidence.
_STATE_CONF = {0: 0.0, 1: 0.5, 2: 1.0}

#: Median |z| above which coordinates are taken to be millimetres.
_MM_THRESHOLD = 20.0


def _key(name: str) -> str:
    """Column-name key: lower case, letters and digits only."""
    return re.sub(r"[^0-9a-z]", "", name.strip().lower())


def _columns(header: list[str], names: tuple[str, ...]) -> dict[str, dict[str, int]]:
    """For each of ``names`` present in the header: {"x"|"y"|"z"|"conf"|"state": column}."""
    by_key: dict[str, int] = {}
    for col, h in enumerate(header):
        by_key.setdefault(_key(h), col)
    out: dict[str, dict[str, int]] = {}
    for n in names:
        k = _key(n)
        cols = {
            part: by_key[k + part]
            for part in ("x", "y", "z", "conf", "state")
            if k + part in by_key
        }
        if cols:
            out[n] = cols
    return out


def sniff_variant(header: list[str]) -> str:
    """``kinect`` or ``openni`` from a header row (names only one layout uses decide)."""
    openni = set(_columns(header, JOINTS)) - {"head"}
    kinect = set(_columns(header, KINECT_JOINTS)) - {"head"}
    return "kinect" if len(kinect) > len(openni) else "openni"


def _delimiter(line: str) -> str:
    for d in (",", "\t", ";"):
        if d in line:
            return d
    return ","


def _cells(text: str, delimiter: str, path: Path, line: int) -> list[str]:
    try:
        return next(csv.reader([text], delimiter=delimiter), [])
    except csv.Error as e:
        raise PerformanceImportError(path, line, f"not a CSV row ({e})") from None


def _prescan(path: Path) -> None:
    """Refuse an over-long line or too many rows before parsing anything (constant memory)."""
    try:
        with path.open("rb") as fb:
            rows = 0
            no = 0
            while True:
                raw = fb.readline(MAX_LINE_CHARS + 1)
                if not raw:
                    return
                no += 1
                if len(raw) > MAX_LINE_CHARS and not raw.endswith(b"\n"):
                    # bytes >= characters in UTF-8: a line this many bytes may still be short
                    # enough in characters; only a line that is also long in text is refused.
                    if len(raw.decode("utf-8", errors="replace")) > MAX_LINE_CHARS:
                        raise PerformanceImportError(path, no, _TOO_LONG)
                    while raw and not raw.endswith(b"\n"):  # the rest of this line
                        raw = fb.readline(MAX_LINE_CHARS + 1)
                if raw.strip():
                    rows += 1
                    if rows > MAX_ROWS + 1:  # + the header
                        raise PerformanceImportError(
                            path, no, f"more than {MAX_ROWS} data rows (MAX_ROWS): split the file"
                        )
    except OSError as e:
        raise PerformanceImportError(path, None, f"cannot read: {e.strerror or e}") from None


def _read_rows(path: Path) -> tuple[list[str], int, str, Iterator[tuple[int, list[str]]], io.TextIOBase]:
    """Header, its line number, the delimiter, an iterator of the non-blank data rows with their
    line numbers, and the open file (the caller closes it)."""
    _prescan(path)
    try:
        fh = path.open(encoding="utf-8-sig", errors="replace", newline="")
    except OSError as e:
        raise PerformanceImportError(path, None, f"cannot read: {e.strerror or e}") from None
    try:
        lines = bounded_lines(fh, path, MAX_LINE_CHARS, _TOO_LONG)
        header: list[str] | None = None
        header_line, delimiter = 1, ","
        for no, text in lines:
            if not text.strip():
                continue
            delimiter = _delimiter(text)
            header, header_line = [c.strip() for c in _cells(text, delimiter, path, no)], no
            break
        if header is None:
            raise PerformanceImportError(path, 1, "empty file; expected a header row starting with t")
        keys = [_key(h) for h in header]
        if "t" not in keys:
            raise PerformanceImportError(
                path,
                header_line,
                "no 't' column in the header; expected t (seconds) then <joint>_x,<joint>_y,<joint>_z",
            )

        def rows() -> Iterator[tuple[int, list[str]]]:
            for no, text in lines:
                if text.strip():
                    row = _cells(text, delimiter, path, no)
                    if any(c.strip() for c in row):
                        yield no, row

        return header, header_line, delimiter, rows(), fh  # type: ignore[return-value]
    except BaseException:
        fh.close()
        raise


def _number(cell: str, path: Path, line: int, column: str) -> float | None:
    """A cell as a float; None for an empty cell; error for anything else non-numeric."""
    s = cell.strip()
    if not s:
        return None
    v = float(s) if _NUMBER_RE.fullmatch(s) else math.nan
    if not math.isfinite(v):
        raise PerformanceImportError(
            path, line, f"column {column!r}: expected a number or an empty cell, found {s!r}"
        )
    return v


def read_skeleton_csv(
    path: str | Path,
    *,
    variant: str = "auto",
    mirror_x: bool = False,
    scale: float | None = None,
    performer: int = 0,
    source: str | None = None,
) -> Performance:
    """Read a skeleton CSV (module docstring) into a :class:`Performance`.

    Args:
        path: the CSV file.
        variant: ``auto`` (from the header), ``openni`` or ``kinect``.
        mirror_x: the file's x is already mirrored (Kinect SDK skeleton space): keep x.
        scale: metres per file unit; None detects metres or millimetres.
        performer: performer index of the result.
        source: the result's ``source``; default ``csv:<file name>``.
    """
    p = Path(path)
    header, header_line, _delim, rows, fh = _read_rows(p)
    with fh:
        return _read(p, header, header_line, rows, variant, mirror_x, scale, performer, source)


def _read(
    p: Path,
    header: list[str],
    header_line: int,
    rows: Iterator[tuple[int, list[str]]],
    variant: str,
    mirror_x: bool,
    scale: float | None,
    performer: int,
    source: str | None,
) -> Performance:
    if variant == "auto":
        variant = sniff_variant(header)
    if variant not in ("openni", "kinect"):
        raise ValueError(f"variant must be auto, openni or kinect, got {variant!r}")
    names = JOINTS if variant == "openni" else KINECT_JOINTS
    cols = _columns(header, names)
    # A joint counts as present only with all three coordinate columns.
    for jn, c in list(cols.items()):
        have = [a for a in "xyz" if a in c]
        if len(have) != 3:
            if have:
                raise PerformanceImportError(
                    p,
                    header_line,
                    f"joint {jn!r} has columns for {', '.join(have)} only; expected "
                    f"{jn}_x, {jn}_y and {jn}_z",
                )
            del cols[jn]
    if not cols:
        raise PerformanceImportError(
            p,
            header_line,
            f"none of the {len(names)} {variant} joints has columns; expected e.g. "
            f"{names[0]}_x,{names[0]}_y,{names[0]}_z (header: {', '.join(header)})",
        )
    t_col = [_key(h) for h in header].index("t")
    ncols = len(header)
    cap = 1024  # rows allocated; doubled as needed, up to MAX_ROWS
    times = np.empty(cap)
    raw_pos = np.full((cap, len(names), 3), np.nan)
    raw_conf = np.zeros((cap, len(names)))
    name_index = {nm: i for i, nm in enumerate(names)}
    n = 0
    for r, (line, row) in enumerate(rows):
        if r >= MAX_ROWS:
            raise PerformanceImportError(
                p, line, f"more than {MAX_ROWS} data rows (MAX_ROWS): split the file"
            )
        if r >= cap:
            cap = min(2 * cap, MAX_ROWS)
            times = np.resize(times, cap)
            raw_pos = np.concatenate([raw_pos, np.full((cap - raw_pos.shape[0], len(names), 3), np.nan)])
            raw_conf = np.concatenate([raw_conf, np.zeros((cap - raw_conf.shape[0], len(names)))])
        n = r + 1
        if len(row) != ncols:
            raise PerformanceImportError(
                p, line, f"row has {len(row)} cells; expected {ncols} like the header"
            )
        t = _number(row[t_col], p, line, header[t_col])
        if t is None:
            raise PerformanceImportError(p, line, "empty t cell; expected the time in seconds")
        if r and t <= times[r - 1]:
            raise PerformanceImportError(
                p, line, f"t = {t} does not increase (previous row t = {times[r - 1]})"
            )
        times[r] = t
        for nm, c in cols.items():
            xyz = [_number(row[c[a]], p, line, header[c[a]]) for a in "xyz"]
            if any(v is None for v in xyz):
                continue  # missing joint in this row: NaN, conf 0
            c_val = 1.0
            if "conf" in c:
                v = _number(row[c["conf"]], p, line, header[c["conf"]])
                if v is not None:
                    if not 0.0 <= v <= 1.0:
                        raise PerformanceImportError(
                            p, line, f"column {header[c['conf']]!r}: expected conf in 0..1, got {v}"
                        )
                    c_val = v
            elif "state" in c:
                v = _number(row[c["state"]], p, line, header[c["state"]])
                if v is not None:
                    if v not in _STATE_CONF:
                        raise PerformanceImportError(
                            p,
                            line,
                            f"column {header[c['state']]!r}: expected a tracking state "
                            f"0, 1 or 2, got {v:g}",
                        )
                    c_val = _STATE_CONF[int(v)]
            i = name_index[nm]
            raw_pos[r, i] = xyz
            raw_conf[r, i] = c_val
    if n == 0:
        raise PerformanceImportError(p, None, "no data rows after the header")
    times, raw_pos, raw_conf = times[:n].copy(), raw_pos[:n].copy(), raw_conf[:n].copy()

    # Joints with conf 0 are missing whatever their cells say.
    raw_pos[raw_conf <= 0] = np.nan

    if variant == "openni":
        pos, conf = raw_pos, raw_conf
    else:
        pos = np.full((n, NUM_JOINTS, 3), np.nan)
        conf = np.zeros((n, NUM_JOINTS))
        for joint, options in KINECT_MAP.items():
            ji = INDEX[joint]
            # Per row, the first option observed (hand, else wrist).
            for opt in reversed(options):
                k = name_index[opt]
                ok = raw_conf[:, k] > 0
                pos[ok, ji] = raw_pos[ok, k]
                conf[ok, ji] = raw_conf[ok, k]

    if scale is None:
        z = np.abs(pos[..., 2][np.isfinite(pos[..., 2])])
        scale = 0.001 if z.size and float(np.median(z)) > _MM_THRESHOLD else 1.0
    elif not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be positive, got {scale}")
    pos = pos * scale
    if not mirror_x:
        pos[..., 0] = -pos[..., 0]  # OpenNI x (sensor's right) -> stack x (sensor's left)

    with np.errstate(over="ignore", divide="ignore"):
        fps = float(1.0 / np.median(np.diff(times))) if n > 1 else 30.0
    fmt = "csv" if variant == "openni" else "kinect-csv"
    return check_performance(Performance(
        times_s=times,
        positions=pos,
        conf=conf,
        source=source if source is not None else f"{fmt}:{p.name}",
        fps=fps,
        performer=performer,
        info={
            "format": fmt,
            "file": str(p),
            "scale_m_per_unit": f"{scale:g}",
            "mirror_x": str(bool(mirror_x)).lower(),
        },
    ), p)


def write_skeleton_csv(
    perf: Performance, path: str | Path, *, mirror_x: bool = False, conf: bool = True
) -> None:
    """Write ``perf`` as an ``openni`` skeleton CSV (metres, OpenNI x unless ``mirror_x``).

    Missing joints (conf 0 or NaN) are written as empty cells; values use Python's shortest
    round-trip float text, so :func:`read_skeleton_csv` reads back exactly the same numbers.
    """
    header = ["t"]
    for j in JOINTS:
        header += [f"{j}_x", f"{j}_y", f"{j}_z"] + ([f"{j}_conf"] if conf else [])
    valid = perf.valid
    with Path(path).open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for i in range(len(perf)):
            row = [repr(float(perf.times_s[i]))]
            for ji in range(NUM_JOINTS):
                if valid[i, ji]:
                    x, y, z = (float(v) for v in perf.positions[i, ji])
                    row += [repr(x if mirror_x else -x), repr(y), repr(z)]
                    if conf:
                        row.append(repr(float(perf.conf[i, ji])))
                else:
                    row += ["", "", ""] + ([""] if conf else [])
            w.writerow(row)
