"""Importers of recorded human motion into :class:`puppetry.performance.Performance`.

:func:`load_performance` is the single entry point; the format modules are
:mod:`~puppetry.importers.bvh` (BVH motion capture), :mod:`~puppetry.importers.skeleton_csv`
(skeleton CSV as a depth sensor reports it, and the Kinect SDK v1 variant) and
:mod:`~puppetry.importers.joint_maps` (BVH joint names -> the 15 stack joints). Every defect of
an input file raises :class:`PerformanceImportError` (a ``ValueError``) naming the file, the line
and what was expected.

What the format modules share: :mod:`~puppetry.importers.placement` (a skeleton's nodes onto the
15 joints and the figure in front of the sensor; BVH and ASF/AMC),
:mod:`~puppetry.importers.text_lines` (line-by-line reading with a bounded line length) and
:mod:`~puppetry.importers.limits` (the final plausibility check).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from puppetry.importers.bvh import bvh_to_performance, read_bvh
from puppetry.importers.errors import PerformanceImportError
from puppetry.importers.joint_maps import BUILTIN_MAPS, JointMap, load_joint_map
from puppetry.importers.placement import DEFAULT_PLACEMENT, Placement
from puppetry.importers.skeleton_csv import read_skeleton_csv, sniff_variant, write_skeleton_csv
from puppetry.performance import Performance

#: Format names accepted by :func:`load_performance`.
FORMATS: tuple[str, ...] = ("bvh", "csv", "kinect-csv")

__all__ = [
    "BUILTIN_MAPS",
    "FORMATS",
    "JointMap",
    "PerformanceImportError",
    "Placement",
    "detect_format",
    "load_joint_map",
    "load_performance",
    "write_skeleton_csv",
]


def detect_format(path: str | Path) -> str:
    """``bvh``, ``csv`` or ``kinect-csv`` from the extension and the first line.

    A ``.bvh`` file, or any file whose first non-blank line is ``HIERARCHY``, is BVH; anything
    else is read as CSV, and its header decides between the OpenNI and the Kinect layout.
    """
    p = Path(path)
    if p.suffix.lower() == ".bvh":
        return "bvh"
    try:
        with p.open("r", encoding="utf-8-sig", errors="replace") as fh:
            first = ""
            for line in fh:
                if line.strip():
                    first = line.strip()
                    break
    except OSError as e:
        raise PerformanceImportError(p, None, f"cannot read: {e.strerror or e}") from None
    if first.upper().startswith("HIERARCHY"):
        return "bvh"
    delim = next((d for d in (",", "\t", ";") if d in first), ",")
    header = [c.strip().strip('"') for c in first.split(delim)]
    return "kinect-csv" if sniff_variant(header) == "kinect" else "csv"


def load_performance(
    path: str | Path,
    *,
    format: str | None = None,
    joint_map: JointMap | str | Path | Mapping[str, object] | None = None,
    mirror_x: bool | None = None,
    rate: float | None = None,
    placement: Placement = DEFAULT_PLACEMENT,
) -> Performance:
    """Import a motion file as a :class:`Performance` in the stack convention.

    Args:
        path: a BVH file or a skeleton CSV.
        format: ``bvh``, ``csv`` (OpenNI layout) or ``kinect-csv``; None detects it
            (:func:`detect_format`).
        joint_map: BVH only: a built-in map name (``cmu``, ``rigify``, ``mixamo``), a TOML map
            file, a :class:`JointMap` or a ``[map]``-like table; None picks a fitting built-in.
        mirror_x: CSV only: the file's x is already mirrored (Kinect SDK), keep it. None means
            False for ``csv`` and True for ``kinect-csv`` (the Kinect SDK's skeleton space is
            mirrored).
        rate: resample to this rate (Hz) after import; None keeps the file's rate.
        placement: the figure's :class:`~puppetry.importers.placement.Placement`. Its
            ``scale`` (metres per file unit) None detects it (BVH: from the figure size; CSV:
            metres or millimetres); ``distance``, ``floor_y``, ``facing`` and ``anchor`` apply
            to BVH only; ``performer`` is the result's performer index and ``source`` its
            ``source`` string (None: ``<format>:<file name>``).

    Raises:
        PerformanceImportError: the file is unreadable, malformed, or does not fit the map.
        ValueError: contradictory arguments (e.g. a joint map for a CSV file).
    """
    fmt = detect_format(path) if format is None else format
    if fmt not in FORMATS:
        raise ValueError(f"unknown format {fmt!r}; expected one of {', '.join(FORMATS)}")
    if fmt == "bvh":
        if mirror_x:
            raise ValueError("mirror_x applies to CSV files, not BVH")
        perf = bvh_to_performance(read_bvh(path), joint_map, placement=placement)
    else:
        if joint_map is not None:
            raise ValueError("joint maps apply to BVH files; CSV columns name the joints")
        kinect = fmt == "kinect-csv"
        perf = read_skeleton_csv(
            path,
            variant="kinect" if kinect else "openni",
            mirror_x=kinect if mirror_x is None else mirror_x,
            scale=placement.scale,
            performer=placement.performer,
            source=placement.source,
        )
    if rate is not None:
        perf = perf.resample(rate)
        perf.info["resampled_hz"] = f"{rate:g}"
    return perf
