"""Checks of a launch file that can be made before any service starts.

Without them a bad port, an unwritable recorder path, a missing serial port or a corrupt profile
surfaces as a traceback in a service's log, again on every restart. :func:`check_launch` finds
them up front; ``puppet launch`` prints one line per problem and exits 2.

What is checked (enabled services only):

- every ``profile`` key: the file loads (:func:`puppetry.profile.load_profile`);
- ``stage``: a non-loopback ``host`` needs ``allow_remote``; a fixed ``port`` must be free;
- ``recorder``: the output directory exists or can be created, and is writable;
- ``servo``: a serial ``port`` (without ``fakebus``) exists.
"""

from __future__ import annotations

import errno
import os
import socket
from pathlib import Path
from typing import Any

import msgspec


def _writable_dir(d: Path) -> str | None:
    """None if files can be created in ``d`` (or in the directory that would hold it)."""
    probe = d
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        return f"{probe} is not a directory"
    if not os.access(probe, os.W_OK | os.X_OK):
        return f"{probe} is not writable by this user"
    return None


def _port_free(host: str, port: int) -> str | None:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                return f"port {port} on {host} is in use (another stage running? set port = 0 to pick a free one)"
            return f"cannot listen on {host}:{port}: {exc.strerror or exc}"
    return None


def _check_service(name: str, type_: str, config: dict[str, Any]) -> list[str]:
    where = f"[services.{name}]"
    problems: list[str] = []
    profile = config.get("profile")
    if isinstance(profile, str) and profile:
        from puppetry.profile import ProfileError, load_profile

        try:
            load_profile(profile)
        except (ProfileError, OSError) as exc:
            problems.append(f"{where} profile: {exc}")
    if type_ == "stage":
        from services.stage.server import is_loopback

        host = str(config.get("host", "127.0.0.1"))
        port = int(config.get("port", 8470))
        if not is_loopback(host) and not config.get("allow_remote", False):
            problems.append(
                f"{where} host {host!r} is not loopback: set allow_remote = true to serve the stage "
                "on the network (every request then needs the access token in the printed URL)"
            )
        elif port:
            why = _port_free(host, port)
            if why:
                problems.append(f"{where} {why}")
    elif type_ == "recorder":
        output = str(config.get("output", "recordings/{launch}-{time}.mcap"))
        d = Path(output).parent
        why = _writable_dir(d if d.is_absolute() else Path.cwd() / d)
        if why:
            problems.append(f"{where} output {output!r}: {why}")
    elif type_ == "capture" and config.get("source") == "replay":
        # Checked here rather than when the file loads, so `puppet launch FILE --graph` draws a
        # demo whose take is not built yet; the capture service refuses it at start too.
        from hw.sources.replay import ReplayOptions, check_options
        from protocol.recording import RecordingError

        try:
            check_options(msgspec.convert(config.get("replay", {}), ReplayOptions))
        except (ValueError, OSError, msgspec.ValidationError, RecordingError) as exc:
            problems.append(f"{where} replay: {exc}")
    elif type_ == "servo":
        port = config.get("port", "")
        if isinstance(port, str) and port and not config.get("fakebus", 0) and not Path(port).exists():
            problems.append(
                f"{where} serial port {port} does not exist (plugged in? `puppet servo scan` lists "
                "ports; `fakebus = 12` emulates a bus)"
            )
    return problems


def check_launch(launch: Any) -> list[str]:
    """One line per problem found in a loaded launch file (empty: nothing found)."""
    problems: list[str] = []
    for name, svc in launch.services.items():
        if getattr(svc, "enabled", True):
            problems += _check_service(name, svc.type, dict(svc.config))
    return problems
