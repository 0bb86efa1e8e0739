"""Finding a running stack's run directory for command-line tools."""

from __future__ import annotations

import os
from pathlib import Path

from services.runtime.bus import read_peers
from services.runtime.paths import pid_alive, run_base, run_dir


class NoStack(RuntimeError):
    """No running stack could be found (the message says what to do)."""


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
        return d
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
    return stacks[0]


def tool_name(prefix: str) -> str:
    """A unique peer name for a command-line tool process."""
    return f"{prefix}-{os.getpid()}"
