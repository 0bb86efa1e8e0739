"""``puppet keys generate | list``: CurveZMQ keypairs for stacks spread over several machines.

One keypair per machine (docs/network.md): ``NAME.key`` is the public certificate (copy it to
the other machines' ``authorized/`` directories), ``NAME.key_secret`` the secret one (mode 0600;
it never leaves the machine). Files are ZeroMQ certificates written by
``zmq.auth.create_certificates``, so any ZeroMQ tool reads them.

The default directory is ``$PUPPET_KEYS_DIR`` or ``~/.config/creature-puppetry/keys``: outside
the repository, so a secret cannot be committed by accident. The keys themselves are
:mod:`services.runtime.keys`; this module parses the arguments and prints.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from services.runtime.keys import (
    AUTHORIZED,
    KEYS_DIR_ENV,
    KeysError,
    default_key_name,
    default_keys_dir,
    generate_keypair,
    list_keys,
)


def cmd_generate(args: argparse.Namespace) -> int:
    directory = Path(args.dir) if args.dir else default_keys_dir()
    name = args.name or default_key_name()
    try:
        kp = generate_keypair(directory, name, force=args.force)
    except (KeysError, OSError) as exc:
        print(f"puppet keys: {exc}", file=sys.stderr)
        return 1
    print(f"public key  {kp.public_key}")
    print(f"public      {kp.public_file}  (copy to the other machines' {AUTHORIZED}/ directories)")
    print(f"secret      {kp.secret_file}  (mode 0600; never copy it)")
    print(
        "launch file: [bus] curve = { server_secret = "
        f'"{kp.secret_file}", authorized_dir = "{directory / AUTHORIZED}" }}'
    )
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    directory = Path(args.dir) if args.dir else default_keys_dir()
    try:
        keys = list_keys(directory)
    except KeysError as exc:
        print(f"puppet keys: {exc}", file=sys.stderr)
        return 1
    print(f"keys in {directory}:")
    if not keys:
        print("  (none)")
    bad = 0
    for k in keys:
        kind = "keypair" if k.has_secret else ("authorized client" if k.where else "public")
        note = ""
        if not k.secret_ok:
            note = f"  SECRET READABLE BY OTHERS (mode {k.mode:04o}): chmod 600 {k.path}"
            bad += 1
        shown = f"{k.where}/{k.name}" if k.where else k.name
        print(f"  {shown:<28} {kind:<18} {k.public_key}{note}")
    return 1 if bad else 0


def register(subparsers: Any) -> None:
    """Add ``puppet keys`` to the ``puppet`` command line."""
    parser = subparsers.add_parser(
        "keys",
        help="CurveZMQ keypairs for stacks on several machines",
        description="Generate and list the CurveZMQ keys that secure non-loopback bus endpoints "
        "(docs/network.md).",
    )
    sub = parser.add_subparsers(dest="keys_command", metavar="ACTION")
    gen = sub.add_parser("generate", help="write a new keypair (NAME.key, NAME.key_secret)")
    gen.add_argument("--dir", metavar="DIR", help=f"key directory (default: ${KEYS_DIR_ENV} or ~/.config/creature-puppetry/keys)")
    gen.add_argument("--name", metavar="NAME", help="key name (default: this machine's host name)")
    gen.add_argument("--force", action="store_true", help="replace an existing keypair of that name")
    gen.set_defaults(func=cmd_generate)
    lst = sub.add_parser("list", help="show the keys in the key directory and who is authorized")
    lst.add_argument("--dir", metavar="DIR", help="key directory (default as for generate)")
    lst.set_defaults(func=cmd_list)
    parser.set_defaults(func=lambda _args: (parser.print_help(), 2)[1])
