"""The bus: how a service publishes frames and finds its peers.

Design (documented in the README):

- Every process that publishes binds one XPUB socket: ``ipc://<run_dir>/<name>.sock`` by
  default (loopback by construction), or ``tcp://<host>:<port>`` when the launch file asks.
- It announces the endpoint in ``<run_dir>/peers/<name>.json``. Every subscriber connects one
  SUB socket to every announced endpoint (rescanning the directory a few times a second), plus
  any static endpoints from the launch file (other machines). No broker, so one hop is one hop:
  latency matches raw PUB/SUB.
- Wire format: two-part messages ``[topic, msgpack payload]``. Subscriptions match prefixes in
  ZeroMQ, so the exact topic is checked after receive.
- Slow joiners: the XPUB sees each subscription (XPUB_VERBOSE), so a publisher can wait until the
  subscribers its launch file expects for each topic are really subscribed before it sends the
  first data frame (:meth:`Bus.wait_for_subscribers`). Counts alone are not enough: a tool
  watching the bus (``puppet topic echo``, a test's subscriber) would stand in for a service
  that has not connected yet, and that service would miss the first frames. So every SUB also
  subscribes to a marker topic naming its bus (``"\x00sub/<name>"``; nothing is ever published
  on it) and a publisher can wait for the named subscribers as well.
- Latest-value semantics live in the node loop (drain, keep newest); sockets keep a bounded HWM
  and never block a publisher on a slow subscriber, unless ``nodrop`` is asked for (replay
  ``--max``: as fast as consumers take it).
- Security (docs/network.md): everything binds to loopback by default and stays plain ZeroMQ
  there. An endpoint that is not loopback must be CurveZMQ: a publisher binding one is a CURVE
  server whose ZAP handler admits only the authorized client keys, and a subscriber dialling one
  is a CURVE client that checks the publisher's key. Without keys (:class:`CurveKeys`) such a
  bind or static peer is refused. ``CurveKeys.force`` secures loopback endpoints too (tests).
"""

from __future__ import annotations

import ipaddress
import logging
import os
import stat
import threading
import time
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import msgspec
import zmq

from protocol import codec
from protocol import frames as f
from services.runtime.config import ConfigError, CurveSpec
from services.runtime.paths import ensure_private_dir, prepare_run_dir, write_private

log = logging.getLogger("services.bus")

#: Longest ipc:// path ZeroMQ accepts (sun_path is 108 bytes with the terminator).
_MAX_IPC_PATH = 100
#: zmq.NOBLOCK as a plain int (the enum costs a conversion per call in the receive loop).
_NOBLOCK = int(zmq.NOBLOCK)


#: Environment variable naming a secret certificate for processes started without a launch
#: file (``puppet topic echo`` and friends) that must read from CurveZMQ publishers.
CURVE_SECRET_ENV = "PUPPET_CURVE_SECRET"

#: How the docs are pointed to from security errors.
_SEE_DOCS = "see docs/network.md; create keys with `puppet keys generate`"


class Announcement(msgspec.Struct, omit_defaults=True):
    """A peer file: who publishes where.

    ``curve_public`` (z85) is set when the endpoint is a CURVE server. It tells subscribers to
    dial it as CURVE clients; they still only accept keys they trust (see
    :meth:`CurveKeys.trusted_servers`), so a forged peer file cannot make them talk to a rogue.
    ``omit_defaults`` keeps plain announcements byte-for-byte what they were.
    """

    name: str
    endpoint: str
    pid: int
    curve_public: str = ""


def announce(run_dir: Path, name: str, endpoint: str, curve_public: str = "") -> Path:
    """Write (atomically) the peer file for ``name``."""
    # Run directories are private to their user (peer files and sockets live there): refused
    # (UnsafeRunDir) if another user could write to them.
    prepare_run_dir(run_dir)
    peers = ensure_private_dir(run_dir / "peers")
    path = peers / f"{name}.json"
    write_private(path, msgspec.json.encode(Announcement(name, endpoint, os.getpid(), curve_public)))
    return path


