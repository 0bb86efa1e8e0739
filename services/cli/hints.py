"""The ``puppet`` command as the user can type it, for hints printed by the CLI.

``make setup`` installs ``puppet`` into ``.venv/bin/`` only; a hint saying ``puppet design fit
...`` fails in a shell where the venv is not activated. :func:`puppet_command` gives ``puppet``
when that name on ``$PATH`` is this very program, else the program's path (relative to the
working directory when it lies below it: ``.venv/bin/puppet``).
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path


def puppet_command(argv0: str | None = None, executable: str | None = None) -> str:
    """``puppet``, ``.venv/bin/puppet`` or an absolute path: what runs this CLI from here."""
    a0 = Path(sys.argv[0] if argv0 is None else argv0)
    exe = a0 if a0.name == "puppet" else Path(executable or sys.executable).parent / "puppet"
    if not exe.is_file():
        return "puppet"
    found = shutil.which("puppet")
    if found and os.path.samefile(found, exe):
        return "puppet"
    full = exe.absolute()
    cwd = Path.cwd()
    if full.is_relative_to(cwd) and cwd != Path(cwd.anchor):
        return str(full.relative_to(cwd))
    return str(full)
