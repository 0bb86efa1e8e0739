"""Launch files: which services run, their config, order and restart policy.

A launch file is TOML with three tables (every key optional unless marked)::

    [launch]
    name = "demo"               # run dir name (services.runtime.paths.run_dir); default: file stem
    heartbeat_s = 1.0           # heartbeat period of every service
    heartbeat_timeout_s = 3.0   # no heartbeat for this long from a running service -> restart
    start_timeout_s = 10.0      # no first heartbeat this long after spawn -> failed start
    stop_timeout_s = 3.0        # SIGINT to the process group, SIGKILL after this long
    wait_subscribers_s = 5.0    # how long a publisher waits for its expected subscribers
    log_level = "info"          # debug | info | warning | error
    warm_standby = true         # one process kept imported and waiting: restarts skip the imports

    [bus]
    transport = "ipc"           # ipc | tcp
    host = "127.0.0.1"          # tcp bind address
    static_peers = []           # extra endpoints to subscribe to (other machines)
    force_curve = false         # secure loopback endpoints too (tests); needs curve
    [bus.curve]                 # CurveZMQ keys (docs/network.md); required for any endpoint
                                # that is not loopback. Paths are relative to this file.
    server_secret = "~/.config/creature-puppetry/keys/pc.key_secret"   # this machine's key
    authorized_dir = "~/.config/creature-puppetry/keys/authorized"     # who may subscribe
    client_secret = ""          # key presented to other publishers (default: server_secret)
    server_public = "~/.config/creature-puppetry/keys/authorized/pi.key"  # their publishers' key
    peer_public = {}            # endpoint -> public cert, when several machines have keys

    [services.NAME]
    type = "replay"             # required: a services.registry type name
    after = ["recorder"]        # start only once these have sent their first heartbeat
    restart = "on-failure"      # never | on-failure | always
    max_restarts = 5            # restarts allowed within restart_window_s; one more -> failed
    restart_window_s = 60.0
    backoff_initial_s = 0.1     # delay before the first restart; doubles per consecutive failure
    backoff_max_s = 5.0         # cap of that delay
    backoff_reset_s = 10.0      # running this long without trouble resets the backoff
    on_exit = "ignore"          # ignore | shutdown: stop the stack when this one ends for good
    critical = false            # true: if it fails for good, the whole stack stops
    enabled = true
    host = "0.0.0.0"            # bind this service's publisher on tcp://HOST:PORT (default: [bus])
    port = 5601                 # fixed tcp port (required when host is not loopback)
    connect = []                # extra publisher endpoints for this service (other machines)

    [services.NAME.config]      # the node's Config, validated against its Config struct
    file = "take1.mcap"

Everything that can be checked is checked by :func:`load_launch`, before any process starts:
unknown keys (named, with the table they are in), wrong types, unknown service types, node config
errors, unknown ``after`` names and dependency cycles all raise :class:`ConfigError`.

Relative paths inside service configs are passed through unchanged; services open them relative
to their working directory, which is the supervisor's working directory (children inherit it).
Run ``puppet launch`` from the directory the paths are written for (usually the repository
root); :attr:`LaunchFile.launch_dir` is available to tools that want the file's own directory.

Network security (docs/network.md): a service whose bind host is not loopback, and a static peer
or ``connect`` endpoint that is not loopback, need ``[bus] curve`` keys; without them the file is
refused here, naming the service and the endpoint.

A dependency on a disabled service is dropped (disabling a recorder must not force edits to every
``after`` list); the dependency cycle check still covers disabled services.
"""

from __future__ import annotations

import builtins
import logging
import re
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, cast

import msgspec
from msgspec import Meta

from services.registry import node_class
from services.runtime.bus import CurveKeys, is_loopback_endpoint, is_loopback_host
from services.runtime.config import ConfigError, CurveSpec, validate_config
from services.runtime.node import Declaration, Node

log = logging.getLogger("services.supervisor.launch")

RestartPolicy = Literal["never", "on-failure", "always"]
OnExit = Literal["ignore", "shutdown"]

_PosFloat = Annotated[float, Meta(gt=0)]
_NonNegFloat = Annotated[float, Meta(ge=0)]