def read_peers(run_dir: Path) -> list[Announcement]:
    """Every peer announced in ``run_dir`` (unreadable files are skipped)."""
    out: list[Announcement] = []
    peers = run_dir / "peers"
    if not peers.is_dir():
        return out
    uid = os.getuid()
    for p in sorted(peers.glob("*.json")):
        try:
            # Only our own user's announcements count: on a shared machine another user could
            # otherwise point our subscribers at a publisher of theirs.
            if p.stat().st_uid != uid:
                continue
            out.append(msgspec.json.decode(p.read_bytes(), type=Announcement))
        except (OSError, msgspec.DecodeError, msgspec.ValidationError):
            continue
    return out


# -- security -----------------------------------------------------------------------------------


def is_loopback_host(host: str) -> bool:
    """True if binding ``host`` is reachable from this machine only.

    ``localhost`` and loopback addresses (127.0.0.0/8, ::1) are; ``*``, ``0.0.0.0``, interface
    names and every other name or address are not (unknown means exposed: the safe reading).
    """
    h = host.strip().strip("[]")
    if h.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def is_loopback_endpoint(endpoint: str) -> bool:
    """True for ``ipc://``/``inproc://`` endpoints and ``tcp://`` ones on a loopback host."""
    scheme, sep, rest = endpoint.partition("://")
    if not sep:
        return False
    if scheme in ("ipc", "inproc"):
        return True
    if scheme != "tcp":
        return False
    # tcp://HOST:PORT (HOST may be [v6]); "tcp://src;HOST:PORT" names a source address, and the
    # part after ';' is where it goes.
    target = rest.rsplit(";", 1)[-1]
    host, colon, _port = target.rpartition(":")
    return bool(colon) and is_loopback_host(host)


def _load_cert(path: str, what: str, *, secret: bool) -> tuple[bytes, bytes | None]:
    """(public, secret) z85 keys of a zmq.auth certificate file; :class:`ConfigError` if unusable."""
    import zmq.auth

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{what}: key file {p} does not exist ({_SEE_DOCS})")
    try:
        public, secret_key = zmq.auth.load_certificate(p)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{what}: {p} is not a ZeroMQ certificate: {exc}") from None
    if len(public) != 40 or (secret_key is not None and len(secret_key) != 40):
        raise ConfigError(f"{what}: {p} holds a malformed key (expected 40 z85 characters)")
    if secret:
        if secret_key is None:
            raise ConfigError(f"{what}: {p} holds no secret key (give the .key_secret file)")
        mode = stat.S_IMODE(p.stat().st_mode)
        if mode & 0o077:
            # Like ssh: a secret others can read is no secret, and refusing is the only way the
            # operator finds out.
            raise ConfigError(
                f"{what}: secret key file {p} is readable by others (mode {mode:04o}); "
                f"run `chmod 600 {p}`"
            )
    return public, secret_key


#: Prefix of the marker topic each SUB subscribes to with its bus name (never published).
SUBSCRIBER_MARKER = "\x00sub/"


