"""``puppet launch FILE``: run a launch file in the foreground with a live status table.

The supervisor package runs it (:mod:`services.supervisor.foreground`, also
``python -m services.supervisor``); this module adds the command to ``puppet``.
"""

from __future__ import annotations

from typing import Any

from services.supervisor.foreground import add_arguments, run


def register(subparsers: Any) -> None:
    """Add ``puppet launch`` to the ``puppet`` command line."""
    parser = subparsers.add_parser(
        "launch",
        help="run a launch file: start, watch, restart and stop its services",
        description="Run a launch file in the foreground; Ctrl-C stops every service.",
    )
    add_arguments(parser)
    parser.set_defaults(func=run)