#: Service and launch names become file names (peer files, sockets, specs, run dirs).
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class _LaunchTable(msgspec.Struct, forbid_unknown_fields=True):
    name: str | None = None
    heartbeat_s: _PosFloat = 1.0
    heartbeat_timeout_s: _PosFloat = 3.0
    start_timeout_s: _PosFloat = 10.0
    stop_timeout_s: _NonNegFloat = 3.0
    wait_subscribers_s: _NonNegFloat = 5.0
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    warm_standby: bool = True


class _CurveTable(msgspec.Struct, forbid_unknown_fields=True):
    server_secret: str = ""
    client_secret: str = ""
    authorized_dir: str = ""
    server_public: str = ""
    peer_public: dict[str, str] = {}


class _BusTable(msgspec.Struct, forbid_unknown_fields=True):
    transport: Literal["ipc", "tcp"] = "ipc"
    host: str = "127.0.0.1"
    static_peers: list[str] = []
    curve: _CurveTable | None = None
    force_curve: bool = False


class _ServiceTable(msgspec.Struct, forbid_unknown_fields=True):
    type: str
    after: list[str] = []
    restart: RestartPolicy = "on-failure"
    max_restarts: Annotated[int, Meta(ge=0)] = 5
    restart_window_s: _PosFloat = 60.0
    backoff_initial_s: _NonNegFloat = 0.1
    backoff_max_s: _NonNegFloat = 5.0
    backoff_reset_s: _PosFloat = 10.0
    on_exit: OnExit = "ignore"
    critical: bool = False
    enabled: bool = True
    host: str | None = None
    port: Annotated[int, Meta(ge=0, le=65535)] = 0
    connect: list[str] = []
    stall_timeout_s: _NonNegFloat = 5.0
    #: How much nicer than the supervisor the process runs (``nice -n``: 1..19 lower its CPU
    #: priority; a negative value raises it and needs root or CAP_SYS_NICE, else the service
    #: warns and keeps the supervisor's). On a loaded 2-core machine the servo keeps its rate
    #: when the services that can wait (recorder, stage) run nicer.
    nice: Annotated[int, Meta(ge=-20, le=19)] = 0
    config: dict[str, Any] = {}


@dataclass(frozen=True)
class ServiceDef:
    """One validated ``[services.NAME]`` table."""

    name: str
    type: str
    after: tuple[str, ...]  # enabled dependencies only
    restart: RestartPolicy
    max_restarts: int
    restart_window_s: float
    backoff_initial_s: float
    backoff_max_s: float
    backoff_reset_s: float
    on_exit: OnExit
    critical: bool
    enabled: bool
    config: dict[str, Any]  # the raw table, passed to the process in its NodeSpec
    node_class: builtins.type[Node]  # (the ``type`` field shadows the builtin in this body)
    declaration: Declaration
    host: str | None = None  # own bind address (tcp); None: the [bus] settings
    port: int = 0  # own tcp port; 0: any free port
    connect: tuple[str, ...] = ()  # publisher endpoints on top of [bus] static_peers
    #: Alive but no output for this long while valid inputs arrive: *stalled* (0: never);
    #: shown, and handled as a failure (restarted unless ``restart = "never"``).
    stall_timeout_s: float = 5.0
    #: Niceness increment the service process applies to itself at start (see the table).
    nice: int = 0


@dataclass(frozen=True)
class LaunchFile:
    """A validated launch file."""

    path: Path
    text: str
    name: str
    heartbeat_s: float
    heartbeat_timeout_s: float
    start_timeout_s: float
    stop_timeout_s: float
    wait_subscribers_s: float
    log_level: str
    transport: str
    host: str
    static_peers: tuple[str, ...]
    services: dict[str, ServiceDef]  # every service, in file order
    order: tuple[str, ...]  # enabled services in start order (dependencies first)
    curve: CurveSpec | None = None  # CurveZMQ key paths (absolute), or None: plain loopback only
    warm_standby: bool = True  # keep one pre-imported process for the next restart

    @property
    def launch_dir(self) -> Path:
        """The directory holding the launch file."""
        return self.path.parent

    def enabled(self) -> list[ServiceDef]:
        """Enabled services in start order."""
        return [self.services[n] for n in self.order]

    def bind_of(self, name: str) -> tuple[str, str, int]:
        """(transport, host, port) the publisher of service ``name`` binds.

        A service with its own ``host`` or ``port`` binds tcp (an ipc socket has neither);
        the others use the ``[bus]`` settings.
        """
        svc = self.services[name]
        if svc.host is None and not svc.port:
            return self.transport, self.host, 0
        return "tcp", svc.host if svc.host is not None else self.host, svc.port

    def peers_of(self, name: str) -> list[str]:
        """Static publisher endpoints service ``name`` subscribes to: [bus] then its own."""
        out = list(self.static_peers)
        out.extend(ep for ep in self.services[name].connect if ep not in out)
        return out