@dataclass(frozen=True)
class CurveKeys:
    """Loaded CurveZMQ keys of one process (z85 bytes); see :class:`CurveSpec` for the scheme."""

    server_public: bytes | None = None
    server_secret: bytes | None = None
    client_public: bytes | None = None
    client_secret: bytes | None = None
    #: Client keys admitted by this process's CURVE servers (always includes ``client_public``).
    authorized: frozenset[bytes] = frozenset()
    #: Publisher key per static endpoint (``peer_public``).
    peer_keys: Mapping[str, bytes] = field(default_factory=dict)
    #: Publisher key of every other static endpoint that must be secured (``server_public``).
    default_server_key: bytes | None = None
    #: Secure loopback endpoints too.
    force: bool = False

    @classmethod
    def load(cls, spec: CurveSpec) -> CurveKeys:
        """Read the certificate files ``spec`` names; :class:`ConfigError` says what is wrong."""
        import zmq.auth

        server_public = server_secret = client_public = client_secret = None
        if spec.server_secret:
            server_public, server_secret = _load_cert(spec.server_secret, "curve.server_secret", secret=True)
        client_path = spec.client_secret or spec.server_secret
        if client_path:
            client_public, client_secret = _load_cert(client_path, "curve.client_secret", secret=True)
        authorized: set[bytes] = set()
        if spec.authorized_dir:
            d = Path(spec.authorized_dir)
            if not d.is_dir():
                raise ConfigError(f"curve.authorized_dir: {d} is not a directory ({_SEE_DOCS})")
            try:
                authorized.update(zmq.auth.load_certificates(d))
            except (OSError, ValueError) as exc:
                raise ConfigError(f"curve.authorized_dir: cannot read {d}: {exc}") from None
        if client_public is not None:
            # A machine's own subscribers (its supervisor, recorder) may always read its own
            # publishers: they hold the same stack key.
            authorized.add(client_public)
        default = None
        if spec.server_public:
            default = _load_cert(spec.server_public, "curve.server_public", secret=False)[0]
        peer_keys = {
            ep: _load_cert(path, f"curve.peer_public[{ep!r}]", secret=False)[0]
            for ep, path in spec.peer_public.items()
        }
        return cls(
            server_public=server_public,
            server_secret=server_secret,
            client_public=client_public,
            client_secret=client_secret,
            authorized=frozenset(authorized),
            peer_keys=peer_keys,
            default_server_key=default,
            force=spec.force,
        )

    @classmethod
    def from_env(cls) -> CurveKeys | None:
        """Keys for a tool run without a launch file: ``$PUPPET_CURVE_SECRET`` (a secret
        certificate, normally the machine's stack key), or None if unset."""
        path = os.environ.get(CURVE_SECRET_ENV)
        if not path:
            return None
        return cls.load(CurveSpec(client_secret=path))

    def trusted_servers(self) -> frozenset[bytes]:
        """Publisher keys a subscriber accepts: this machine's own and the configured peers'."""
        keys = {k for k in (self.server_public, self.client_public, self.default_server_key) if k}
        keys.update(self.peer_keys.values())
        return frozenset(keys)

    def needs_curve(self, endpoint: str) -> bool:
        """Whether ``endpoint`` must be secured under these keys."""
        return self.force or not is_loopback_endpoint(endpoint)

    def server_key_for(self, endpoint: str) -> bytes | None:
        """The publisher key to expect at static ``endpoint``, or None to dial it plain."""
        key = self.peer_keys.get(endpoint)
        if key is None and self.needs_curve(endpoint):
            key = self.default_server_key
        return key


class _KeySet:
    """ZAP credentials provider: admits the client keys of one secured publisher."""

    def __init__(self, bus_name: str, allowed: frozenset[bytes]) -> None:
        self.bus_name = bus_name
        self.allowed = allowed
        self.denied = 0

    def callback(self, domain: str, key: bytes) -> bool:
        if key in self.allowed:
            return True
        self.denied += 1
        if self.denied <= 5 or self.denied % 1000 == 0:
            log.warning("%s: refused a subscriber with unauthorized key %s (%d refused so far)",
                        self.bus_name, key.decode(errors="replace"), self.denied)
        return False


