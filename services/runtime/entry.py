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
import errno
import logging
import os
import re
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


#: Linux's autogroup (CONFIG_SCHED_AUTOGROUP, on by default in most distributions): the CPU is
#: shared between sessions first, and a process's niceness only ranks it within its session.
AUTOGROUP_ENABLED = Path("/proc/sys/kernel/sched_autogroup_enabled")
AUTOGROUP_SELF = Path("/proc/self/autogroup")
#: How long to retry an autogroup change the kernel refuses for now (it takes one unprivileged
#: change per 100 ms, machine-wide, and a stack starts several nice services at once).
AUTOGROUP_RETRY_S = 2.0


def autogroup_id() -> int | None:
    """This process's autogroup id, or None when it has none of its own: autogroup off, or the
    process is in the default autogroup (a session started by init, as in a container or a CI
    runner), for which the kernel shows an empty ``/proc/self/autogroup``. A process that
    starts a session of its own (``setsid``) gets an autogroup of its own."""
    try:
        if AUTOGROUP_ENABLED.read_text().strip() != "1":
            return None
        text = AUTOGROUP_SELF.read_text()
    except OSError:
        return None
    match = re.match(r"/autogroup-(\d+)\s", text)
    return int(match.group(1)) if match else None


def apply_nice(name: str, increment: int) -> int:
    """Make this process ``increment`` nicer than it started (launch file ``nice``; 0 keeps
    the supervisor's), before the bus creates its I/O threads (threads inherit it); returns the
    niceness in effect. A negative increment (a higher priority) needs root or CAP_SYS_NICE:
    without it, a warning says so and the process keeps its niceness.

    With autogroup on, the niceness is given to the process's session as well
    (:func:`set_autogroup_nice`): the supervisor starts every service in a session of its own,
    where its niceness alone would change nothing against the other services."""
    if increment == 0:
        return os.getpriority(os.PRIO_PROCESS, 0)
    try:
        now = os.nice(increment)
    except PermissionError:
        now = os.getpriority(os.PRIO_PROCESS, 0)
        log.warning("%s: cannot raise its priority by %d (needs root or CAP_SYS_NICE); running at "
                    "nice %d", name, -increment, now)
        return now
    set_autogroup_nice(name, now)
    return now


def set_autogroup_nice(name: str, nice: int) -> bool:
    """Give this process's autogroup (its session's CPU share) the niceness ``nice``; returns
    whether it was set. Only for a process that leads its own session (a service started by the
    supervisor), so it never changes the share of a shell or a test run it was started from;
    False without autogroup. With autogroup on, the scheduler first divides the CPU between
    sessions, each at its autogroup's niceness (0 for a new session), and only then between the
    processes of a session by their own niceness: a service at ``nice = 10`` in its own session
    got the same share as one at 0, and the servo's ``nice = -5`` was no higher a priority."""
    if autogroup_id() is None:
        return False
    if os.getsid(0) != os.getpid():
        return False
    deadline = time.monotonic() + AUTOGROUP_RETRY_S
    while True:
        try:
            AUTOGROUP_SELF.write_text(f"{nice}\n")
            return True
        except PermissionError:
            log.warning("%s: cannot give its session nice %d (needs root or CAP_SYS_NICE); its niceness "
                        "only ranks it within its own session", name, nice)
            return False
        except OSError as exc:
            if exc.errno == errno.EAGAIN and time.monotonic() < deadline:
                time.sleep(0.05)
                continue
            log.warning("%s: cannot give its session nice %d (%s); its niceness only ranks it within its "
                        "own session", name, nice, exc)
            return False


#: sched_setattr(2) by machine (Python has no wrapper).
_SYS_SCHED_SETATTR = {"x86_64": 314, "aarch64": 274, "armv7l": 380, "riscv64": 274}
#: The slice a task may ask for, in microseconds (the kernel's bounds).
_SLICE_US = (100, 100_000)


def request_cpu_slice(name: str, slice_us: float) -> bool:
    """Ask the scheduler to run the calling thread in slices of ``slice_us`` (Linux 6.12+
    EEVDF: ``sched_attr.sched_runtime`` of a normal task, no privilege needed); returns whether
    the kernel took it. A task that asks for a shorter slice than the default (about 3 ms) gets
    an earlier deadline, so it runs sooner when it wakes, and is preempted sooner when it
    overstays: what a control loop that wakes every few milliseconds for a little work wants
    on a busy machine. Its CPU share (niceness) is unchanged. Older kernels and other systems
    ignore or refuse it (False, logged at debug level)."""
    import platform
    import struct

    nr = _SYS_SCHED_SETATTR.get(platform.machine())
    if nr is None or not sys.platform.startswith("linux"):
        return False
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            return False  # a real-time or batch policy someone chose: not ours to change
        nice = os.getpriority(os.PRIO_PROCESS, 0)
        runtime_ns = int(min(max(slice_us, _SLICE_US[0]), _SLICE_US[1]) * 1000)
        # struct sched_attr (SCHED_ATTR_SIZE_VER1, 56 bytes): size, policy, flags, nice,
        # priority, runtime, deadline, period, util_min, util_max.
        attr = ctypes.create_string_buffer(struct.pack("IIQiIQQQII", 56, os.SCHED_OTHER, 0, nice, 0,
                                                       runtime_ns, 0, 0, 0, 0))
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.syscall(nr, 0, attr, 0) != 0:
            log.debug("%s: sched_setattr (a %g us slice) refused: %s", name, slice_us,
                      os.strerror(ctypes.get_errno()))
            return False
    except (OSError, AttributeError) as exc:
        log.debug("%s: no CPU slice request: %s", name, exc)
        return False
    return True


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
    if runner.decl.cpu_slice_us > 0:
        request_cpu_slice(spec.name, runner.decl.cpu_slice_us)  # this (the loop's) thread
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
