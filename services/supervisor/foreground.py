"""Run a launch file in the foreground with a live status table: ``puppet launch FILE``
(:mod:`services.cli.launch_cmd` registers it) and ``python -m services.supervisor FILE``.

The supervisor runs in this process (it is the services' parent, so their PDEATHSIG points at
it). Ctrl-C (or SIGTERM) stops every service in reverse start order; a second Ctrl-C skips the
grace periods (the servo's ease to rest) but each service still closes (torque off, files
closed); a third one kills. ``--set KEY=VALUE`` overrides a value of the launch file
(:mod:`services.supervisor.overrides`). Exit code: 0 after a clean stop, 1 if a service failed (or the stack is already
running), 2 for an invalid launch file. ``--graph [text|dot|mermaid]`` prints the file's dataflow
(publishers, topics, subscribers, machines; :mod:`services.supervisor.graph`) and starts nothing.

Output: on a terminal, a table refreshed twice a second; services' own output then goes to
``<run_dir>/logs/<name>.log`` (unless ``--log-dir``) so it cannot tear the table, and their
``sys.log`` warnings are printed above it. With ``--no-table`` or when stdout is not a terminal,
services inherit the terminal (or write to ``--log-dir``) and one status line per service is
printed every few seconds. Either way a final status line per service is printed at the end.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path
from typing import Any

from services.runtime.config import ConfigError
from services.supervisor.launch import load_launch
from services.supervisor.overrides import parse_set
from services.supervisor.supervisor import ServiceState, Supervisor, SupervisorError

#: Seconds between status lines in line mode.
LINE_PERIOD_S = 5.0
#: Seconds between table refreshes.
TABLE_PERIOD_S = 0.5


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``launch`` arguments (shared with ``python -m services.supervisor``)."""
    parser.add_argument("file", type=Path, metavar="FILE", help="launch file (TOML)")
    parser.add_argument(
        "--no-table",
        action="store_true",
        help="print status lines instead of the live table (the default when not on a TTY)",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        dest="overrides",
        help="override a launch-file value, e.g. services.capture.config.replay.path=take.mcap or "
        "'services.*.config.profile=build/demo/spider/profile.puppet' (VALUE is read as TOML, "
        "else as a string; repeatable)",
    )
    parser.add_argument(
        "--graph",
        nargs="?",
        const="text",
        choices=("text", "dot", "mermaid"),
        metavar="FORMAT",
        help="print the dataflow (who publishes which topic, who subscribes, on which machine) "
        "and exit without starting anything; FORMAT: text (default), dot (Graphviz) or mermaid",
    )
    parser.add_argument(
        "--log-dir",
        type=Path,
        metavar="DIR",
        help="append each service's output to DIR/NAME.log instead of the terminal",
    )


def _num(value: float, fmt: str = "{:.1f}") -> str:
    return "-" if value < 0 else fmt.format(value)


def status_fields(st: ServiceState) -> dict[str, str]:
    """One service's status as display strings (shared by the table and the lines)."""
    hb = st.last_hb
    return {
        "service": st.name,
        "state": st.shown_state,  # "stalled": running, but no output while inputs flow
        "pid": str(st.pid) if st.proc is not None else "-",
        "restarts": str(st.restarts),
        "rate_hz": _num(hb.rate_hz) if hb else "-",
        "latency_ms": _num(hb.latency_ms) if hb else "-",
        "lag_ms": _num(hb.loop_lag_ms) if hb else "-",
        "in": str(hb.frames_in) if hb else "-",
        "out": str(hb.frames_out) if hb else "-",
        "rejected": str(hb.rejected) if hb else "-",
        "dropped": str(hb.dropped) if hb else "-",
        "info": st.reason if st.shown_state not in ("running", "starting") else st.last_log,
    }


def status_line(st: ServiceState) -> str:
    """A one-line status of one service."""
    s = status_fields(st)
    return (
        f"{s['service']}: {s['state']} pid={s['pid']} restarts={s['restarts']} "
        f"rate={s['rate_hz']}Hz latency={s['latency_ms']}ms lag={s['lag_ms']}ms "
        f"in={s['in']} out={s['out']} rejected={s['rejected']} dropped={s['dropped']}"
        + (f" ({s['info']})" if s["info"] else "")
    )


