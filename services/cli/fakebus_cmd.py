"""``puppet fakebus``: emulate X-series Dynamixel servos behind a pty, for users without hardware.

Prints ``PORT /dev/pts/N`` and serves until Ctrl-C / SIGTERM; point the servo service (or any
dynamixel-sdk program) at that port. Options: ``puppet fakebus --help`` and hw/fakebus/config.py.
"""

from __future__ import annotations

import argparse
import sys

from hw.fakebus.cli import add_arguments, config_from_args, run
from hw.fakebus.config import FakeBusConfigError


def _cmd(args: argparse.Namespace) -> int:
    try:
        cfg = config_from_args(args)
    except (FakeBusConfigError, ValueError, OSError) as exc:
        print(f"puppet fakebus: {exc}", file=sys.stderr)
        return 2
    return run(cfg)


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``puppet fakebus``."""
    p = subparsers.add_parser("fakebus", help="emulate Dynamixel X-series servos on a pty",
                              description=__doc__.split("\n\n")[0])
    add_arguments(p)
    p.set_defaults(func=_cmd)
