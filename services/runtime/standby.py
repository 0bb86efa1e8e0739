"""A warm standby service process: interpreter up and imports done, waiting for its spec.

Most of a service's restart time is the interpreter starting and importing numpy, pyzmq,
msgspec, aiohttp and the service's own modules (0.3-0.5 s of the 1 s restart budget on the
2-core machine; the code itself starts in tens of milliseconds). So the supervisor keeps one
process started ahead with ``python -m services.node --standby MODULES READY_FD``: it imports
the modules every service type of the launch file needs, writes one byte to the inherited pipe
``READY_FD`` and blocks on stdin (a restart before that byte starts cold: finishing every
service type's imports would take longer than one type's). A restart writes one
JSON line ``{"spec": PATH, "log": PATH or null}`` to it, and the process then runs that spec
exactly as ``python -m services.node SPEC`` would (same entry point, same exit codes), with
stdout and stderr moved onto the service's log file when there is one. End of file on stdin
(the supervisor stopped, or died) ends the standby with code 0; it also asks for SIGTERM when
the supervisor dies, as every service does.
"""

from __future__ import annotations

import importlib
import os
import sys
from collections.abc import Callable

import msgspec


class Assignment(msgspec.Struct, forbid_unknown_fields=True):
    """What the supervisor tells a standby to become."""

    spec: str  # the NodeSpec JSON file
    log: str | None = None  # append stdout and stderr here (None: keep the inherited ones)


def _preload(modules: list[str]) -> None:
    for name in modules:
        try:
            importlib.import_module(name)
        except Exception as exc:  # noqa: BLE001 - the service's own start reports it properly
            print(f"standby: cannot preload {name}: {exc}", file=sys.stderr, flush=True)


def _redirect(log_path: str | None) -> None:
    """Point fd 0 at /dev/null and fds 1 and 2 at ``log_path``, as a cold start has them."""
    devnull = os.open(os.devnull, os.O_RDONLY)
    os.dup2(devnull, 0)
    os.close(devnull)
    if log_path:
        fd = os.open(log_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)


def standby_main(modules: list[str], ready_fd: int, run: Callable[[str], int]) -> int:
    """Preload ``modules``, say so on ``ready_fd`` (one byte, then closed), wait for an
    :class:`Assignment` on stdin, and ``run`` its spec file as a cold start would; the exit code.

    The caller (:func:`services.runtime.entry.main`, which passes itself as ``run``) has already
    asked for the parent-death signal; this module imports nothing of the runtime, so the entry
    point can import it without a circle."""
    _preload(modules)
    if ready_fd >= 0:
        try:
            os.write(ready_fd, b"r")
            os.close(ready_fd)
        except OSError:
            pass  # the supervisor stopped listening: it will see us as not ready, start cold
    line = sys.stdin.buffer.readline()
    if not line.strip():
        return 0  # not needed after all
    try:
        order = msgspec.json.decode(line, type=Assignment)
    except msgspec.DecodeError as exc:
        print(f"standby: bad assignment {line[:200]!r}: {exc}", file=sys.stderr, flush=True)
        return 2
    _redirect(order.log)
    return run(order.spec)
