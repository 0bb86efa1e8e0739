"""Where a running stack keeps its run directory (peer announcements, sockets, specs).

``$PUPPET_RUN_BASE`` (default ``/tmp/creature-puppetry-<uid>``) holds one directory per running
launch, named after the launch. Command-line tools (``puppet topic ...``) find stacks there.
"""

from __future__ import annotations

import os
from pathlib import Path


def run_base() -> Path:
    """The directory holding every stack's run directory."""
    env = os.environ.get("PUPPET_RUN_BASE")
    return Path(env) if env else Path(f"/tmp/creature-puppetry-{os.getuid()}")


def run_dir(name: str) -> Path:
    """The run directory of the stack called ``name``."""
    return run_base() / name


def pid_alive(pid: int) -> bool:
    """True if a process with ``pid`` exists (and is not a zombie we can see)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            state = fh.read().rsplit(b")", 1)[1].split()[0]
        return state != b"Z"
    except OSError:
        return True
