"""Finding a running stack's run directory for command-line tools."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from services.runtime.bus import read_peers
from services.runtime.paths import (
    UnsafeRunDir,
    check_private_dir,
    check_run_dir,
    pid_alive,
    prepare_run_dir,
    run_base,
    run_dir,
)


class NoStack(RuntimeError):
    """No running stack could be found (the message says what to do)."""


class UnsafeStack(NoStack):
    """The run base or a run directory is writable by another local user: not trusted."""


def _checked(check: Callable[..., object], *args: object) -> None:
    try:
        check(*args)
    except UnsafeRunDir as exc:
        raise UnsafeStack(str(exc)) from None


def create_run_dir(name: str) -> Path:
    """The run dir of ``name``, created (0700) if missing; :class:`UnsafeStack` if not private."""
    d = run_dir(name)
    _checked(prepare_run_dir, d)
    return d


def live_stacks() -> list[Path]:
    """Run directories with at least one live peer."""
    base = run_base()
    if not base.is_dir():
        return []
    out = []
    for d in sorted(base.iterdir()):
        if d.is_dir() and any(pid_alive(p.pid) for p in read_peers(d)):
            out.append(d)
    return out


def find_stack(name: str | None) -> Path:
    """The run dir of ``name``, or the only running stack; :class:`NoStack` otherwise."""
    if name:
        d = run_dir(name)
        if not d.is_dir():
            raise NoStack(f"no stack named {name!r} under {run_base()}")
        _checked(check_run_dir, d)  # its peer files and sockets are trusted only if private
        return d
    if run_base().is_dir():
        _checked(check_private_dir, run_base(), "run base")
    stacks = live_stacks()
    if not stacks:
        raise NoStack(
            f"no running stack found under {run_base()}; start one with "
            "`puppet launch launch/demo.toml`, or pass --run NAME "
            "(PUPPET_RUN_BASE selects another base directory)"
        )
    if len(stacks) > 1:
        names = ", ".join(d.name for d in stacks)
        raise NoStack(f"several stacks are running ({names}); choose one with --run NAME")
    _checked(check_run_dir, stacks[0])
    return stacks[0]


def tool_name(prefix: str) -> str:
    """A unique peer name for a command-line tool process."""
    return f"{prefix}-{os.getpid()}"