def _table(sup: Supervisor) -> Any:
    from rich.table import Table

    table = Table(title=f"{sup.launch.name} ({sup.phase})", caption=f"warm standby: {sup.standby_state}", expand=False)
    for col, justify in (
        ("service", "left"),
        ("state", "left"),
        ("pid", "right"),
        ("restarts", "right"),
        ("rate Hz", "right"),
        ("latency ms", "right"),
        ("lag ms", "right"),
        ("in", "right"),
        ("out", "right"),
        ("rejected", "right"),
        ("dropped", "right"),
        ("info", "left"),
    ):
        table.add_column(col, justify=justify)  # type: ignore[arg-type]
    colors = {"running": "green", "failed": "red", "backoff": "yellow", "starting": "cyan", "stalled": "red"}
    for st in sup.services:
        s = status_fields(st)
        state = f"[{colors[s['state']]}]{s['state']}[/]" if s["state"] in colors else s["state"]
        table.add_row(
            s["service"],
            state,
            s["pid"],
            s["restarts"],
            s["rate_hz"],
            s["latency_ms"],
            s["lag_ms"],
            s["in"],
            s["out"],
            s["rejected"],
            s["dropped"],
            s["info"][:60],
        )
    return table


def _run_lines(sup: Supervisor) -> int:
    next_line = time.monotonic() + LINE_PERIOD_S

    def tick(s: Supervisor) -> None:
        nonlocal next_line
        if time.monotonic() >= next_line:
            next_line = time.monotonic() + LINE_PERIOD_S
            for st in s.services:
                print(status_line(st), flush=True)

    return sup.run(on_tick=tick)


def _run_table(sup: Supervisor) -> int:
    from rich.console import Console
    from rich.live import Live
    from rich.logging import RichHandler

    console = Console()
    live = Live(console=console, auto_refresh=False, transient=False)
    # Log records must go through the live console or they tear the table: swap the root
    # handlers (set up by ``puppet`` on the original stderr) for a rich one while it runs.
    root = logging.getLogger()
    saved = list(root.handlers)
    for h in saved:
        root.removeHandler(h)
    root.addHandler(RichHandler(console=console, show_path=False))

    def on_log(service: str, level: str, message: str) -> None:
        if level in ("warning", "error", "critical"):
            console.print(f"[{service}] {level}: {message}", markup=False, highlight=False)

    sup.on_log = on_log
    next_draw = 0.0

    def tick(s: Supervisor) -> None:
        nonlocal next_draw
        if time.monotonic() >= next_draw:
            next_draw = time.monotonic() + TABLE_PERIOD_S
            live.update(_table(s), refresh=True)

    try:
        with live:
            code = sup.run(on_tick=tick)
            live.update(_table(sup), refresh=True)
    finally:
        root.handlers.clear()
        for h in saved:
            root.addHandler(h)
    return code


def run(args: argparse.Namespace) -> int:
    """Run the launch file named in ``args``; returns the exit code."""
    try:
        launch = load_launch(args.file, [parse_set(a) for a in getattr(args, "overrides", [])])
    except ConfigError as exc:
        print(f"puppet launch: error: {exc}", file=sys.stderr)
        return 2
    except UnicodeDecodeError:
        print(f"puppet launch: error: {args.file} is not a launch file (not UTF-8 text)", file=sys.stderr)
        return 2
    if getattr(args, "graph", None):
        from services.supervisor.graph import render

        sys.stdout.write(render(launch, args.graph))
        return 0
    from services.supervisor.preflight import check_launch

    problems = check_launch(launch)
    for p in problems:
        print(f"puppet launch: error: {args.file}: {p}", file=sys.stderr)
    if problems:
        return 2
    table = not args.no_table and sys.stdout.isatty()
    log_dir: Path | None = args.log_dir
    sup = Supervisor(launch, log_dir=log_dir)
    if table and log_dir is None:
        sup.log_dir = sup.run_dir / "logs"
    try:
        code = _run_table(sup) if table else _run_lines(sup)
    except SupervisorError as exc:
        print(f"puppet launch: error: {exc}", file=sys.stderr)
        return 1
    if not table:
        for st in sup.services:
            print(status_line(st), flush=True)
    print(f"{launch.name}: stopped ({sup.stop_reason}), exit code {code}", flush=True)
    return code


def main(argv: list[str] | None = None) -> int:
    """``python -m services.supervisor FILE``: the same as ``puppet launch FILE``."""
    parser = argparse.ArgumentParser(prog="puppet launch", description=__doc__)
    add_arguments(parser)
    args = parser.parse_args(argv)
    if not logging.getLogger().handlers:
        logging.basicConfig(
            level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
        )
    return run(args)
