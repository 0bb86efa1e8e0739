"""``puppet capture``: run the capture service alone, the way a user first checks a sensor.

    puppet capture --source openni2 --print          # is the sensor there? what does it see?
    puppet capture --source osc --port 7000 --print  # is NI mate / OSCeleton reaching us?
    puppet capture --source webcam --print           # the webcam (camera 0) through MediaPipe pose
    puppet capture --source webcam --video take.mp4 --print   # a video file instead of a camera
    puppet capture --source file --file take.bvh --loop   # a take onto a running stack's bus
    puppet capture --source replay --file rec.mcap

Without ``--print`` the service publishes into the running stack (or the stack named by
``--run``; a fresh run directory when none is running), as ``puppet replay`` does. With
``--print`` nothing is published: each frame is printed as one line (topic, performer, seq,
tracked joints, flags, head and hand positions). Exit codes: 0 done, 2 bad arguments or
configuration, 4 (:data:`hw.sources.base.EXIT_SOURCE_UNAVAILABLE`) when a library, NiTE, the
pose model or the device is missing -- the message says what, where it looked and what to set.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path
from typing import Any

from hw.sources.base import EXIT_SOURCE_UNAVAILABLE
from protocol import frames as f
from puppetry.human import INDEX
from services.cli.stack import NoStack, UnsafeStack, create_run_dir, find_stack, tool_name
from services.runtime.config import ConfigError, NodeSpec, validate_config

_FLAG_NAMES = (
    (f.SKEL_TRACKED, "TRACKED"),
    (f.SKEL_EXTRAPOLATED, "EXTRAPOLATED"),
    (f.SKEL_STALE, "STALE"),
    (f.SKEL_LOST, "LOST"),
    (f.SKEL_SWAP_SUSPECT, "SWAP"),
)


def flag_text(flags: int) -> str:
    """``TRACKED|EXTRAPOLATED`` for a Skeleton's flags."""
    return "|".join(n for b, n in _FLAG_NAMES if flags & b) or "-"


def format_frame(topic: str, fr: f.Skeleton) -> str:
    """One line describing a skeleton frame."""

    def joint(name: str) -> str:
        i = INDEX[name]
        x, y, z = fr.pos[3 * i : 3 * i + 3]
        return f"({x:+.2f},{y:+.2f},{z:+.2f})"

    tracked = sum(1 for c in fr.conf if c > 0)
    return (
        f"{topic} performer={fr.performer} seq={fr.seq} tracked={tracked}/{len(fr.conf)} "
        f"flags={flag_text(fr.flags)} head={joint('head')} "
        f"left_hand={joint('left_hand')} right_hand={joint('right_hand')}"
    )


def build_config(args: argparse.Namespace) -> dict[str, Any]:
    """The capture service's config table from the command line."""
    cfg: dict[str, Any] = {"source": args.source, "performer": str(args.performer)}
    if args.performers:
        cfg["namespace_per_performer"] = True
        cfg["performers"] = args.performers
    if args.source == "osc":
        osc: dict[str, Any] = {"host": args.host, "units": args.units, "convention": args.convention}
        if args.port is not None:
            osc["port"] = args.port
        cfg["osc"] = osc
    elif args.source == "openni2":
        if args.device:
            cfg["openni2"] = {"device": args.device}
    elif args.source == "webcam":
        cam: dict[str, Any] = {}
        if args.video and args.device:
            raise ConfigError("--source webcam takes --device N or --video FILE, not both")
        if args.video:
            cam["video"] = str(args.video)
            cam["loop"] = args.loop
        elif args.device:
            cam["device"] = int(args.device) if args.device.isdigit() else args.device
        if args.mirror:
            cam["mirror"] = True
        if args.fov is not None:
            cam["hfov_deg"] = args.fov
        cfg["webcam"] = cam
        # The worker hands over the newest result; poll often so it is published soon after.
        cfg["tick_hz"] = 200.0
    elif args.source in ("file", "replay"):
        if not args.file:
            raise ConfigError(f"--source {args.source} needs --file")
        cfg[args.source] = {"path": str(args.file), "loop": args.loop, "speed": args.speed}
    return cfg


