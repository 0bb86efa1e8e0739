"""The fake servo bus (``hw.fakebus``) set up to match a puppet file: same IDs and models.

For demos and tests without hardware: ``with fakebus_for(puppet) as fb: ... fb.port``. The
emulator runs as its own process (the SDK busy-waits; an emulator thread would be starved).
"""

from __future__ import annotations

import os
import select
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from hw.dynamixel.puppet_file import Puppet

_MODEL_FLAG = {"XL430-W250": "xl430", "XM430-W350": "xm430"}


def fakebus_toml(puppet: Puppet, servos: int | None = None, extra: str = "") -> str:
    """A fake-bus config: IDs 1..``servos`` (default: the puppet's IDs), the puppet's models."""
    lines = []
    if servos:
        lines.append(f"servos = {int(servos)}")
    else:
        lines.append(f"ids = [{', '.join(str(i) for i in puppet.ids)}]")
    lines.append(f"baud = {puppet.bus.baud}")
    lines.append(extra)
    for s in puppet.servos:
        lines += ["", "[[servo]]", f"id = {s.id}", f'model = "{_MODEL_FLAG[s.model]}"',
                  f"start_position = {s.rest_ticks}"]
    return "\n".join(lines) + "\n"


def _child_setup() -> None:
    # Its own session: a supervisor's SIGINT to the servo service's process group must not kill
    # the emulator before the service has eased the puppet to rest and switched torque off. And
    # it dies with its parent, so a SIGKILLed service leaves no emulator behind.
    import ctypes
    import signal

    os.setsid()
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG
    except OSError:
        pass
    # The emulator stands in for the servos, so it runs at its service's priority: the niceness
    # it inherits, given to its new session too (with Linux autogroup the CPU is shared between
    # sessions first, and a new session starts at nice 0 whatever its processes' niceness).
    nice = os.getpriority(os.PRIO_PROCESS, 0)
    if nice:
        try:
            with open("/proc/self/autogroup", "w") as fh:
                fh.write(f"{nice}\n")
        except OSError:
            pass  # no autogroup, or not permitted: the process niceness is all there is


def _start(servos: int, startup_timeout: float = 10.0, **opts: Any) -> Any:
    from hw.fakebus.launcher import FakeBusError, FakeBusProcess, fakebus_argv

    repo = Path(__file__).resolve().parents[2]
    env = dict(os.environ)
    env["PYTHONPATH"] = str(repo) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    cmd = [sys.executable, "-m", "hw.fakebus", *fakebus_argv(servos, **opts)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, env=env,
                            preexec_fn=_child_setup)  # noqa: PLW1509 - setsid + pdeathsig only
    assert proc.stdout is not None
    line = b""
    deadline = time.monotonic() + startup_timeout
    try:
        while not line.endswith(b"\n"):
            left = deadline - time.monotonic()
            r, _, _ = select.select([proc.stdout], [], [], max(0.0, left))
            if not r:
                raise FakeBusError(f"no PORT line within {startup_timeout:g} s: {' '.join(cmd)}")
            chunk = os.read(proc.stdout.fileno(), 256)
            if not chunk:
                raise FakeBusError(f"fake bus exited (code {proc.wait()}) before printing its port")
            line += chunk
        text = line.decode().strip()
        if not text.startswith("PORT "):
            raise FakeBusError(f"unexpected first line from the fake bus: {text!r}")
    except BaseException:
        FakeBusProcess("", proc).stop()
        raise
    return FakeBusProcess(text[5:], proc)


@contextmanager
def fakebus_for(puppet: Puppet, servos: int | None = None, **opts: Any) -> Iterator[Any]:
    """Run the fake bus for ``puppet`` (a ``hw.fakebus.launcher.FakeBusProcess``: ``.port``);
    ``opts`` are ``python -m hw.fakebus`` flags as ``running_fakebus`` takes them (they override
    the generated config)."""
    with tempfile.TemporaryDirectory(prefix="fakebus-") as d:
        cfg = Path(d) / "fakebus.toml"
        cfg.write_text(fakebus_toml(puppet, servos))
        fb = _start(servos or len(puppet.ids), config=str(cfg), **opts)
        try:
            yield fb
        finally:
            fb.stop()