class _Zap:
    """One ThreadAuthenticator per context, shared by its secured publishers (ZeroMQ allows
    one ZAP handler per context); each publisher gets its own ZAP domain and key set."""

    _lock = threading.Lock()
    _by_ctx: ClassVar[dict[int, tuple[Any, dict[str, _KeySet]]]] = {}

    @classmethod
    def register(cls, ctx: zmq.Context, domain: str, keys: _KeySet) -> None:
        from zmq.auth.thread import ThreadAuthenticator

        with cls._lock:
            entry = cls._by_ctx.get(id(ctx))
            if entry is None:
                auth = ThreadAuthenticator(ctx, log=logging.getLogger("services.bus.zap"))
                cls._start(auth)
                entry = (auth, {})
                cls._by_ctx[id(ctx)] = entry
            auth, domains = entry
            domains[domain] = keys
            auth.configure_curve_callback(domain=domain, credentials_provider=keys)

    @staticmethod
    def _start(auth: Any, timeout_s: float = 2.0) -> None:
        """Start ``auth``; retry while the ZAP address is still taken.

        A context's ZAP handler binds ``inproc://zeromq.zap.01``. When the previous handler of
        the same context was just stopped (its last secured publisher closed), libzmq releases
        that address only once its reaper has closed the old socket, a few milliseconds later:
        a bind in between fails with EADDRINUSE (seen in CI, two secured buses in a row).
        """
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                auth.start()
                return
            except zmq.ZMQError as exc:
                # start() made a socket before its bind failed: close it, or the context could
                # never be terminated.
                if auth.zap_socket is not None:
                    auth.zap_socket.close(linger=0)
                    auth.zap_socket = None
                if exc.errno != zmq.EADDRINUSE or time.monotonic() > deadline:
                    raise
            time.sleep(0.005)

    @classmethod
    def unregister(cls, ctx: zmq.Context, domain: str) -> None:
        with cls._lock:
            entry = cls._by_ctx.get(id(ctx))
            if entry is None:
                return
            auth, domains = entry
            domains.pop(domain, None)
            auth.credentials_providers.pop(domain, None)
            if not domains:
                auth.stop()
                del cls._by_ctx[id(ctx)]


