"""``puppet``: one command line for the whole stack.

Each subcommand lives in its own module under ``services.cli`` exposing
``register(subparsers) -> None``; the module adds its parser(s) and sets ``func`` to a callable
taking the parsed arguments and returning an exit code.

One rule for errors (:func:`is_expected`): an expected error (a bad file, argument or device)
is one line on stderr, ``puppet CMD: error: ...``, and exit code 2; ``puppet -v CMD`` shows
its traceback. Anything else is a bug and keeps its traceback.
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
    except Exception as exc:  # the one top-level rule: see is_expected
        if args.verbose or not is_expected(exc):
            raise
        print(f"puppet {args.command}: error: {describe(exc)} (-v shows the traceback)", file=sys.stderr)
        return EXIT_ERROR


#: Exit code of a command that stopped on an expected error (a bad file, argument or device).
EXIT_ERROR = 2
#: Packages whose own exception types are user-facing errors with a message meant to be read.
_PROJECT_PACKAGES = ("protocol", "puppetry", "services", "hw")


def is_expected(exc: BaseException) -> bool:
    """Whether ``exc`` is a user's problem to be told in one line, not a bug to be traced.

    Expected: the project's own error types (any exception class defined in ``protocol``,
    ``puppetry``, ``services`` or ``hw``: RecordingError, ProfileError, ConfigError, ...),
    ``ValueError`` (what loaders and argument checks raise, UnicodeDecodeError included),
    ``OSError`` (a missing file, a busy port, a full disk) and ``MemoryError``. Anything else
    (a bug) keeps its traceback; ``-v`` shows the traceback of every error.
    """
    if isinstance(exc, (ValueError, OSError, MemoryError)):
        return True
    module = type(exc).__module__.split(".", 1)[0]
    return module in _PROJECT_PACKAGES


def describe(exc: BaseException) -> str:
    """One line for ``exc``."""
    if isinstance(exc, MemoryError):
        return "out of memory: the input is too large for this machine"
    if isinstance(exc, UnicodeDecodeError):
        return f"not UTF-8 text ({exc.reason} at byte {exc.start})"
    if isinstance(exc, OSError) and exc.strerror:
        where = f"{exc.filename}: " if exc.filename else ""
        return f"{where}{exc.strerror}"
    return " ".join(str(exc).split()) or type(exc).__name__


if __name__ == "__main__":
    sys.exit(main())
