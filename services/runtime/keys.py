"""CurveZMQ keypairs for stacks spread over several machines (``puppet keys``, docs/network.md).

One keypair per machine: ``NAME.key`` is the public certificate (copy it to the other machines'
``authorized/`` directories), ``NAME.key_secret`` the secret one (mode 0600; it never leaves the
machine). Files are ZeroMQ certificates written by ``zmq.auth.create_certificates``, so any
ZeroMQ tool reads them; :class:`services.runtime.bus.CurveKeys` loads them.

The default directory is ``$PUPPET_KEYS_DIR`` or ``~/.config/creature-puppetry/keys``: outside
the repository, so a secret cannot be committed by accident.
"""

from __future__ import annotations

import os
import re
import socket
import stat
from dataclasses import dataclass
from pathlib import Path

#: Environment variable overriding the default key directory.
KEYS_DIR_ENV = "PUPPET_KEYS_DIR"
#: Subdirectory holding the public certificates of clients this machine admits.
AUTHORIZED = "authorized"

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class KeysError(RuntimeError):
    """A key operation that cannot be done (the message says why)."""


@dataclass(frozen=True)
class KeyPair:
    """Paths and public key of a generated keypair."""

    name: str
    public_file: Path
    secret_file: Path
    public_key: str  # z85


@dataclass(frozen=True)
class KeyInfo:
    """One certificate found by :func:`list_keys`."""

    name: str
    path: Path
    public_key: str  # z85
    has_secret: bool
    mode: int  # permission bits of the file
    where: str  # "" for the key directory itself, "authorized" for admitted clients

    @property
    def secret_ok(self) -> bool:
        """A secret file must be readable by its owner only (the launch loader refuses others)."""
        return not self.has_secret or not (self.mode & 0o077)


def default_keys_dir() -> Path:
    """``$PUPPET_KEYS_DIR`` or ``~/.config/creature-puppetry/keys``."""
    env = os.environ.get(KEYS_DIR_ENV)
    return Path(env).expanduser() if env else Path.home() / ".config" / "creature-puppetry" / "keys"


def default_key_name() -> str:
    """This machine's host name, reduced to the characters key names allow."""
    name = re.sub(r"[^A-Za-z0-9_.-]", "-", socket.gethostname().split(".")[0]).strip("-.")
    return name[:64] if name and _NAME.match(name[:64]) else "stack"


def generate_keypair(directory: Path, name: str, *, force: bool = False) -> KeyPair:
    """Write ``directory/NAME.key`` (0644) and ``directory/NAME.key_secret`` (0600).

    Creates ``directory`` (0700) and its ``authorized/`` subdirectory if missing. Existing files
    of that name are kept unless ``force`` (then removed first, so the new secret never goes
    through a link someone left in their place).
    """
    import zmq.auth

    if not _NAME.match(name):
        raise KeysError(
            f"key name {name!r} is not valid (letters, digits, '_', '.', '-'; at most 64 characters)"
        )
    directory = directory.expanduser()
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    (directory / AUTHORIZED).mkdir(mode=0o700, exist_ok=True)
    public = directory / f"{name}.key"
    secret = directory / f"{name}.key_secret"
    existing = [p for p in (public, secret) if p.exists() or p.is_symlink()]
    if existing and not force:
        raise KeysError(
            f"{existing[0]} already exists: a new key would lock out every machine that "
            "trusts the old one (pass --force to replace it)"
        )
    for p in existing:
        p.unlink()
    # umask 077 while writing: create_certificates opens with the process umask, and the secret
    # must not be readable by others even for the moment before the chmod below.
    old_umask = os.umask(0o077)
    try:
        pub_path, sec_path = zmq.auth.create_certificates(directory, name)
    finally:
        os.umask(old_umask)
    os.chmod(sec_path, 0o600)
    os.chmod(pub_path, 0o644)
    public_key, _ = zmq.auth.load_certificate(pub_path)
    return KeyPair(name, Path(pub_path), Path(sec_path), public_key.decode())


def list_keys(directory: Path) -> list[KeyInfo]:
    """Certificates in ``directory`` and its ``authorized/`` subdirectory, sorted by name.

    A keypair shows once (its secret file); a lone public certificate shows as such.
    """
    import zmq.auth

    directory = directory.expanduser()
    if not directory.is_dir():
        raise KeysError(f"no key directory {directory} (create keys with `puppet keys generate`)")
    out: list[KeyInfo] = []
    for where, d in (("", directory), (AUTHORIZED, directory / AUTHORIZED)):
        if not d.is_dir():
            continue
        for path in sorted(d.iterdir()):
            if path.suffix not in (".key", ".key_secret") or not path.is_file():
                continue
            if path.suffix == ".key" and path.with_suffix(".key_secret").is_file():
                continue  # shown with its secret
            try:
                public_key, secret_key = zmq.auth.load_certificate(path)
            except (OSError, ValueError):
                continue
            out.append(
                KeyInfo(
                    name=path.stem,
                    path=path,
                    public_key=public_key.decode(),
                    has_secret=secret_key is not None,
                    mode=stat.S_IMODE(path.stat().st_mode),
                    where=where,
                )
            )
    return out
