"""``puppet rest capture``: a new performer's rest pose in under a second (paper section 5.1).

Live: stand still in front of the sensor with a capture (or replay) stack running; the command
takes ``--seconds`` of ``capture.skeleton`` frames and stores the performer file that mapping and
classify load with ``performer = "NAME"``. Offline: ``--recording FILE --start S`` reads the frames
from a recording instead.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from protocol import frames as f
from protocol.recording import RecordingError, RecordingReader
from protocol.topics import with_namespace
from puppetry.performer import PerformerError, performer_path, rest_pose_from_frames, save_performer
from services.cli.stack import NoStack, find_stack, tool_name
from services.runtime.submaster import SubMaster


def _live_frames(args: argparse.Namespace) -> list[f.Skeleton]:
    topic = with_namespace(args.namespace, "capture.skeleton")
    frames: list[f.Skeleton] = []
    with SubMaster(tool_name("rest"), find_stack(args.run), [topic], recv_hwm=10_000) as sm:
        wait_end = time.monotonic() + args.timeout
        start: float | None = None
        while time.monotonic() < wait_end:
            if start is not None and time.monotonic() - start >= args.seconds:
                break
            for rx in sm.update(0.05):
                frame = rx.frame
                if isinstance(frame, f.Skeleton) and (args.performer_id < 0 or frame.performer == args.performer_id):
                    frames.append(frame)
                    if start is None:
                        start = time.monotonic()
    if not frames:
        raise PerformerError(f"no skeleton frames on {topic} within {args.timeout:g} s: is a capture running?")
    return frames


def _recorded_frames(args: argparse.Namespace) -> list[f.Skeleton]:
    topic = with_namespace(args.namespace, "capture.skeleton")
    out: list[f.Skeleton] = []
    t0: int | None = None
    with RecordingReader(args.recording) as reader:
        for _, log_ns, frame in reader.frames([topic]):
            t0 = log_ns if t0 is None else t0
            rel = (log_ns - t0) / 1e9
            if rel < args.start:
                continue
            if rel >= args.start + args.seconds:
                break
            assert isinstance(frame, f.Skeleton)
            out.append(frame)
    if not out:
        raise PerformerError(f"{args.recording}: no skeleton frames between {args.start} s and {args.start + args.seconds} s")
    return out


def cmd_capture(args: argparse.Namespace) -> int:
    try:
        frames = _recorded_frames(args) if args.recording else _live_frames(args)
        pos = np.array([fr.pos for fr in frames]).reshape(-1, 15, 3)
        conf = np.array([fr.conf for fr in frames])
        rest = rest_pose_from_frames(pos, conf)
        path = performer_path(args.output or args.performer)
        save_performer(path, args.performer, rest, {"frames": len(frames)})
    except (PerformerError, NoStack, RecordingError) as exc:
        print(f"puppet rest: error: {exc}", file=sys.stderr)
        return 2
    height = rest[:, 1].max() - rest[:, 1].min()
    print(f"rest pose of {args.performer!r} from {len(frames)} frames (head-to-foot {height:.2f} m) -> {path}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``puppet rest``."""
    p = sub.add_parser("rest", help="rest-pose tuning for a new performer")
    rsub = p.add_subparsers(dest="rest_command", metavar="ACTION", required=True)
    c = rsub.add_parser("capture", help="capture a performer's rest pose (stand still)")
    c.add_argument("--performer", required=True, help="performer name (the file's name)")
    c.add_argument("-o", "--output", help="performer file path (default: the performers folder)")
    c.add_argument("--seconds", type=float, default=0.8, help="how long to capture")
    c.add_argument("--timeout", type=float, default=10.0, help="wait this long for frames")
    c.add_argument("--run", help="stack name (default: the only running one)")
    c.add_argument("--namespace", default="", help="pipeline namespace (several performers)")
    c.add_argument("--performer-id", type=int, default=-1, help="tracker user id (-1: any)")
    c.add_argument("--recording", help="take the frames from a recording instead")
    c.add_argument("--start", type=float, default=0.0, help="with --recording: start time (s)")
    c.set_defaults(func=cmd_capture)
