"""The supervisor's side of the warm standby (:mod:`services.runtime.standby`).

One standby at a time, for the whole stack: any service's restart can adopt it, and a new one
is started once every service is up again (not during a start, where it would compete for the
CPU with the process being waited for). Which modules it preloads follows from the launch
file's service types. A standby that dies before it is used is logged; after a few such deaths
the supervisor stops making them and restarts cold, as without the option.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from collections.abc import Iterable
from pathlib import Path

import msgspec

from services.registry import node_types
from services.runtime.standby import Assignment

log = logging.getLogger("services.supervisor")

#: Standbys that may die unused before the supervisor gives up on them for this run.
MAX_DEAD_STANDBYS = 3


def preload_modules(types: Iterable[str]) -> list[str]:
    """The modules a standby imports for services of these ``types`` (runtime first)."""
    known = node_types()
    mods = {known[t].partition(":")[0] for t in types if t in known}
    return ["services.runtime.entry", *sorted(mods)]


class Standby:
    """One waiting ``python -m services.node --standby`` process."""

    def __init__(self, proc: subprocess.Popen[bytes], ready_r: int) -> None:
        self.proc = proc
        self._ready_r = ready_r  # read end of the pipe it writes one byte to once imported
        self.is_ready = False  # imports done (as last seen by ready())

    @classmethod
    def start(cls, modules: list[str], env: dict[str, str], *, to_devnull: bool) -> Standby:
        """Spawn one (own session, like every service). ``to_devnull``: the services log to
        files, so the standby's own output before its assignment goes nowhere."""
        out = subprocess.DEVNULL if to_devnull else None
        r, w = os.pipe()
        try:
            proc = subprocess.Popen(
                [sys.executable, "-m", "services.node", "--standby", ",".join(modules), str(w)],
                stdin=subprocess.PIPE,
                stdout=out,
                stderr=out,
                env=env,
                start_new_session=True,
                pass_fds=(w,),
            )
        except OSError:
            os.close(r)
            raise
        finally:
            os.close(w)
        os.set_blocking(r, False)
        return cls(proc, r)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def ready(self) -> bool:
        """Imports done and waiting (never blocks); updates :attr:`is_ready`."""
        if not self.is_ready and self._ready_r >= 0:
            try:
                self.is_ready = os.read(self._ready_r, 1) == b"r"
            except BlockingIOError:
                return False
            os.close(self._ready_r)  # the byte, or end of file: nothing more will come
            self._ready_r = -1
        return self.is_ready and self.alive()

    def assign(self, spec_path: Path, log_path: Path | None) -> subprocess.Popen[bytes] | None:
        """Make it run ``spec_path``; the process, or None if it is not ready or gone (start one
        cold then; a standby still importing stays for the next restart)."""
        if not self.ready() or self.proc.stdin is None:
            return None
        order = Assignment(spec=str(spec_path), log=str(log_path) if log_path is not None else None)
        try:
            self.proc.stdin.write(msgspec.json.encode(order) + b"\n")
            self.proc.stdin.close()
        except OSError:  # it died between the check and the write
            self.close()
            return None
        return self.proc

    def close(self) -> None:
        """End an unused standby (end of file on its stdin, then SIGKILL if it lingers)."""
        if self._ready_r >= 0:
            os.close(self._ready_r)
            self._ready_r = -1
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            try:
                self.proc.stdin.close()
            except OSError:
                pass
        try:
            self.proc.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
