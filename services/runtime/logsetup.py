"""Logging that names the service, and a bridge that forwards warnings to ``sys.log``."""

from __future__ import annotations

import contextlib
import logging
import sys
from collections import deque


class BusLogHandler(logging.Handler):
    """Keeps recent warning-or-worse records for the runtime to publish as ``Log`` frames.

    Bounded, so a log storm cannot eat memory; the loop drains it.
    """

    def __init__(self, maxlen: int = 100) -> None:
        super().__init__(level=logging.WARNING)
        self.pending: deque[tuple[str, str]] = deque(maxlen=maxlen)

    def emit(self, record: logging.LogRecord) -> None:
        with contextlib.suppress(Exception):  # logging must never raise into the loop
            self.pending.append((record.levelname.lower(), record.getMessage()))


def setup_logging(service: str, level: str = "info") -> BusLogHandler:
    """Configure root logging to stderr with the service name; return the bus bridge handler."""
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    stream = logging.StreamHandler(sys.stderr)
    stream.setFormatter(
        logging.Formatter(f"%(asctime)s %(levelname)s [{service}] %(name)s: %(message)s")
    )
    root.addHandler(stream)
    bridge = BusLogHandler()
    root.addHandler(bridge)
    root.setLevel(getattr(logging, level.upper(), logging.INFO))
    return bridge