def _print_loop(node: Any, count: int, duration: float) -> int:
    """Drive the node without a bus, printing its frames."""
    stop = {"now": False}

    def on_signal(*_: object) -> None:
        stop["now"] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    clock = time.monotonic_ns
    start = clock()
    node.start(start)
    period = int(1e9 / node.config.tick_hz)
    next_tick = start
    printed = 0
    try:
        while node.exit_code is None and not stop["now"]:
            now = clock()
            due = node.due_ns()
            wake = min(next_tick, due) if due is not None else next_tick
            if wake > now:
                time.sleep((wake - now) / 1e9)
                now = clock()
            if now >= next_tick:
                next_tick += period * max(1, (now - next_tick) // period + 1)
            for topic, fr in node.on_tick(now) or []:
                print(format_frame(topic, fr), flush=True)
                printed += 1
                if count and printed >= count:
                    return 0
            if duration and now - start >= duration * 1e9:
                return 0
        return node.exit_code or 0
    finally:
        node.close(clock())


def cmd_capture(args: argparse.Namespace) -> int:
    """Run the capture service (``--print``: in this process, without a bus)."""
    from services.capture.node import CaptureConfig, CaptureNode

    try:
        table = build_config(args)
        config = validate_config("capture", CaptureConfig, table)
        node = CaptureNode(tool_name("capture"), config)
    except (ConfigError, ValueError, OSError) as exc:
        print(f"puppet capture: error: {exc}", file=sys.stderr)
        return 2
    if node.unavailable is not None:
        node.close(0)
        print(f"puppet capture: {node.unavailable}", file=sys.stderr)
        return EXIT_SOURCE_UNAVAILABLE
    if args.print:
        return _print_loop(node, args.count, args.duration)

    from services.runtime.logsetup import setup_logging
    from services.runtime.runner import Runner

    try:
        d = find_stack(args.run)
    except UnsafeStack as exc:
        print(f"puppet capture: error: {exc}", file=sys.stderr)
        return 2
    except NoStack:
        try:
            d = create_run_dir(args.run or "default")
        except UnsafeStack as exc:
            print(f"puppet capture: error: {exc}", file=sys.stderr)
            return 2
    spec = NodeSpec(name=node.name, type="capture", run_dir=str(d), config=table)
    node.run_name, node.run_dir = d.name, str(d)  # as build_node does (the webcam's camera view is found there)
    bridge = setup_logging(spec.name, spec.log_level)
    runner = Runner(node, spec)
    runner.bridge = bridge
    signal.signal(signal.SIGINT, runner.request_stop)
    signal.signal(signal.SIGTERM, runner.request_stop)
    print(f"capturing from {node.source.name} into stack {d.name} on {', '.join(node.core.topics)}", file=sys.stderr)
    return runner.run()


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``puppet capture``."""
    p = sub.add_parser("capture", help="run the capture service alone (check a sensor, stream a file)")
    add_arguments(p)
    p.set_defaults(func=cmd_capture)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``puppet capture``."""
    p.add_argument("--source", required=True, choices=("openni2", "osc", "webcam", "file", "replay"))
    p.add_argument("--file", type=Path, help="file: a BVH or skeleton CSV; replay: a recording")
    p.add_argument("--port", type=int, help="osc: UDP port (default 7110; NI mate sends to 7000)")
    p.add_argument("--host", default="127.0.0.1", help="osc: address to listen on (0.0.0.0 for any)")
    p.add_argument("--units", default="m", choices=("m", "cm", "mm"), help="osc: coordinate units")
    p.add_argument("--convention", default="openni", choices=("openni", "stack"), help="osc: axes")
    p.add_argument("--device", help="openni2: device URI or .oni recording (default: any device); "
                   "webcam: camera index N (/dev/videoN) or path (default 0)")
    p.add_argument("--video", type=Path, help="webcam: track a video file instead of a camera")
    p.add_argument("--mirror", action="store_true", help="webcam: flip frames (selfie view; mirrored skeleton)")
    p.add_argument("--fov", type=float, help="webcam: the camera's horizontal field of view, degrees (default 60)")
    p.add_argument("--loop", action="store_true", help="file/replay/webcam --video: start over at the end")
    p.add_argument("--speed", type=float, default=1.0, help="file/replay: time factor")
    p.add_argument("--performer", default="closest", help="closest, first or a source user id")
    p.add_argument("--performers", type=int, default=0, metavar="N",
                   help="one stream per performer: p1/capture.skeleton .. pN/capture.skeleton")
    p.add_argument("--print", action="store_true", help="print frames instead of publishing")
    p.add_argument("--count", type=int, default=0, help="--print: stop after this many frames")
    p.add_argument("--duration", type=float, default=0.0, help="--print: stop after this many seconds")
    p.add_argument("--run", help="stack name (default: the only running one)")


def main(argv: list[str] | None = None) -> int:
    """``python -m services.cli.capture_cmd ...`` (the same as ``puppet capture ...``)."""
    parser = argparse.ArgumentParser(prog="puppet capture", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return cmd_capture(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
