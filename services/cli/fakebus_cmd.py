"""``puppet fakebus``: emulate X-series Dynamixel servos behind a pty, for users without hardware.

Prints ``PORT /dev/pts/N`` and serves until Ctrl-C / SIGTERM; point the servo service (or any
dynamixel-sdk program) at that port. Options: ``puppet fakebus --help`` and hw/fakebus/config.py.
"""

from __future__ import annotations

import argparse

from hw.fakebus.cli import add_arguments, run_args


def _cmd(args: argparse.Namespace) -> int:
    return run_args(args, "puppet fakebus")


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``puppet fakebus``."""
    p = subparsers.add_parser("fakebus", help="emulate Dynamixel X-series servos on a pty",
                              description=__doc__.split("\n\n")[0])
    add_arguments(p)
    p.set_defaults(func=_cmd)
