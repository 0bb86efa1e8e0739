"""Start and stop the fake bus as a subprocess, for tests and other code.

    with running_fakebus(servos=12, simulate_wire=True, fault_absent=[3]) as fb:
        port = PortHandler(fb.port)
        ...

Keyword options map onto the command-line flags of ``python -m hw.fakebus`` (``_`` -> ``-``):
``True`` adds a bare flag, ``False``/``None`` leaves it out, a list/tuple repeats the flag once
per item, a dict repeats it with ``KEY=VALUE`` items (``fault_overheat={3: 0.5}``), anything else
is passed as its ``str``. See ``python -m hw.fakebus --help`` for every option.
"""

from __future__ import annotations

import os
import selectors
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

_REPO = Path(__file__).resolve().parents[2]


class FakeBusError(RuntimeError):
    """The fake bus did not start."""


@dataclass
class FakeBusProcess:
    """A running fake bus: ``port`` is the pty path to open, ``proc`` the subprocess."""

    port: str
    proc: subprocess.Popen[bytes]

    def stop(self, timeout: float = 5.0) -> int:
        """SIGTERM, wait (SIGKILL after ``timeout`` s); returns the exit code. Idempotent."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        return int(self.proc.returncode)


def fakebus_argv(servos: int = 12, **opts: Any) -> list[str]:
    """The command line for these options (without the interpreter)."""
    argv = ["--servos", str(servos)]
    for key, value in opts.items():
        flag = "--" + key.replace("_", "-")
        if value is None or value is False:
            continue
        if value is True:
            argv.append(flag)
        elif isinstance(value, Mapping):
            for k, v in value.items():
                argv += [flag, f"{k}={v}"]
        elif isinstance(value, (list, tuple)):
            for v in value:
                argv += [flag, str(v)]
        else:
            argv += [flag, str(value)]
    return argv


def start_fakebus(servos: int = 12, *, startup_timeout: float = 10.0, **opts: Any) -> FakeBusProcess:
    """Start ``python -m hw.fakebus`` and wait (bounded) for its ``PORT`` line."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(_REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    cmd = [sys.executable, "-m", "hw.fakebus", *fakebus_argv(servos, **opts)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, env=env)
    assert proc.stdout is not None
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + startup_timeout
    line = b""
    try:
        while not line.endswith(b"\n"):
            left = deadline - time.monotonic()
            if left <= 0 or not sel.select(left):
                raise FakeBusError(f"no PORT line within {startup_timeout:g} s: {' '.join(cmd)}")
            chunk = os.read(proc.stdout.fileno(), 256)
            if not chunk:
                raise FakeBusError(f"fake bus exited (code {proc.wait()}) before printing its port")
            line += chunk
    except BaseException:
        FakeBusProcess("", proc).stop()
        raise
    finally:
        sel.close()
    text = line.decode().strip()
    if not text.startswith("PORT "):
        FakeBusProcess("", proc).stop()
        raise FakeBusError(f"unexpected first line from the fake bus: {text!r}")
    return FakeBusProcess(text[5:], proc)


@contextmanager
def running_fakebus(servos: int = 12, **opts: Any) -> Iterator[FakeBusProcess]:
    """Context manager: a fake bus with IDs 1..``servos`` for the duration of the block."""
    fb = start_fakebus(servos, **opts)
    try:
        yield fb
    finally:
        fb.stop()
