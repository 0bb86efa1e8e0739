"""``puppet launch FILE --set KEY=VALUE``: change a launch file's values from the command line.

Like ros2 launch arguments, without declaring them first: ``KEY`` is a dotted path into the
launch file (``services.replay.config.file``, ``launch.stop_timeout_s``,
``services.servo.enabled``), ``VALUE`` is read as a TOML value (``2``, ``1.5``, ``false``,
``"text"``, ``[1, 2]``) and, when it is not one, taken as a string (``build/take.mcap``).
``services.*.config.KEY`` sets ``KEY`` in every service whose config has that key (say every
``profile``).

A path the launch file cannot have is an error, in one line, naming what is known there: an
unknown table or service, a key that the ``[launch]``/``[bus]``/``[services.NAME]`` table or the
service type's config does not know. The values themselves are checked with the rest of the
file (:func:`services.supervisor.launch.parse_launch`). The overrides are appended to the
launch text as comments, so recordings' metadata shows what really ran.
"""

from __future__ import annotations

import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from services.runtime.config import ConfigError

Override = tuple[str, Any]


def parse_value(text: str) -> Any:
    """A TOML value, else the text itself (a string)."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_set(arg: str) -> Override:
    """``KEY=VALUE`` -> ``(KEY, value)``; raises :class:`ConfigError` for a malformed one."""
    key, sep, value = arg.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"--set {arg!r}: expected KEY=VALUE, e.g. services.replay.config.file=take.mcap")
    parts = key.split(".")
    if any(not p for p in parts):
        raise ConfigError(f"--set {key}: empty part in the dotted key")
    return key, parse_value(value.strip())


def _fields(cls: Any) -> tuple[str, ...]:
    return tuple(getattr(cls, "__struct_fields__", ()))


def _put(table: dict[str, Any], parts: list[str], value: Any, key: str) -> None:
    """Set ``table[p0][p1]... = value``, creating tables below the checked part."""
    above = key.split(".")[: -len(parts)]
    for i, p in enumerate(parts[:-1]):
        sub = table.setdefault(p, {})
        if not isinstance(sub, dict):
            raise ConfigError(f"--set {key}: {'.'.join(above + parts[: i + 1])} is a value, not a table")
        table = sub
    table[parts[-1]] = value


@dataclass(frozen=True)
class Tables:
    """The launch file's table structs, whose fields say which keys ``--set`` may name (given
    by :mod:`services.supervisor.launch`, which imports this module, not the other way round)."""

    launch: type
    bus: type
    curve: type
    service: type


def apply_overrides(doc: dict[str, Any], overrides: Sequence[Override], tables: Tables) -> None:
    """Apply ``--set`` overrides to a parsed launch file, in order; raises :class:`ConfigError`."""
    from services.registry import node_class

    for key, value in overrides:
        top, *rest = key.split(".")
        if top in ("launch", "bus"):
            cls = tables.launch if top == "launch" else tables.bus
            if not rest:
                raise ConfigError(f"--set {key}: name a key of [{top}] ({', '.join(_fields(cls))})")
            if rest[0] not in _fields(cls):
                raise ConfigError(f"--set {key}: [{top}] has no key {rest[0]!r} (known: {', '.join(_fields(cls))})")
            if top == "bus" and rest[0] == "curve" and len(rest) > 1 and rest[1] not in _fields(tables.curve):
                raise ConfigError(f"--set {key}: [bus.curve] has no key {rest[1]!r} "
                                  f"(known: {', '.join(_fields(tables.curve))})")
            _put(doc.setdefault(top, {}), rest, value, key)
            continue
        if top != "services":
            raise ConfigError(f"--set {key}: unknown table {top!r} (known: launch, bus, services)")
        services = doc.get("services")
        if not isinstance(services, dict) or not services:
            raise ConfigError(f"--set {key}: the launch file has no services")
        if len(rest) < 2:
            raise ConfigError(f"--set {key}: expected services.NAME.KEY or services.NAME.config.KEY")
        name, field, *sub = rest
        if name != "*" and name not in services:
            raise ConfigError(f"--set {key}: no service {name!r} in the launch file "
                              f"(services: {', '.join(services)})")
        if field not in _fields(tables.service):
            raise ConfigError(f"--set {key}: [services.{name}] has no key {field!r} "
                              f"(known: {', '.join(_fields(tables.service))})")
        if field != "config":
            if name == "*":
                raise ConfigError(f"--set {key}: '*' is only for config keys (services.*.config.KEY)")
            _put(services[name], [field, *sub], value, key)
            continue
        if not sub:
            raise ConfigError(f"--set {key}: name a config key (services.{name}.config.KEY)")
        targets = list(services) if name == "*" else [name]
        hit = []
        for n in targets:
            table = services[n]
            if not isinstance(table, dict) or not isinstance(table.get("type"), str):
                continue  # reported by the launch file's own checks
            try:
                known = _fields(node_class(table["type"]).Config)
            except (ValueError, ImportError):
                continue  # likewise
            if sub[0] in known:
                _put(table, ["config", *sub], value, key)
                hit.append(n)
            elif name != "*":
                raise ConfigError(f"--set {key}: a {table['type']} service has no config key {sub[0]!r} "
                                  f"(known: {', '.join(known) or 'none'})")
        if not hit:
            raise ConfigError(f"--set {key}: no service's config has a key {sub[0]!r}")


def describe(overrides: Sequence[Override]) -> str:
    """The overrides as TOML comment lines (appended to the launch text)."""
    import json

    lines = [f"# --set {k}={v if isinstance(v, str) else json.dumps(v, default=str)}" for k, v in overrides]
    return "\n# puppet launch overrides:\n" + "\n".join(lines) + "\n" if lines else ""
