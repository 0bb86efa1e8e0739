"""Opening a serial device exclusively, and naming whoever holds it.

The Dynamixel SDK opens its port with plain ``serial.Serial``: a second process can open the
same adapter and both then corrupt each other's transactions (two masters on one half-duplex
bus). We take an ``flock`` on the device (every process using this adapter respects it) and set
``TIOCEXCL`` on the tty (the kernel then refuses further ``open()`` by other, unprivileged
programs, including ones that never heard of the lock; root bypasses it).
"""

from __future__ import annotations

import fcntl
import os
import termios
from pathlib import Path


class PortBusyError(RuntimeError):
    """The serial port is held by another process; the message names it when it is known."""


def lock_holder(device: str) -> str | None:
    """``"pid 1234 (python -m services.node ...)"`` holding an flock on ``device``, if found."""
    try:
        st = os.stat(device)
        text = Path("/proc/locks").read_text()
    except OSError:
        return None
    for line in text.splitlines():
        parts = line.split()
        # "1: FLOCK  ADVISORY  WRITE 1234 00:19:7 0 EOF" (a blocked waiter adds "->").
        if "->" in parts or len(parts) < 6 or parts[1] != "FLOCK":
            continue
        try:
            pid = int(parts[4])
            major, minor, inode = parts[5].split(":")
        except ValueError:
            continue
        if int(inode) == st.st_ino and os.makedev(int(major, 16), int(minor, 16)) == st.st_dev:
            if pid == os.getpid():
                continue
            return f"pid {pid} ({_cmdline(pid)})"
    return None


def _cmdline(pid: int) -> str:
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return "?"
    return " ".join(p.decode(errors="replace") for p in raw.split(b"\0") if p)[:200] or "?"


def lock_fd(fd: int, device: str) -> None:
    """Take an exclusive, non-blocking flock on ``fd`` and set TIOCEXCL;
    :class:`PortBusyError` if another process holds the lock."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = lock_holder(device)
        who = f"held by {holder}" if holder else "held by another process"
        raise PortBusyError(
            f"serial port {device} is in use ({who}); stop that process first "
            "(two masters on one Dynamixel bus corrupt each other's packets)"
        ) from None
    try:
        fcntl.ioctl(fd, termios.TIOCEXCL)
    except OSError:
        pass  # not a tty (a test double): the flock alone still guards this adapter's users


def unlock_fd(fd: int) -> None:
    """Undo :func:`lock_fd` (closing the fd does it too)."""
    try:
        fcntl.ioctl(fd, termios.TIOCNXCL)
    except OSError:
        pass
    try:
        fcntl.flock(fd, fcntl.LOCK_UN)
    except OSError:
        pass