_CURVE_HINT = (
    'add [bus] curve = { server_secret = "...", authorized_dir = "..." } '
    "(keys from `puppet keys generate`; see docs/network.md)"
)


def _curve_spec(bt: _BusTable, launch_dir: Path) -> CurveSpec | None:
    """The [bus] curve table with its paths made absolute (relative to the launch file)."""
    if bt.curve is None:
        if bt.force_curve:
            raise ConfigError(f"[bus]: force_curve needs curve keys: {_CURVE_HINT}")
        return None
    c = bt.curve

    def resolve(path: str) -> str:
        if not path:
            return ""
        return str((launch_dir / Path(path).expanduser()).absolute())

    return CurveSpec(
        server_secret=resolve(c.server_secret),
        client_secret=resolve(c.client_secret),
        authorized_dir=resolve(c.authorized_dir),
        server_public=resolve(c.server_public),
        peer_public={ep: resolve(path) for ep, path in c.peer_public.items()},
        force=bt.force_curve,
    )


def _check_network(launch: LaunchFile, keys: CurveKeys | None) -> None:
    """Refuse endpoints reachable from other machines unless CurveZMQ keys cover them."""
    if keys is not None and keys.force and keys.server_secret is None:
        raise ConfigError("[bus]: force_curve secures every publisher: set curve.server_secret")
    ports: dict[int, str] = {}
    all_peers: set[str] = set(launch.static_peers)
    for svc in launch.enabled():
        where = f"[services.{svc.name}]" if svc.host is not None else "[bus]"
        transport, host, port = launch.bind_of(svc.name)
        if not is_loopback_host(host):
            if keys is None or keys.server_secret is None:
                raise ConfigError(
                    f"{where}: host {host!r} (service {svc.name!r}) is not loopback: an endpoint "
                    f"reachable from other machines requires CurveZMQ: {_CURVE_HINT}"
                )
            if transport == "tcp" and not port:
                raise ConfigError(
                    f"[services.{svc.name}]: host {host!r} is not loopback: give it a fixed port "
                    "so the other machines can list tcp://THIS-MACHINE:PORT as a static peer"
                )
        if port:
            if port in ports:
                raise ConfigError(
                    f"[services.{svc.name}]: port {port} is already used by service {ports[port]!r}"
                )
            ports[port] = svc.name
        for ep in launch.peers_of(svc.name):
            all_peers.add(ep)
            place = "[bus] static_peers" if ep in launch.static_peers else f"[services.{svc.name}] connect"
            secure = keys.needs_curve(ep) if keys is not None else not is_loopback_endpoint(ep)
            if not secure:
                continue
            if keys is None or keys.client_secret is None:
                raise ConfigError(
                    f"{place}: {ep!r} is not loopback: subscribing to another machine requires "
                    f"CurveZMQ (or anyone on the network could inject frames): {_CURVE_HINT}"
                )
            if keys.server_key_for(ep) is None:
                raise ConfigError(
                    f"{place}: {ep!r} needs the publisher's public key: set [bus] "
                    "curve.server_public (or curve.peer_public for this endpoint)"
                )
    if keys is not None:
        for ep in keys.peer_keys:
            if ep not in all_peers:
                raise ConfigError(
                    f"[bus] curve.peer_public: {ep!r} is neither a static peer nor a service's "
                    "connect endpoint"
                )


