"""``puppet``: one command line for the whole stack.

Each subcommand lives in its own module under ``services.cli`` exposing
``register(subparsers) -> None``; the module adds its parser(s) and sets ``func`` to a callable
taking the parsed arguments and returning an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

#: Modules that register subcommands, in help order.
COMMAND_MODULES: tuple[str, ...] = (
    "services.cli.launch_cmd",
    "services.cli.record_cmd",
    "services.cli.topic_cmd",
    "services.cli.import_cmd",
    "services.cli.creature_cmd",
    "services.cli.synth_cmd",
    "services.cli.rest_cmd",
    "services.cli.design_cmd",
    "services.cli.capture_cmd",
    "services.cli.servo_cmd",
    "services.cli.fakebus_cmd",
    "services.cli.render_cmd",
    "services.cli.keys_cmd",
)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser with every registered subcommand."""
    parser = argparse.ArgumentParser(
        prog="puppet",
        description="Creature puppetry: drive non-human characters with a human body.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``puppet`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from services.runtime.paths import UnsafeRunDir

    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except UnsafeRunDir as exc:  # a run dir another local user could write to: one line, refused
        print(f"puppet: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
