"""Service configuration: launch-file tables validated into typed structs at load.

A service declares ``Config`` as a ``msgspec.Struct`` with ``forbid_unknown_fields=True``; a typo
in the launch file is then an error naming the key, before anything starts.
"""

from __future__ import annotations

import re
from typing import Any, TypeVar

import msgspec

C = TypeVar("C", bound=msgspec.Struct)


class ConfigError(ValueError):
    """A launch file or service configuration that cannot be used; the message says why."""


class CurveSpec(msgspec.Struct, forbid_unknown_fields=True):
    """Where a process finds its CurveZMQ keys (paths, never key material; see docs/network.md).

    Built by the launch loader from ``[bus] curve = {...}`` with every path made absolute, and
    passed to each service in its :class:`NodeSpec`; :meth:`services.runtime.bus.CurveKeys.load`
    reads the files. The scheme is one keypair per machine:

    - ``server_secret``: this machine's secret certificate (``puppet keys generate``). Every
      publisher on this machine that must be secured is a CURVE server with it.
    - ``authorized_dir``: public certificates (``*.key``) of the clients allowed to subscribe to
      this machine's secured publishers; this machine's own client key is always allowed.
    - ``client_secret``: the key subscribers on this machine present (default: ``server_secret``).
    - ``server_public``: public certificate of the publishers at the ``static_peers`` and
      ``connect`` endpoints (the other machine's stack key).
    - ``peer_public``: per-endpoint overrides of ``server_public`` (several other machines).
    - ``force``: secure loopback endpoints too (``[bus] force_curve``; tests).
    """

    server_secret: str = ""
    client_secret: str = ""
    authorized_dir: str = ""
    server_public: str = ""
    peer_public: dict[str, str] = {}
    force: bool = False


class NodeSpec(msgspec.Struct, forbid_unknown_fields=True):
    """Everything a service process needs to start: written by the supervisor or the CLI."""

    name: str
    type: str
    run_dir: str
    config: dict[str, Any] = {}
    transport: str = "ipc"
    host: str = "127.0.0.1"
    port: int = 0
    static_peers: list[str] = []
    expect_subscribers: dict[str, int] = {}
    #: Services (bus names) that must be connected before the first frame (see runtime.bus).
    expect_subscriber_names: list[str] = []
    wait_subscribers_s: float = 5.0
    heartbeat_s: float = 1.0
    log_level: str = "info"
    launch_text: str = ""
    supervisor_pid: int = 0
    curve: CurveSpec | None = None  # None: plain ZeroMQ (loopback only)
    #: Niceness increment the process applies to itself before it starts (launch ``nice``).
    nice: int = 0


_FIELD = re.compile(r"`\$(?:\.(\w+))?")


def validate_config(service: str, cls: type[C], table: dict[str, Any] | None) -> C:
    """Convert a launch-file table into ``cls``; :class:`ConfigError` names the bad key."""
    try:
        return msgspec.convert(table or {}, cls, strict=False)
    except msgspec.ValidationError as exc:
        msg = str(exc)
        m = re.search(r"unknown field `([^`]+)`", msg)
        if m:
            known = ", ".join(cls.__struct_fields__)
            raise ConfigError(
                f"service {service!r}: unknown config key {m.group(1)!r} (known keys: {known})"
            ) from None
        raise ConfigError(f"service {service!r}: bad config: {msg}") from None
