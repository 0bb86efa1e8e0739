"""``puppet import``: turn a motion file (BVH, skeleton CSV, Kinect CSV, AMC) into a recording.

``puppet import FILE -o RECORDING.mcap [--rate HZ] [--format bvh|csv|kinect-csv|amc]
[--map FILE.toml|cmu|rigify|mixamo|acclaim] [--mirror-x] [--distance M] [--performer N]
[--asf SKELETON.asf] [--fps HZ]``

An ``.amc`` file (Acclaim motion: HDM05, CMU) needs its skeleton: ``--asf``, or else the
``.asf`` found beside it (:func:`puppetry.importers.asf_amc.find_asf`: the same folder or
``../asf/``, the one whose name prefixes the AMC's, or the only one there). AMC files carry no
frame rate: ``--fps`` gives it (default 120 Hz, the rate of HDM05 and CMU).

The frames go on ``capture.skeleton`` as a live capture service would publish them, with the
source details (file, format, joint map, units, rates) in the recording metadata. Prints one
summary line; a bad input prints ``puppet import: error: <message>`` and exits with 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from puppetry.importers import Placement
    from puppetry.performance import Performance

TOPIC = "capture.skeleton"
#: Exit code for a bad input file or bad arguments (argparse uses 2 as well).
EXIT_USAGE = 2


def register(subparsers: Any) -> None:
    """Add the ``import`` subcommand to a ``puppet`` subparsers object."""
    p = subparsers.add_parser(
        "import",
        help="convert a BVH, skeleton CSV or ASF/AMC file into a recording",
        description="Convert a motion file (BVH, skeleton CSV in OpenNI convention, Kinect "
        "SDK v1 CSV, or Acclaim AMC with its ASF skeleton) into a recording of Skeleton frames "
        "on capture.skeleton.",
    )
    p.add_argument("file", metavar="FILE", help="input .bvh, .csv or .amc file")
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
        choices=("bvh", "csv", "kinect-csv", "amc"),
        default=None,
        help="input format (default: from the extension and header)",
    )
    p.add_argument(
        "--map",
        dest="joint_map",
        default=None,
        metavar="FILE.toml|cmu|rigify|mixamo|acclaim",
        help="BVH or AMC joint map (default: the built-in map that fits; acclaim for AMC)",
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
    p.add_argument(
        "--asf",
        default=None,
        metavar="SKELETON.asf",
        help="AMC: the skeleton (default: the .asf beside the file or in ../asf/)",
    )
    p.add_argument(
        "--fps",
        type=float,
        default=None,
        metavar="HZ",
        help="AMC: the capture rate, which AMC files do not record (default 120, as HDM05/CMU)",
    )
    p.set_defaults(func=run)


def _error(message: str) -> int:
    print(f"puppet import: error: {message}", file=sys.stderr)
    return EXIT_USAGE


def run(args: argparse.Namespace) -> int:
    """Import ``args.file`` and write ``args.output``; returns the exit code."""
    # Imported here so ``puppet --help`` stays fast and independent of numpy.
    from protocol.recording import RecordingError, write_frames
    from puppetry.importers import PerformanceImportError, Placement, load_performance

    src = Path(args.file)
    out = Path(args.output)
    if not src.is_file():
        return _error(f"{src}: no such file")
    if args.rate is not None and not args.rate > 0:
        return _error(f"--rate must be positive, got {args.rate:g}")
    if not 0 <= args.performer <= 255:
        return _error(f"--performer must lie in 0..255, got {args.performer}")
    is_amc = args.format == "amc" or (args.format is None and src.suffix.lower() == ".amc")
    if not is_amc and (args.asf is not None or args.fps is not None):
        return _error("--asf and --fps apply to .amc files")
    if args.fps is not None and not args.fps > 0:
        return _error(f"--fps must be positive, got {args.fps:g}")
    placement = Placement(distance=args.distance, performer=args.performer)
    try:
        if is_amc:
            perf = _load_amc(args, src, placement)
        else:
            perf = load_performance(
                src,
                format=args.format,
                joint_map=args.joint_map,
                mirror_x=args.mirror_x,
                rate=args.rate,
                placement=placement,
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


def _load_amc(args: argparse.Namespace, src: Path, placement: Placement) -> Performance:
    """An AMC file (with its ASF skeleton) as a Performance, resampled like the other formats."""
    from puppetry.importers.asf_amc import DEFAULT_FPS, load_amc

    if args.mirror_x:
        raise ValueError("--mirror-x applies to CSV files, not AMC")
    perf = load_amc(
        src,
        args.asf,
        DEFAULT_FPS if args.fps is None else args.fps,
        joint_map=args.joint_map,
        placement=placement,
    )
    if args.rate is not None:
        perf = perf.resample(args.rate)
        perf.info["resampled_hz"] = f"{args.rate:g}"
    return perf