class Bus:
    """One process's connection to the bus: an XPUB to publish, a SUB to receive.

    Parameters
    ----------
    name: the process name (peer file name; never connects to itself).
    run_dir: the stack's run directory, or ``None`` for static endpoints only.
    inputs: topics to subscribe to (exact names; may be empty).
    publish: whether to bind an XPUB at all (pure subscribers like ``topic echo`` don't).
    curve: CurveZMQ keys, or None for plain ZeroMQ, which is refused for any endpoint that is
        not loopback (:class:`ConfigError`). With keys, a non-loopback bind (any bind with
        ``force``) is a CURVE server admitting ``curve.authorized``, and non-loopback peers (all
        with ``force``) are dialled as CURVE clients; plain announced peers are then refused.
    """

    def __init__(
        self,
        name: str,
        run_dir: Path | None,
        inputs: Iterable[str] = (),
        *,
        publish: bool = True,
        transport: str = "ipc",
        host: str = "127.0.0.1",
        port: int = 0,
        static_peers: Iterable[str] = (),
        recv_hwm: int = 1000,
        send_hwm: int = 1000,
        nodrop: bool = False,
        context: zmq.Context | None = None,
        curve: CurveKeys | None = None,
    ) -> None:
        self.name = name
        self.run_dir = run_dir
        self.inputs: set[str] = set(inputs)
        self.ctx = context or zmq.Context.instance()
        self.connected: set[str] = set()
        self.sub_counts: Counter[str] = Counter()
        #: Subscriber bus names seen connected (their marker subscriptions), with counts.
        self.subscriber_names: Counter[str] = Counter()
        self.sent = 0
        self.send_dropped = 0
        self._peer_file: Path | None = None
        self.endpoint: str | None = None
        self.pub: zmq.Socket | None = None
        self.curve = curve
        #: Whether the XPUB is a CURVE server.
        self.secure = False
        #: Endpoints this bus would not dial, with the reason (also logged once).
        self.refused: dict[str, str] = {}
        self._zap_domain: str | None = None
        self._zap_keys: _KeySet | None = None
        self._env_keys: CurveKeys | None | bool = False  # False: $PUPPET_CURVE_SECRET not read yet
        self._sub_is_curve = False  # the SUB's current mechanism for the next connect
        if publish:
            self.pub = self.ctx.socket(zmq.XPUB)
            self.pub.setsockopt(zmq.LINGER, 0)
            self.pub.setsockopt(zmq.SNDHWM, send_hwm)
            self.pub.setsockopt(zmq.XPUB_VERBOSE, 1)
            if nodrop:
                self.pub.setsockopt(zmq.XPUB_NODROP, 1)
            try:
                self.endpoint = self._bind(transport, host, port)
            except Exception:
                self._close_pub()
                raise
            if run_dir is not None:
                curve_public = ""
                if self.secure and self.curve is not None and self.curve.server_public is not None:
                    curve_public = self.curve.server_public.decode()
                self._peer_file = announce(run_dir, name, self.endpoint, curve_public)
        self.sub = self.ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.LINGER, 0)
        self.sub.setsockopt(zmq.RCVHWM, recv_hwm)
        # Reconnect every 20 ms, without exponential backoff (IVL_MAX 0): a restarted peer binds
        # the same ipc:// path again and is found within 20 ms; a dead peer costs one failed
        # local connect per 20 ms. (Tearing the connection down on a changed pid in the peer
        # file, as before, raced ZeroMQ's own reconnect: it cut a connection that was already
        # working and lost the frames in between.)
        self.sub.setsockopt(zmq.RECONNECT_IVL, 20)
        self.sub.setsockopt(zmq.RECONNECT_IVL_MAX, 0)
        for topic in self.inputs:
            self.sub.setsockopt(zmq.SUBSCRIBE, topic.encode())
        if self.inputs:
            self.sub.setsockopt(zmq.SUBSCRIBE, (SUBSCRIBER_MARKER + name).encode())
        try:
            for ep in static_peers:
                self.connect(ep)
        except Exception:
            self.close()
            raise
        self.refresh_peers()

    # -- endpoints ------------------------------------------------------------------------------

    def _bind(self, transport: str, host: str, port: int) -> str:
        assert self.pub is not None
        if transport == "ipc" and self.run_dir is not None:
            path = self.run_dir / f"{self.name}.sock"
            if len(str(path)) <= _MAX_IPC_PATH:
                prepare_run_dir(self.run_dir)  # refused if another user could replace the socket
                if path.exists():
                    path.unlink()  # a stale socket from a killed predecessor
                ep = f"ipc://{path}"
                self._secure_pub(ep)
                self.pub.bind(ep)
                return ep
            log.info("run dir path too long for ipc://; using tcp on %s", host)
        elif transport not in ("ipc", "tcp"):
            raise ValueError(f"unknown bus transport {transport!r}: use 'ipc' or 'tcp'")
        ep = f"tcp://{host}:{port if port else '*'}"
        self._secure_pub(ep)
        self.pub.bind(ep)
        return self.pub.getsockopt_string(zmq.LAST_ENDPOINT)

    def _secure_pub(self, endpoint: str) -> None:
        """Make the XPUB a CURVE server before it binds ``endpoint``, if it must be one.

        Loopback without ``force`` stays plain: no options touched, no ZAP round trip.
        """
        assert self.pub is not None
        loopback = is_loopback_endpoint(endpoint)
        if self.curve is None or (loopback and not self.curve.force):
            if not loopback:
                raise ConfigError(
                    f"{self.name}: refusing to bind {endpoint}: it is not loopback, and a "
                    "non-loopback endpoint requires CurveZMQ keys ([bus] curve; " + _SEE_DOCS + ")"
                )
            return
        keys = self.curve
        if keys.server_secret is None or keys.server_public is None:
            raise ConfigError(
                f"{self.name}: {endpoint} must be a CurveZMQ server but curve.server_secret is "
                f"not set ({_SEE_DOCS})"
            )
        self._zap_domain = f"puppet.{self.name}.{os.getpid()}.{id(self):x}"
        self._zap_keys = _KeySet(self.name, keys.authorized)
        _Zap.register(self.ctx, self._zap_domain, self._zap_keys)
        self.pub.setsockopt(zmq.ZAP_DOMAIN, self._zap_domain.encode())
        self.pub.setsockopt(zmq.CURVE_SERVER, 1)
        self.pub.setsockopt(zmq.CURVE_SECRETKEY, keys.server_secret)
        self.pub.setsockopt(zmq.CURVE_PUBLICKEY, keys.server_public)
        self.secure = True

    @property
    def auth_denied(self) -> int:
        """Subscribers refused by this publisher's ZAP handler (unauthorized client keys)."""
        return self._zap_keys.denied if self._zap_keys is not None else 0

    def _dial(self, endpoint: str, server_key: bytes | None, keys: CurveKeys | None) -> None:
        """Connect the SUB to ``endpoint``: plain, or as a CURVE client expecting ``server_key``.

        ZeroMQ copies a socket's security options into each connection when ``connect`` is
        called, so one SUB can hold plain and CURVE connections side by side: set the options
        right before each connect.
        """
        if server_key is None:
            if self._sub_is_curve:
                self.sub.setsockopt(zmq.CURVE_SERVER, 0)  # back to the NULL mechanism
                self._sub_is_curve = False
        else:
            assert keys is not None and keys.client_secret is not None and keys.client_public is not None
            self.sub.setsockopt(zmq.CURVE_PUBLICKEY, keys.client_public)
            self.sub.setsockopt(zmq.CURVE_SECRETKEY, keys.client_secret)
            self.sub.setsockopt(zmq.CURVE_SERVERKEY, server_key)
            self._sub_is_curve = True
        self.sub.connect(endpoint)
        self.connected.add(endpoint)
        self.refused.pop(endpoint, None)

    def connect(self, endpoint: str) -> None:
        """Connect the SUB socket to static ``endpoint`` (idempotent).

        Raises :class:`ConfigError` for an endpoint that must be secured (not loopback, or any
        with ``curve.force``) when this bus lacks a client key or a publisher key for it.
        """
        if endpoint in self.connected or endpoint == self.endpoint:
            return
        if self.curve is None:
            if not is_loopback_endpoint(endpoint):
                raise ConfigError(
                    f"{self.name}: refusing to subscribe to {endpoint}: it is not loopback, and "
                    "a non-loopback endpoint requires CurveZMQ keys ([bus] curve; " + _SEE_DOCS + ")"
                )
            self.sub.connect(endpoint)  # the plain path, exactly as without security
            self.connected.add(endpoint)
            return
        key = self.curve.server_key_for(endpoint)
        if key is None and self.curve.needs_curve(endpoint):
            raise ConfigError(
                f"{self.name}: {endpoint} must be dialled with CurveZMQ but no publisher key is "
                f"configured for it (curve.server_public or curve.peer_public; {_SEE_DOCS})"
            )
        if key is not None and self.curve.client_secret is None:
            raise ConfigError(
                f"{self.name}: {endpoint} must be dialled with CurveZMQ but this machine has no "
                f"client key (curve.server_secret or curve.client_secret; {_SEE_DOCS})"
            )
        self._dial(endpoint, key, self.curve)

    def _refuse(self, peer: Announcement, reason: str) -> None:
        if self.refused.get(peer.endpoint) != reason:
            log.warning("%s: not subscribing to %s at %s: %s", self.name, peer.name, peer.endpoint, reason)
        self.refused[peer.endpoint] = reason

    def _connect_announced(self, peer: Announcement) -> bool:
        """Dial an announced peer if its security matches ours; returns whether it was dialled."""
        if peer.endpoint == self.endpoint:
            return True  # (counted as before security existed; never dialled)
        if not peer.curve_public:
            if self.curve is not None and self.curve.force:
                self._refuse(peer, "it announces a plain endpoint and this bus requires CurveZMQ")
                return False
            if not is_loopback_endpoint(peer.endpoint):
                self._refuse(peer, "it announces a plain endpoint that is not loopback")
                return False
            if self.curve is None:
                self.sub.connect(peer.endpoint)  # the plain path, exactly as without security
                self.connected.add(peer.endpoint)
            else:
                self._dial(peer.endpoint, None, self.curve)
            return True
        keys = self.curve
        if keys is None:
            if self._env_keys is False:
                try:
                    self._env_keys = CurveKeys.from_env()
                except ConfigError as exc:
                    log.warning("%s: $%s: %s", self.name, CURVE_SECRET_ENV, exc)
                    self._env_keys = None
            keys = self._env_keys if isinstance(self._env_keys, CurveKeys) else None
        if keys is None or keys.client_secret is None:
            self._refuse(peer, f"it requires CurveZMQ and this process has no client key (set ${CURVE_SECRET_ENV})")
            return False
        server_key = peer.curve_public.encode()
        if server_key not in keys.trusted_servers():
            self._refuse(peer, "it announces a publisher key this machine does not trust")
            return False
        self._dial(peer.endpoint, server_key, keys)
        return True

    def refresh_peers(self) -> int:
        """Connect to newly announced peers; returns how many were connected.

        A restarted peer binds the same endpoint again, and ZeroMQ's own reconnect (every 20 ms,
        no backoff) finds it; the connection is kept, never torn down and redone here, since
        the frames in between would be lost.
        """
        if self.run_dir is None or not self.inputs:
            return 0
        added = 0
        for peer in read_peers(self.run_dir):
            if peer.name == self.name:
                continue
            if peer.endpoint not in self.connected and self._connect_announced(peer):
                added += 1
        return added

    def subscribe(self, topic: str) -> None:
        """Add an input topic at run time."""
        if topic not in self.inputs:
            self.inputs.add(topic)
            self.sub.setsockopt(zmq.SUBSCRIBE, topic.encode())
            self.refresh_peers()

    # -- publishing -----------------------------------------------------------------------------

    def publish(self, topic: str, frame: f.Frame, *, block_ms: int = 0) -> bool:
        """Encode and send ``frame`` on ``topic``; see :meth:`publish_raw`."""
        return self.publish_raw(topic, codec.encode(frame), block_ms=block_ms)

    def publish_raw(self, topic: str, payload: bytes, *, block_ms: int = 0) -> bool:
        """Send pre-encoded bytes. Never blocks unless ``block_ms`` > 0 (nodrop back-pressure).

        Returns False if the frame was not sent (HWM reached on a nodrop socket).
        """
        if self.pub is None:
            raise RuntimeError(f"{self.name}: this bus endpoint does not publish")
        deadline = time.monotonic() + block_ms / 1000.0
        backoff_s = 0.0001
        while True:
            try:
                self.pub.send_multipart((topic.encode(), payload), flags=zmq.NOBLOCK, copy=False)
                self.sent += 1
                return True
            except zmq.Again:
                now = time.monotonic()
                if now >= deadline:
                    self.send_dropped += 1
                    return False
                # An XPUB always reports POLLOUT (libzmq's distributor has no per-pipe
                # writability), so poll(POLLOUT) returns at once and the wait would busy-spin,
                # starving the very consumers it waits for. Back off briefly instead.
                time.sleep(min(backoff_s, deadline - now))
                backoff_s = min(backoff_s * 2.0, 0.002)
                self.poll_subscriptions()

    def poll_subscriptions(self, max_messages: int = 10000) -> None:
        """Read pending subscription messages from the XPUB and update ``sub_counts`` (at most
        ``max_messages`` a call: a local process churning subscriptions must not hold up the
        caller's loop)."""
        if self.pub is None:
            return
        for _ in range(max_messages):
            try:
                msg = self.pub.recv(flags=zmq.NOBLOCK)
            except zmq.Again:
                return
            if not msg:
                continue
            topic = msg[1:].decode(errors="replace")
            counts = self.sub_counts
            if topic.startswith(SUBSCRIBER_MARKER):
                counts, topic = self.subscriber_names, topic[len(SUBSCRIBER_MARKER):]
            if msg[0] == 1:
                counts[topic] += 1
            elif msg[0] == 0 and counts[topic] > 0:
                counts[topic] -= 1

    def missing_subscribers(
        self, expected: dict[str, int], names: Iterable[str] = ()
    ) -> dict[str, int]:
        """What is still missing: topics short of their expected subscriber count -> how many,
        and ``"subscriber NAME"`` -> 1 for each named subscriber not connected yet."""
        self.poll_subscriptions()
        out = {t: n - self.sub_counts[t] for t, n in expected.items() if self.sub_counts[t] < n}
        out.update({f"subscriber {n}": 1 for n in names if self.subscriber_names[n] <= 0})
        return out

    def wait_for_subscribers(
        self,
        expected: dict[str, int],
        timeout_s: float,
        should_stop: callable[[], bool] | None = None,  # type: ignore[valid-type]
        names: Iterable[str] = (),
    ) -> dict[str, int]:
        """Wait until every topic has its expected subscribers and every one of ``names`` is
        connected; returns what is still missing (empty when all are there)."""
        wanted = list(names)
        deadline = time.monotonic() + timeout_s
        missing = self.missing_subscribers(expected, wanted)
        while missing and time.monotonic() < deadline:
            if should_stop is not None and should_stop():
                break
            assert self.pub is not None
            self.pub.poll(50, zmq.POLLIN)
            self.refresh_peers()  # our own inputs' publishers may be waiting on us in turn
            missing = self.missing_subscribers(expected, wanted)
        if not missing and wanted and self.pub is not None:
            # A SUB sends all its subscriptions together when it connects, marker and topics in
            # no set order: read whatever of that batch is still queued behind the marker.
            self.pub.poll(5, zmq.POLLIN)
            missing = self.missing_subscribers(expected, wanted)
        return missing

    # -- receiving ------------------------------------------------------------------------------

    def recv_all(self, max_messages: int = 10000) -> list[tuple[str, bytes]]:
        """Every message waiting on the SUB socket (exact-topic filtered), oldest first, at
        most ``max_messages``.

        Parts are taken as frames (``copy=False``, their ``more`` flag) rather than with
        ``recv_multipart``, whose RCVMORE query per part cost about as much as the read itself:
        under a flood a reader's cost is this loop, about half of it this way.
        """
        out: list[tuple[str, bytes]] = []
        recv = self.sub.recv
        inputs = self.inputs
        while len(out) < max_messages:
            try:
                part = recv(_NOBLOCK, copy=False)
            except zmq.Again:
                break
            if not part.more:
                out.append(("", b""))  # malformed envelope (one part): the caller counts it
                continue
            topic_part = part
            # The rest of a multipart message arrives with its first part: no waiting here.
            part = recv(_NOBLOCK, copy=False)
            if part.more:
                while part.more:
                    part = recv(_NOBLOCK, copy=False)
                out.append(("", b""))  # more than [topic, payload]
                continue
            topic = topic_part.bytes.decode(errors="replace")
            if topic in inputs:
                out.append((topic, part.bytes))
        return out

    def close(self, linger_ms: int = 500) -> None:
        """Close sockets and withdraw the peer announcement."""
        if self._peer_file is not None:
            try:
                ann = msgspec.json.decode(self._peer_file.read_bytes(), type=Announcement)
                if ann.pid == os.getpid():
                    self._peer_file.unlink()
            except (OSError, msgspec.DecodeError, msgspec.ValidationError):
                pass
            self._peer_file = None
        self._close_pub(linger_ms)
        self.sub.close(0)

    def _close_pub(self, linger_ms: int = 0) -> None:
        if self.pub is not None:
            # Give frames already queued (a replay's last ones) a moment to leave.
            self.pub.close(linger_ms)
        if self._zap_domain is not None:
            _Zap.unregister(self.ctx, self._zap_domain)
            self._zap_domain = None
