"""``puppet record``, ``puppet replay FILE``, ``puppet info FILE`` (like ``ros2 bag``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from protocol.recording import RecordingError, RecordingReader, format_info
from services.cli.stack import NoStack, UnsafeStack, create_run_dir, find_stack, tool_name
from services.runtime.config import NodeSpec
from services.runtime.entry import run_node


def _run_dir(run: str | None, create: bool) -> Path:
    try:
        return find_stack(run)
    except UnsafeStack:
        raise
    except NoStack:
        if not create:
            raise
        return create_run_dir(run or "default")


#: ``puppet info`` exit code for a recording with damaged chunks (it still prints the summary).
EXIT_DAMAGED = 1


def cmd_info(args: argparse.Namespace) -> int:
    try:
        with RecordingReader(args.file) as reader:
            info = reader.info(verify=True)  # reads every chunk: CRCs, decompression, sizes
            print(format_info(info))
    except RecordingError as exc:
        print(f"puppet info: error: {exc}", file=sys.stderr)
        return 2
    if info.damaged_chunks:
        print(
            f"puppet info: {args.file}: damaged: {info.damaged_chunks} chunks unreadable "
            "(replay skips them; copy the file again or re-record)",
            file=sys.stderr,
        )
        return EXIT_DAMAGED
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from protocol.playback import check_replayable, selected_topics

    try:
        with RecordingReader(args.file) as reader:  # fail early, with the reader's message
            check_replayable(reader, selected_topics(reader, args.topics or []))
        d = _run_dir(args.run, create=True)
    except (RecordingError, NoStack, ValueError) as exc:
        print(f"puppet replay: error: {exc}", file=sys.stderr)
        return 2
    config = {
        "file": str(args.file),
        "speed": args.speed,
        "max": args.max,
        "loop": args.loop,
        "topics": args.topics or [],
    }
    if args.no_restamp:
        config["restamp"] = False
    expect = {t: args.wait_subscribers for t in (args.topics or ["capture.skeleton"])}
    spec = NodeSpec(
        name=tool_name("replay"),
        type="replay",
        run_dir=str(d),
        config=config,
        expect_subscribers=expect if args.wait_subscribers else {},
        wait_subscribers_s=args.wait_timeout,
    )
    print(f"replaying {args.file} into stack {d.name}", file=sys.stderr)
    return run_node(spec)


def cmd_record(args: argparse.Namespace) -> int:
    try:
        d = _run_dir(args.run, create=True)
    except NoStack as exc:
        print(f"puppet record: error: {exc}", file=sys.stderr)
        return 2
    config: dict[str, object] = {"output": args.output, "topics": args.topics or []}
    spec = NodeSpec(name=tool_name("record"), type="recorder", run_dir=str(d), config=config)
    print(f"recording stack {d.name} to {args.output} (Ctrl-C to stop)", file=sys.stderr)
    return run_node(spec)


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``puppet info``, ``puppet replay`` and ``puppet record``."""
    p = sub.add_parser("info", help="summarise a recording (topics, counts, rates, duration)")
    p.add_argument("file", type=Path)
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("replay", help="publish a recording onto a running stack")
    p.add_argument("file", type=Path)
    p.add_argument("--speed", type=float, default=1.0, help="time factor (2 = twice as fast)")
    p.add_argument("--max", action="store_true", help="as fast as the consumers take it")
    p.add_argument("--loop", action="store_true", help="start over at the end")
    p.add_argument("--topics", nargs="*", help="replay only these topics")
    p.add_argument("--no-restamp", action="store_true", help="publish recorded bytes unchanged")
    p.add_argument("--run", help="stack name (default: the only running one)")
    p.add_argument(
        "--wait-subscribers", type=int, default=0, metavar="N",
        help="wait for N subscribers per topic before the first frame",
    )
    p.add_argument("--wait-timeout", type=float, default=10.0)
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("record", help="record a running stack's topics")
    p.add_argument("-o", "--output", default="recordings/{launch}-{time}.mcap")
    p.add_argument("--topics", nargs="*", help="record only these topics")
    p.add_argument("--run", help="stack name (default: the only running one)")
    p.set_defaults(func=cmd_record)
