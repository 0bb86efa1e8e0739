"""``puppet import``: turn a motion file (BVH, skeleton CSV, Kinect CSV) into a recording.

``puppet import FILE -o RECORDING.mcap [--rate HZ] [--format bvh|csv|kinect-csv]
[--map FILE.toml|cmu|rigify|mixamo] [--mirror-x] [--distance M] [--performer N]``

The frames go on ``capture.skeleton`` as a live capture service would publish them, with the
source details (file, format, joint map, units, rates) in the recording metadata. Prints one
summary line; a bad input prints ``puppet import: error: <message>`` and exits with 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

TOPIC = "capture.skeleton"
#: Exit code for a bad input file or bad arguments (argparse uses 2 as well).
EXIT_USAGE = 2


def register(subparsers: Any) -> None:
    """Add the ``import`` subcommand to a ``puppet`` subparsers object."""
    p = subparsers.add_parser(
        "import",
        help="convert a BVH or skeleton CSV file into a recording",
        description="Convert a motion file (BVH, skeleton CSV in OpenNI convention, or Kinect "
        "SDK v1 CSV) into a recording of Skeleton frames on capture.skeleton.",
    )
    p.add_argument("file", metavar="FILE", help="input .bvh or .csv file")
    p.add_argument(
        "-o", "--output", required=True, metavar="RECORDING.mcap", help="recording to write"
    )
    p.add_argument(
        "--rate",
        type=float,
        default=None,
        metavar="HZ",
        help="resample to this rate (default: keep the file's rate)",
    )
    p.add_argument(
        "--format",
        choices=("bvh", "csv", "kinect-csv"),
        default=None,
        help="input format (default: from the extension and header)",
    )
    p.add_argument(
        "--map",
        dest="joint_map",
        default=None,
        metavar="FILE.toml|cmu|rigify|mixamo",
        help="BVH joint map (default: the built-in map that fits)",
    )
    p.add_argument(
        "--mirror-x",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="CSV x is already mirrored (Kinect SDK; the default for kinect-csv)",
    )
    p.add_argument(
        "--distance",
        type=float,
        default=2.5,
        metavar="M",
        help="BVH: performer distance from the sensor in metres (default 2.5)",
    )
    p.add_argument(
        "--performer", type=int, default=0, metavar="N", help="performer index 0..255 (default 0)"
    )
    p.set_defaults(func=run)


def _error(message: str) -> int:
    print(f"puppet import: error: {message}", file=sys.stderr)
    return EXIT_USAGE


def run(args: argparse.Namespace) -> int:
    """Import ``args.file`` and write ``args.output``; returns the exit code."""
    # Imported here so ``puppet --help`` stays fast and independent of numpy.
    from protocol.recording import RecordingError, write_frames
    from puppetry.importers import PerformanceImportError, load_performance

    src = Path(args.file)
    out = Path(args.output)
    if not src.is_file():
        return _error(f"{src}: no such file")
    if args.rate is not None and not args.rate > 0:
        return _error(f"--rate must be positive, got {args.rate:g}")
    if not 0 <= args.performer <= 255:
        return _error(f"--performer must lie in 0..255, got {args.performer}")
    try:
        perf = load_performance(
            src,
            format=args.format,
            joint_map=args.joint_map,
            mirror_x=args.mirror_x,
            rate=args.rate,
            distance=args.distance,
            performer=args.performer,
        )
    except (PerformanceImportError, ValueError) as e:
        return _error(str(e))
    if len(perf) == 0:
        return _error(f"{src}: no frames to write")
    meta = {
        "source": perf.source,
        "import_file": str(src),
        "fps": f"{perf.fps:g}",
        "frames": str(len(perf)),
        "performer": str(perf.performer),
        **{f"import_{k}": v for k, v in perf.info.items()},
    }
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        n = write_frames(out, [(TOPIC, fr) for fr in perf.to_frames()], metadata=meta)
    except (RecordingError, OSError) as e:
        return _error(str(e))
    print(
        f"imported {n} frames, {perf.duration_s:.2f} s at {perf.fps:g} Hz "
        f"from {src.name} ({perf.info.get('format', '?')}) -> {out}"
    )
    return 0
