"""The service process entry point: ``python -m services.node SPEC.json``.

:func:`main` reads the spec the supervisor wrote, :func:`build_node` looks the node's type up
in :mod:`services.registry` and validates its config, and :func:`run_node` sets up logging,
signals and the orphan guard and hands the node to a :class:`~services.runtime.runner.Runner`.
``python -m services.node --standby MOD,MOD READY_FD`` is the supervisor's warm standby
(:mod:`services.runtime.standby`), which ends up here too once it is given a spec. The
exit codes are the contract's (:data:`services.runtime.node.PERMANENT_EXIT_CODES`).
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import sys
import time
from pathlib import Path

import msgspec

from services.registry import node_class
from services.runtime.config import NodeSpec, validate_config
from services.runtime.logsetup import setup_logging
from services.runtime.node import EXIT_CANNOT_START, Node
from services.runtime.runner import Runner
from services.runtime.standby import standby_main

log = logging.getLogger("services.node")


def set_parent_death_signal() -> None:
    """Ask Linux to SIGTERM us if the supervisor dies, so a killed supervisor leaves no orphans."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        pr_set_pdeathsig = 1
        libc.prctl(pr_set_pdeathsig, signal.SIGTERM, 0, 0, 0)
    except OSError:
        pass


def _orphan_guard(runner: Runner, supervisor_pid: int, grace_s: float) -> None:
    """Stop when the supervisor is gone, and leave hard if the loop cannot stop itself.

    PR_SET_PDEATHSIG delivers one SIGTERM, which a loop stuck in a hook never sees; this thread
    makes sure a killed supervisor leaves no orphans even then.
    """
    import threading

    def watch() -> None:
        stop_seen: float | None = None
        while True:
            time.sleep(0.25)
            if os.getppid() != supervisor_pid:
                runner.stop_requested = True
            if runner.stop_requested and stop_seen is None:
                stop_seen = time.monotonic()
            if stop_seen is not None and os.getppid() != supervisor_pid and time.monotonic() - stop_seen > grace_s:
                os._exit(1)

    threading.Thread(target=watch, name="orphan-guard", daemon=True).start()


def build_node(spec: NodeSpec) -> Node:
    """Instantiate the node class for ``spec.type`` with its validated config."""
    cls = node_class(spec.type)
    config = validate_config(spec.name, cls.Config, spec.config)
    node = cls(spec.name, config, spec.launch_text)
    node.run_name = Path(spec.run_dir).name if spec.run_dir else ""
    node.run_dir = spec.run_dir
    return node


def apply_nice(name: str, increment: int) -> int:
    """Make this process ``increment`` nicer than it started (launch file ``nice``; 0 keeps
    the supervisor's), before the bus creates its I/O threads (threads inherit it); returns the
    niceness in effect. A negative increment (a higher priority) needs root or CAP_SYS_NICE:
    without it, a warning says so and the process keeps its niceness."""
    if increment == 0:
        return os.getpriority(os.PRIO_PROCESS, 0)
    try:
        return os.nice(increment)
    except PermissionError:
        now = os.getpriority(os.PRIO_PROCESS, 0)
        log.warning("%s: cannot raise its priority by %d (needs root or CAP_SYS_NICE); running at "
                    "nice %d", name, -increment, now)
        return now


def run_node(spec: NodeSpec) -> int:
    """Run a service process from its spec: logging, signals, loop, close."""
    bridge = setup_logging(spec.name, spec.log_level)
    if spec.supervisor_pid:
        set_parent_death_signal()
        if os.getppid() != spec.supervisor_pid:
            log.error("supervisor %d is gone before start; exiting", spec.supervisor_pid)
            return 1
    apply_nice(spec.name, spec.nice)
    node = build_node(spec)
    runner = Runner(node, spec)
    runner.bridge = bridge
    signal.signal(signal.SIGINT, runner.request_stop)
    signal.signal(signal.SIGTERM, runner.request_stop)
    signal.signal(signal.SIGUSR1, runner.request_hurried_stop)
    if spec.supervisor_pid:
        _orphan_guard(runner, spec.supervisor_pid, grace_s=10.0)
    return runner.run()


def main(argv: list[str] | None = None) -> int:
    """``python -m services.node SPEC.json``: run one service from a spec file.

    ``python -m services.node --standby MOD,MOD READY_FD`` is the supervisor's warm standby
    (:mod:`services.runtime.standby`).
    """
    args = sys.argv[1:] if argv is None else argv
    if len(args) in (2, 3) and args[0] == "--standby":  # the supervisor's warm standby
        set_parent_death_signal()
        modules = [m for m in args[1].split(",") if m]
        return standby_main(modules, int(args[2]) if len(args) == 3 else -1, run=lambda spec: main([spec]))
    if len(args) != 1:
        print("usage: python -m services.node SPEC.json", file=sys.stderr)
        return 2
    spec = msgspec.json.decode(Path(args[0]).read_bytes(), type=NodeSpec)
    try:
        return run_node(spec)
    except Exception as exc:  # noqa: BLE001 - config errors and the like: one clear line, distinct code
        print(f"{spec.name}: error: {exc}", file=sys.stderr)
        return EXIT_CANNOT_START
