"""``puppet topic list | echo TOPIC | hz TOPIC``: look at a running stack, like ``ros2 topic``."""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import sys
import time

import msgspec

from protocol import frames as f
from protocol.topics import TOPICS, UnknownTopic, spec
from services.cli.stack import NoStack, find_stack, tool_name
from services.runtime.bus import read_peers
from services.runtime.paths import pid_alive
from services.runtime.submaster import SubMaster


def _sub(run: str | None, topics: list[str], window: int = 300) -> SubMaster:
    return SubMaster(tool_name("topic"), find_stack(run), topics, recv_hwm=100_000, window=window)


def cmd_list(args: argparse.Namespace) -> int:
    run = find_stack(args.run)
    topics = [t.name for t in TOPICS.values()]
    with SubMaster(tool_name("topic"), run, topics, recv_hwm=100_000) as sm:
        sm.collect(time.monotonic_ns() + round(args.seconds * 1e9))
        counts = dict(sm.count)
    peers = [p.name for p in read_peers(run) if pid_alive(p.pid)]
    print(f"stack {run.name}: {len(peers)} publishers ({', '.join(peers)})")
    print(f"{'topic':<20} {'type':<18} {'nominal Hz':>10} {'measured Hz':>12}  recorded")
    for ts in TOPICS.values():
        hz = counts.get(ts.name, 0) / args.seconds
        if args.active and not hz:
            continue
        kind = ts.frame.__struct_config__.tag
        print(f"{ts.name:<20} {kind:<18} {ts.rate_hz:>10g} {hz:>12.1f}  {'yes' if ts.recorded else 'no'}")
    return 0


def format_frame(frame: object, full: bool = False) -> list[str]:
    """``key: value`` lines of one frame for ``topic echo``; long lists are cut at 12 values
    unless ``full``. A classifier state names its classes: ``active: 1 (trunk_swing)``,
    ``decision: -1 (none)``, ``fill: walk 0.12, trunk_swing 0.80``."""
    data = msgspec.to_builtins(frame)
    lines = []
    for k, v in data.items():
        if isinstance(frame, f.ClassifierState):
            if k in ("decision", "active") and isinstance(v, int):
                name = frame.classes[v] if 0 <= v < len(frame.classes) else ("none" if v == -1 else "?")
                v = f"{v} ({name})"
            elif k == "fill" and len(frame.fill) == len(frame.classes):
                v = ", ".join(f"{c} {x:.2f}" for c, x in zip(frame.classes, frame.fill, strict=True)) or "[]"
        if isinstance(v, list) and len(v) > 12 and not full:
            shown_v = ", ".join(f"{x:.3f}" if isinstance(x, float) else str(x) for x in v[:12])
            v = f"[{shown_v}, ... ({len(v)} values)]"
        lines.append(f"{k}: {v}")
    return lines


def cmd_echo(args: argparse.Namespace) -> int:
    spec(args.topic)  # raises UnknownTopic with the list of topics
    sm = _sub(args.run, [args.topic])
    shown = 0
    try:
        while args.count <= 0 or shown < args.count:
            for rx in sm.update(0.2):
                topic, frame = rx.topic, rx.frame
                data = msgspec.to_builtins(frame)
                if args.json:
                    print(json.dumps(data), flush=True)
                else:
                    print(f"--- {topic}")
                    for line in format_frame(frame, full=args.full):
                        print(line)
                    sys.stdout.flush()
                shown += 1
                if 0 < args.count <= shown:
                    break
    except KeyboardInterrupt:
        pass
    finally:
        sm.close()
    return 0


def cmd_hz(args: argparse.Namespace) -> int:
    spec(args.topic)
    sm = _sub(args.run, [args.topic], window=args.window)
    reports = 0
    try:
        next_report = time.monotonic() + 1.0
        while args.reports <= 0 or reports < args.reports:
            sm.update(0.05)
            if time.monotonic() >= next_report:
                next_report += 1.0
                reports += 1
                stamps = sm.arrivals(args.topic)
                if len(stamps) < 2:
                    print(f"{args.topic}: no new messages", flush=True)
                    continue
                gaps = [(b - a) / 1e9 for a, b in itertools.pairwise(stamps)]
                mean = statistics.fmean(gaps)
                print(
                    f"average rate: {1.0 / mean:.3f}\n"
                    f"\tmin: {min(gaps):.3f}s max: {max(gaps):.3f}s "
                    f"std dev: {statistics.pstdev(gaps):.5f}s window: {len(stamps)}",
                    flush=True,
                )
    except KeyboardInterrupt:
        pass
    finally:
        sm.close()
    return 0


def _guard(func):  # type: ignore[no-untyped-def]
    def run(args: argparse.Namespace) -> int:
        try:
            return int(func(args))
        except (NoStack, UnknownTopic) as exc:
            msg = exc.args[0] if exc.args else str(exc)
            print(f"puppet topic: error: {msg}", file=sys.stderr)
            return 2

    return run


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``puppet topic``."""
    p = sub.add_parser("topic", help="inspect topics of a running stack (list, echo, hz)")
    tsub = p.add_subparsers(dest="topic_command", metavar="ACTION", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--run", help="stack name (default: the only running one)")
    pl = tsub.add_parser("list", parents=[common], help="topics with nominal and measured rates")
    pl.add_argument("--seconds", type=float, default=1.5, help="how long to measure")
    pl.add_argument("--active", action="store_true", help="only topics with traffic")
    pl.set_defaults(func=_guard(cmd_list))
    pe = tsub.add_parser("echo", parents=[common], help="print frames of a topic")
    pe.add_argument("topic")
    pe.add_argument("-n", "--count", type=int, default=0, help="stop after N frames")
    pe.add_argument("--json", action="store_true", help="one JSON object per line")
    pe.add_argument("--full", action="store_true", help="print long arrays in full")
    pe.set_defaults(func=_guard(cmd_echo))
    ph = tsub.add_parser("hz", parents=[common], help="measure the publishing rate of a topic")
    ph.add_argument("topic")
    ph.add_argument("--window", type=int, default=300, help="messages in the rate window")
    ph.add_argument("--reports", type=int, default=0, help="stop after N reports")
    ph.set_defaults(func=_guard(cmd_hz))