def _convert(table: Any, cls: type[msgspec.Struct], where: str) -> Any:
    """``msgspec.convert`` with errors rewritten to name the key and the table."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where} must be a table")
    try:
        return msgspec.convert(table, cls, strict=True)
    except msgspec.ValidationError as exc:
        msg = str(exc)
        m = re.search(r"unknown field `([^`]+)`", msg)
        if m:
            known = ", ".join(cls.__struct_fields__)
            raise ConfigError(
                f"unknown key {m.group(1)!r} in {where} (known keys: {known})"
            ) from None
        m = re.search(r"missing required field `([^`]+)`", msg)
        if m:
            raise ConfigError(f"{where}: missing required key {m.group(1)!r}") from None
        # "Expected `float`, got `str` - at `$.stop_timeout_s`" -> name the key plainly.
        msg = re.sub(r" - at `\$\.?([^`]*)`", lambda k: f" (key {k.group(1)!r})", msg)
        raise ConfigError(f"{where}: {msg}") from None


def _check_name(name: str, what: str) -> None:
    if not _NAME.match(name):
        raise ConfigError(
            f"{what} {name!r} is not a valid name (letters, digits, '_', '.', '-'; "
            "starting with a letter or digit; at most 64 characters)"
        )


def _find_cycle(graph: dict[str, list[str]]) -> list[str] | None:
    """A dependency cycle in ``graph`` (name -> names it comes after), or None."""
    white, grey, black = 0, 1, 2
    color = dict.fromkeys(graph, white)
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        color[n] = grey
        stack.append(n)
        for d in graph[n]:
            if color[d] == grey:
                return stack[stack.index(d) :] + [d]
            if color[d] == white:
                found = visit(d)
                if found:
                    return found
        stack.pop()
        color[n] = black
        return None

    for n in graph:
        if color[n] == white:
            found = visit(n)
            if found:
                return found
    return None


def start_order(services: dict[str, ServiceDef]) -> tuple[str, ...]:
    """Enabled services, dependencies first; ties keep file order (so the file reads as run)."""
    pending = [s.name for s in services.values() if s.enabled]
    done: list[str] = []
    placed: set[str] = set()
    while pending:
        for n in pending:
            if all(d in placed for d in services[n].after):
                done.append(n)
                placed.add(n)
                pending.remove(n)
                break
        else:  # unreachable after the cycle check; guards against an endless loop anyway
            raise ConfigError(f"dependency cycle among {', '.join(pending)}")
    return tuple(done)


def parse_launch(text: str, path: Path, overrides: Sequence[tuple[str, Any]] = ()) -> LaunchFile:
    """Validate launch-file ``text`` (read from ``path``), with ``--set`` ``overrides``
    (:mod:`services.supervisor.overrides`) applied first; raises :class:`ConfigError`."""
    where_file = str(path)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where_file}: not valid TOML: {exc}") from None
    if overrides:
        from services.supervisor.overrides import Tables, apply_overrides, describe

        apply_overrides(doc, overrides, Tables(_LaunchTable, _BusTable, _CurveTable, _ServiceTable))
        text += describe(overrides)
    for key in doc:
        if key not in ("launch", "bus", "services"):
            raise ConfigError(
                f"unknown key {key!r} at the top level of {where_file} "
                "(known tables: launch, bus, services)"
            )
    lt: _LaunchTable = _convert(doc.get("launch", {}), _LaunchTable, "[launch]")
    bt: _BusTable = _convert(doc.get("bus", {}), _BusTable, "[bus]")
    name = lt.name if lt.name is not None else path.stem
    _check_name(name, "launch name")
    if lt.heartbeat_timeout_s <= lt.heartbeat_s:
        raise ConfigError(
            f"[launch]: heartbeat_timeout_s ({lt.heartbeat_timeout_s}) must exceed "
            f"heartbeat_s ({lt.heartbeat_s})"
        )
    # A publisher waits for its subscribers before its first heartbeat, so a start timeout
    # shorter than that wait would kill services that are starting exactly as designed.
    if lt.start_timeout_s <= lt.wait_subscribers_s:
        raise ConfigError(
            f"[launch]: start_timeout_s ({lt.start_timeout_s}) must exceed "
            f"wait_subscribers_s ({lt.wait_subscribers_s})"
        )

    raw_services = doc.get("services", {})
    if not isinstance(raw_services, dict) or not raw_services:
        raise ConfigError(f"{where_file}: no [services.NAME] tables")
    tables: dict[str, _ServiceTable] = {}
    for sname, table in raw_services.items():
        where = f"[services.{sname}]"
        _check_name(sname, "service name")
        tables[sname] = _convert(table, _ServiceTable, where)

    for sname, st in tables.items():
        for dep in st.after:
            if dep not in tables:
                raise ConfigError(
                    f"[services.{sname}]: after names unknown service {dep!r} "
                    f"(services: {', '.join(tables)})"
                )
        if len(set(st.after)) != len(st.after):
            raise ConfigError(f"[services.{sname}]: after lists a service twice")
    cycle = _find_cycle({n: list(t.after) for n, t in tables.items()})
    if cycle:
        raise ConfigError(f"dependency cycle: {' -> '.join(cycle)}")

    services: dict[str, ServiceDef] = {}
    for sname, st in tables.items():
        where = f"[services.{sname}]"
        try:
            cls = cast(type[Node], node_class(st.type))
        except ValueError as exc:
            raise ConfigError(f"{where}: {exc}") from None
        except ImportError as exc:
            raise ConfigError(f"{where}: cannot load service type {st.type!r}: {exc}") from None
        config = validate_config(sname, cls.Config, st.config)
        try:
            decl = cls.declare(config)
        except Exception as exc:  # noqa: BLE001 - any declare() error is a config problem here
            raise ConfigError(f"{where}: invalid config: {exc}") from None
        if st.backoff_max_s < st.backoff_initial_s:
            raise ConfigError(f"{where}: backoff_max_s is below backoff_initial_s")
        after = tuple(d for d in st.after if tables[d].enabled)
        for d in st.after:
            if not tables[d].enabled:
                log.info("%s: dependency %s is disabled; not waiting for it", sname, d)
        if st.host is not None and not st.host.strip():
            raise ConfigError(f"{where}: host is empty (use \"127.0.0.1\" for this machine only)")
        services[sname] = ServiceDef(
            name=sname,
            type=st.type,
            after=after,
            restart=st.restart,
            max_restarts=st.max_restarts,
            restart_window_s=st.restart_window_s,
            backoff_initial_s=st.backoff_initial_s,
            backoff_max_s=st.backoff_max_s,
            backoff_reset_s=st.backoff_reset_s,
            on_exit=st.on_exit,
            critical=st.critical,
            enabled=st.enabled,
            config=dict(st.config),
            node_class=cls,
            declaration=decl,
            host=st.host,
            port=st.port,
            connect=tuple(st.connect),
            stall_timeout_s=st.stall_timeout_s,
            nice=st.nice,
        )
    order = start_order(services)
    if not order:
        raise ConfigError(f"{where_file}: every service is disabled")
    curve = _curve_spec(bt, path.parent)
    try:
        keys = CurveKeys.load(curve) if curve is not None else None
    except ConfigError as exc:
        raise ConfigError(f"[bus] {exc}") from None
    launch = LaunchFile(
        path=path,
        text=text,
        name=name,
        heartbeat_s=lt.heartbeat_s,
        heartbeat_timeout_s=lt.heartbeat_timeout_s,
        start_timeout_s=lt.start_timeout_s,
        stop_timeout_s=lt.stop_timeout_s,
        wait_subscribers_s=lt.wait_subscribers_s,
        log_level=lt.log_level,
        warm_standby=lt.warm_standby,
        transport=bt.transport,
        host=bt.host,
        static_peers=tuple(bt.static_peers),
        services=services,
        order=order,
        curve=curve,
    )
    _check_network(launch, keys)
    return launch


def load_launch(path: str | Path, overrides: Sequence[tuple[str, Any]] = ()) -> LaunchFile:
    """Read and validate the launch file at ``path`` (with ``--set`` ``overrides``); raises
    :class:`ConfigError`."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read launch file {p}: {exc.strerror or exc}") from None
    return parse_launch(text, p.absolute(), overrides)
