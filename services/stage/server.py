"""The stage's web server: aiohttp in its own thread, fed newest-only from the bus thread.

Threading (the decision the stage service documents): the service's bus loop (the ordinary
:class:`services.runtime.runner.Runner`) stays exactly as every other service's, and aiohttp runs
in a second thread with its own asyncio loop. The two meet in one place, :meth:`StageServer.offer`:

- the bus thread puts ``(frame, receive time)`` into a per-topic *latest slot* under a lock
  (a dict assignment: an older frame still waiting there is simply replaced), and, only if no
  wake-up is pending yet, schedules one on the asyncio loop with ``call_soon_threadsafe`` (one
  byte into the loop's self-pipe; never blocks: asyncio drops the byte if the pipe is full, and
  the pending flag makes that moot). Nothing the browsers do can make ``offer`` wait.
- the asyncio thread takes every slot at once, encodes each frame once per wire format, and hands
  it to every client's own latest slot (again newest-only per topic) and wakes that client's
  sender task. A client's sender awaits its own WebSocket; a slow browser therefore only delays
  itself, and what it misses is overwritten, not queued. A client whose socket has not drained
  for ``stall_timeout_s`` is disconnected.

Wire messages (``/ws``; JSON text by default, ``/ws?format=msgpack`` for binary msgpack, the
same maps): see :func:`frame_message` and the module docstring of ``services.stage.node``.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import json
import logging
import secrets
import socket
import threading
import time
import urllib.parse
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
from aiohttp import WSMsgType, web

from protocol import frames as f

log = logging.getLogger("services.stage")

_json = msgspec.json.Encoder()
_msgpack = msgspec.msgpack.Encoder()

#: Wire formats a client may ask for (``/ws?format=...``).
FORMATS = ("json", "msgpack")
#: Control messages kept per client until sent (controls are commands: never superseded).
_MAX_CONTROLS = 64
#: Page events (clip started, countdown finished, ...) kept for ``GET /api/events``.
_MAX_EVENTS = 512
#: Bytes (encoded JSON) all stored events may take together; the oldest go first beyond it.
MAX_EVENT_STORE_BYTES = 1 << 20
#: Largest single page event stored (encoded JSON); a bigger one is dropped and counted.
MAX_EVENT_BYTES = 8 << 10
#: Largest WebSocket message a page may send (aiohttp closes the socket with 1009 beyond it).
MAX_WS_MESSAGE_BYTES = 64 << 10
#: Largest HTTP request body (``POST /api/control``).
MAX_REQUEST_BYTES = 64 << 10
#: Name of the cookie that carries the access token after a visit with ``?token=...``.
TOKEN_COOKIE = "stage_token"
#: Host names a loopback-only stage answers to (anything else: DNS rebinding, refused).
_LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1", "[::1]"})


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a bind address or name) is loopback only (``0.0.0.0``/``""`` are not)."""
    if host in ("localhost",):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def frame_message(topic: str, frame: f.Frame, rx_ns: int, relay_ns: int) -> dict[str, Any]:
    """The map relayed to browsers for one bus frame.

    ``topic`` is the base topic (namespace stripped); ``rx_ns`` the stage's CLOCK_MONOTONIC time
    when the bus delivered the frame, ``relay_ns`` when the asyncio thread handed it to the
    clients; ``lat_ms`` = ``relay_ns - src_t_ns`` (the latency so far, 0 without ``src_t_ns``).
    """
    src = frame.src_t_ns
    return {
        "type": "frame",
        "topic": topic,
        "rx_ns": rx_ns,
        "relay_ns": relay_ns,
        "lat_ms": (relay_ns - src) / 1e6 if src else 0.0,
        "frame": frame,
    }


def _encode(fmt: str, msg: dict[str, Any]) -> str | bytes:
    return _json.encode(msg).decode() if fmt == "json" else _msgpack.encode(msg)


@dataclass
class _Client:
    """One connected WebSocket and its newest-only outbox."""

    cid: int
    ws: web.WebSocketResponse
    fmt: str
    peer: str
    transport: asyncio.Transport | None
    slots: dict[str, str | bytes] = field(default_factory=dict)
    controls: deque[str | bytes] = field(default_factory=lambda: deque(maxlen=_MAX_CONTROLS))
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    sent: int = 0
    superseded: int = 0  # frames replaced in this client's slot before it could take them
    busy_since: float | None = None  # loop time a send started and has not finished yet
    connected_at: float = field(default_factory=time.monotonic)

    def put(self, key: str, payload: str | bytes) -> None:
        if key in self.slots:
            self.superseded += 1
            del self.slots[key]  # re-insert at the end: slots leave oldest-topic first
        self.slots[key] = payload
        self.wake.set()

    def stats(self, now: float) -> dict[str, Any]:
        return {
            "id": self.cid,
            "peer": self.peer,
            "format": self.fmt,
            "sent": self.sent,
            "superseded": self.superseded,
            "stalled_s": round(now - self.busy_since, 3) if self.busy_since is not None else 0.0,
            "connected_s": round(time.monotonic() - self.connected_at, 3),
        }


@dataclass
class StageAssets:
    """What the server serves besides the relay (prepared by the node before start)."""

    web_dir: Path  # index.html, stage.js, ...
    three_dir: Path | None  # node_modules/three, or None when not installed
    glb: bytes
    description: dict[str, Any]
    clips: dict[str, dict[str, Any]]
    hello: dict[str, Any]  # static part of the hello message


_MISSING_THREE = """<!doctype html><meta charset="utf-8"><title>stage: three.js missing</title>
<body style="font-family:sans-serif;background:#222;color:#eee;padding:2em">
<h1>three.js is not installed</h1><p>The stage page needs three.js from npm. Run</p>
<pre>npm ci --prefix services/stage/web</pre><p>in the repository (the Makefile does this), then
reload.</p></body>"""


async def _no_content(_request: web.Request) -> web.Response:
    """204 with no body (the favicon: a coroutine handler, as aiohttp wants; a bare function
    returning one is deprecated and warned about on every request)."""
    return web.Response(status=204)


class StageServer:
    """aiohttp app + relay in a background thread. Thread-safe entry points: :meth:`offer`,
    :meth:`control`, :meth:`start`, :meth:`stop`, :meth:`stats`."""

    def __init__(
        self,
        assets: StageAssets,
        host: str = "127.0.0.1",
        port: int = 8470,
        stall_timeout_s: float = 10.0,
        sndbuf_bytes: int = 65536,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        allowed_origins: tuple[str, ...] | list[str] = (),
        allow_remote: bool = False,
        token: str = "",
        name: str = "",
        peers: Callable[[], list[dict[str, Any]]] | None = None,
        camera: Any = None,
    ) -> None:
        if not is_loopback(host) and not allow_remote:
            raise ValueError(
                f"stage: host {host!r} is not loopback: any machine on the network could watch and "
                "drive the stage. Set allow_remote = true in the stage config to serve it anyway "
                "(an access token is then required in the URL)"
            )
        self.assets = assets
        self.host = host
        #: This stage's service name, and the stage services of its stack (``GET /api/stages``:
        #: records with ``name``, ``creature``, ``url``, ``host``; see services.stage.node.list_stages).
        self.name = name
        self._peers = peers
        #: The webcam's camera view (``POST /api/camera``; services.stage.camera.CameraView), or None.
        self.camera = camera
        self.allowed_origins = frozenset(o.rstrip("/").lower() for o in allowed_origins)
        #: Access token every request must carry (``?token=``, the cookie or an
        #: ``Authorization: token ...`` header); empty on a loopback-only stage without one.
        self.token = token or (secrets.token_urlsafe(24) if not is_loopback(host) else "")
        self.port = port
        self.stall_timeout_s = stall_timeout_s
        self.sndbuf_bytes = sndbuf_bytes
        self.clock_ns = clock_ns
        self.url = ""
        self._lock = threading.Lock()
        self._pending: dict[str, tuple[f.Frame, int]] = {}
        self._wake_pending = False
        self._latest: dict[str, dict[str, str | bytes]] = {}  # topic -> fmt -> payload (asyncio)
        self._clients: dict[int, _Client] = {}
        self._next_cid = 0
        self._events: deque[dict[str, Any]] = deque(maxlen=_MAX_EVENTS)
        self._event_seq = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._runner: web.AppRunner | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._stopping: asyncio.Event | None = None
        # Counters (read by stats(); written on one thread each).
        self.offered = 0
        self.replaced = 0  # bus-side slot replacements (the asyncio side fell behind the bus)
        self.broadcasts = 0
        self.dropped_clients = 0
        self.refused = 0  # requests refused for origin, host or token
        self.events_dropped = 0  # page events too large to store
        self._event_bytes: deque[int] = deque()
        self._event_bytes_total = 0

    # -- bus-thread side ------------------------------------------------------------------------

    def offer(self, topic: str, frame: f.Frame, rx_ns: int) -> None:
        """Hand a frame to the relay. Never blocks beyond a dict update under a lock."""
        loop = self._loop
        with self._lock:
            if topic in self._pending:
                self.replaced += 1
            self._pending[topic] = (frame, rx_ns)
            self.offered += 1
            if self._wake_pending or loop is None:
                return
            self._wake_pending = True
        try:
            loop.call_soon_threadsafe(self._broadcast)
        except RuntimeError:  # loop closed: shutting down
            pass

    def control(self, message: dict[str, Any]) -> None:
        """Send a control message (``{"op": ...}``) to every page (thread-safe)."""
        loop = self._loop
        if loop is not None:
            loop.call_soon_threadsafe(self._send_control, dict(message))

    # -- life cycle -----------------------------------------------------------------------------

    def start(self, timeout_s: float = 15.0) -> str:
        """Start the server thread; returns the URL once the port is bound (raises on failure)."""
        self._thread = threading.Thread(target=self._thread_main, name="stage-http", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise RuntimeError(f"stage web server did not start within {timeout_s} s")
        if self._error is not None:
            raise self._error
        return self.url

    def stop(self, timeout_s: float = 5.0) -> None:
        """Close every client and the server; joins the thread."""
        loop, stopping = self._loop, self._stopping
        if loop is not None and stopping is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(stopping.set)
            except RuntimeError:
                pass
        if self._thread is not None:
            self._thread.join(timeout_s)

    def _thread_main(self) -> None:
        loop = asyncio.new_event_loop()
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(self._serve())
        except BaseException as exc:
            if not self._ready.is_set():
                self._error = exc
                self._ready.set()
            else:
                log.exception("stage web server failed")
        finally:
            self._loop = None
            loop.close()

    async def _serve(self) -> None:
        app = web.Application(client_max_size=MAX_REQUEST_BYTES, middlewares=[self._guard])
        app.router.add_get("/", self._index)
        app.router.add_get("/index.html", self._index)
        app.router.add_get("/favicon.ico", _no_content)
        app.router.add_get("/ws", self._ws)
        app.router.add_get("/clock", self._clock)
        app.router.add_get("/creature.glb", self._glb)
        app.router.add_get("/creature.json", self._description)
        app.router.add_get("/clips/{name}.json", self._clip)
        app.router.add_get("/api/stats", self._stats)
        app.router.add_get("/api/events", self._events_get)
        app.router.add_get("/api/stages", self._stages)
        app.router.add_post("/api/control", self._control_post)
        app.router.add_post("/api/camera", self._camera_post)
        app.router.add_static("/app/", self.assets.web_dir, show_index=False)
        if self.assets.three_dir is not None:
            app.router.add_static("/vendor/three/", self.assets.three_dir, show_index=False)
        self._runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port, reuse_address=True)
        try:
            await site.start()
        except OSError as exc:
            await self._runner.cleanup()
            hint = " (another stage running? set port = 0 to pick a free one)" if self.port else ""
            raise RuntimeError(f"stage cannot listen on {self.host}:{self.port}: {exc.strerror}{hint}") from None
        port = self._runner.addresses[0][1]
        shown = _shown_host(self.host)
        self.url = f"http://{shown}:{port}/" + (f"?token={self.token}" if self.token else "")
        if not is_loopback(self.host):
            log.warning(
                "stage serves %s:%d beyond this machine (allow_remote = true): anyone on the "
                "network with the token can watch and drive it; open %s",
                self.host or "*", port, self.url,
            )
        self._stopping = asyncio.Event()
        self._loop = asyncio.get_running_loop()
        self._ready.set()
        watchdog = asyncio.create_task(self._watchdog())
        await self._stopping.wait()
        watchdog.cancel()
        for c in list(self._clients.values()):
            await self._drop(c, "server stopping", code=1001)
        await self._runner.cleanup()

    # -- access control (asyncio thread) --------------------------------------------------------

    def _origin_ok(self, request: web.Request) -> bool:
        origin = request.headers.get("Origin")
        if origin is None:
            return True  # not a browser's cross-origin request (curl, urllib, the tests)
        origin = origin.rstrip("/").lower()
        if origin in self.allowed_origins:
            return True
        host = request.headers.get("Host", "").lower()
        return bool(host) and origin in (f"http://{host}", f"https://{host}")

    def _host_ok(self, request: web.Request) -> bool:
        if not is_loopback(self.host):
            return True  # the token guards a LAN stage
        host = request.headers.get("Host", "")
        name = host.rsplit(":", 1)[0] if not host.endswith("]") else host
        return name.lower() in _LOOPBACK_NAMES

    def _token_ok(self, request: web.Request) -> bool:
        if not self.token:
            return True
        given = request.query.get("token") or request.cookies.get(TOKEN_COOKIE, "")
        auth = request.headers.get("Authorization", "")
        if not given and auth.lower().startswith("token "):
            given = auth[6:].strip()
        return hmac.compare_digest(given.encode(), self.token.encode())

    @web.middleware
    async def _guard(self, request: web.Request, handler: Callable[[web.Request], Any]) -> web.StreamResponse:
        """Origin, Host and token checks for every request; JSON only on POST."""
        if not self._host_ok(request):
            self.refused += 1
            raise web.HTTPForbidden(text=f"stage: Host {request.headers.get('Host', '')!r} is not this loopback stage")
        if not self._origin_ok(request):
            self.refused += 1
            log.warning("refused %s %s from Origin %s", request.method, request.path, request.headers.get("Origin"))
            raise web.HTTPForbidden(
                text="stage: cross-origin request refused (add the origin to allowed_origins in the stage config)"
            )
        if not self._token_ok(request):
            self.refused += 1
            raise web.HTTPForbidden(text="stage: access token missing or wrong (open the URL the stage printed)")
        if request.method == "POST" and request.content_type != "application/json":
            raise web.HTTPUnsupportedMediaType(text="stage: POST bodies must be Content-Type: application/json")
        response = await handler(request)
        if self.token and request.query.get("token") and not response.prepared:
            response.set_cookie(TOKEN_COOKIE, self.token, httponly=True, samesite="Strict", path="/")
        return response

    # -- relay (asyncio thread) -----------------------------------------------------------------

    def _broadcast(self) -> None:
        with self._lock:
            pending, self._pending = self._pending, {}
            self._wake_pending = False
        if not pending:
            return
        self.broadcasts += 1
        relay_ns = self.clock_ns()
        formats = {c.fmt for c in self._clients.values()}
        for topic, (frame, rx_ns) in pending.items():
            msg = frame_message(topic, frame, rx_ns, relay_ns)
            # Encoded once per format and kept: a page connecting later gets the current state.
            encoded = {fmt: _encode(fmt, msg) for fmt in formats | {"json"}}
            self._latest[topic] = encoded
            for c in self._clients.values():
                c.put(topic, encoded[c.fmt])

    def _send_control(self, message: dict[str, Any]) -> None:
        msg = {"type": "control", "server_ns": self.clock_ns(), **message}
        for c in self._clients.values():
            c.controls.append(_encode(c.fmt, msg))
            c.wake.set()

    async def _sender(self, c: _Client) -> None:
        loop = asyncio.get_running_loop()
        while not c.ws.closed:
            await c.wake.wait()
            c.wake.clear()
            while not c.ws.closed:
                if c.controls:
                    payload = c.controls.popleft()
                elif c.slots:
                    key = next(iter(c.slots))
                    payload = c.slots.pop(key)
                else:
                    break
                c.busy_since = loop.time()
                try:
                    if isinstance(payload, str):
                        await c.ws.send_str(payload)
                    else:
                        await c.ws.send_bytes(payload)
                except (ConnectionError, RuntimeError):
                    return
                finally:
                    c.busy_since = None
                c.sent += 1

    async def _watchdog(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(min(1.0, self.stall_timeout_s / 4))
            now = loop.time()
            for c in list(self._clients.values()):
                if c.busy_since is not None and now - c.busy_since > self.stall_timeout_s:
                    log.warning(
                        "client %d (%s) has not taken data for %.1f s: disconnecting it",
                        c.cid, c.peer, now - c.busy_since,
                    )
                    self.dropped_clients += 1
                    await self._drop(c, "stalled")

    async def _drop(self, c: _Client, why: str, code: int = 1008) -> None:
        self._clients.pop(c.cid, None)
        if c.transport is not None and c.busy_since is not None:
            c.transport.abort()  # a stalled peer would never take a close frame either
            return
        try:
            await asyncio.wait_for(c.ws.close(code=code, message=why.encode()), 1.0)
        except (TimeoutError, ConnectionError, RuntimeError):
            if c.transport is not None:
                c.transport.abort()

    # -- handlers -------------------------------------------------------------------------------

    async def _ws(self, request: web.Request) -> web.StreamResponse:
        fmt = request.query.get("format", "json")
        if fmt not in FORMATS:
            raise web.HTTPBadRequest(text=f"format must be one of {', '.join(FORMATS)}")
        ws = web.WebSocketResponse(
            compress=False, writer_limit=16384, heartbeat=None, max_msg_size=MAX_WS_MESSAGE_BYTES
        )
        await ws.prepare(request)
        transport = request.transport
        if transport is not None and self.sndbuf_bytes > 0:
            sock = transport.get_extra_info("socket")
            if sock is not None:
                # A small kernel send buffer bounds how stale a slow client's data can get.
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.sndbuf_bytes)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        cid = self._next_cid
        self._next_cid += 1
        peer = str(request.remote)
        c = _Client(cid, ws, fmt, peer, transport)  # type: ignore[arg-type]
        self._clients[cid] = c
        hello = {"type": "hello", "client": cid, "server_ns": self.clock_ns(), "format": fmt, **self.assets.hello}
        c.controls.append(_encode(fmt, hello))
        for topic, encoded in self._latest.items():
            c.put(topic, encoded.get(fmt) or _encode(fmt, json.loads(encoded["json"])))
        c.wake.set()
        sender = asyncio.create_task(self._sender(c))
        log.info("client %d connected from %s (%s)", cid, peer, fmt)
        try:
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    self._client_message(c, msg.data)
                elif msg.type == WSMsgType.BINARY:
                    try:
                        self._client_message(c, msgspec.msgpack.decode(msg.data))
                    except msgspec.DecodeError:
                        pass
                elif msg.type == WSMsgType.ERROR:
                    break
        finally:
            sender.cancel()
            self._clients.pop(cid, None)
            log.info("client %d disconnected", cid)
        return ws

    async def _clock(self, request: web.Request) -> web.StreamResponse:
        """Clock-offset pings only (the page's clock worker): answered at once, in order."""
        ws = web.WebSocketResponse(compress=False, heartbeat=None, max_msg_size=MAX_WS_MESSAGE_BYTES)
        await ws.prepare(request)
        async for msg in ws:
            if msg.type != WSMsgType.TEXT:
                continue
            try:
                t = json.loads(msg.data).get("t")
            except (ValueError, AttributeError):
                continue
            await ws.send_str(_json.encode({"type": "pong", "t": t, "server_ns": self.clock_ns()}).decode())
        return ws

    def _client_message(self, c: _Client, data: str | Any) -> None:
        """Messages from a page: clock pings and events (anything else is ignored)."""
        if isinstance(data, str):
            try:
                data = json.loads(data)
            except ValueError:
                return
        if not isinstance(data, dict):
            return
        kind = data.get("type")
        if kind == "ping":
            # Clock-offset handshake: the page sends its performance.now(), we answer with ours.
            pong = {"type": "pong", "t": data.get("t"), "server_ns": self.clock_ns()}
            c.controls.append(_encode(c.fmt, pong))
            c.wake.set()
        elif kind == "event":
            event = {"seq": self._event_seq + 1, "client": c.cid, "rx_ns": self.clock_ns(), **{k: v for k, v in data.items() if k != "type"}}
            try:
                size = len(_json.encode(event))
            except (TypeError, ValueError, OverflowError):
                size = MAX_EVENT_BYTES + 1
            if size > MAX_EVENT_BYTES:
                self.events_dropped += 1
                if self.events_dropped in (1, 10, 100) or self.events_dropped % 1000 == 0:
                    log.warning(
                        "page event of %d bytes from client %d dropped (limit MAX_EVENT_BYTES = %d; %d so far)",
                        size, c.cid, MAX_EVENT_BYTES, self.events_dropped,
                    )
                return
            self._event_seq += 1
            if len(self._events) == self._events.maxlen:
                self._event_bytes_total -= self._event_bytes.popleft()
            self._events.append(event)
            self._event_bytes.append(size)
            self._event_bytes_total += size
            while self._event_bytes_total > MAX_EVENT_STORE_BYTES and self._events:
                self._events.popleft()
                self._event_bytes_total -= self._event_bytes.popleft()

    async def _index(self, request: web.Request) -> web.StreamResponse:
        if self.assets.three_dir is None:
            return web.Response(text=_MISSING_THREE, content_type="text/html", status=503)
        return web.FileResponse(self.assets.web_dir / "index.html", headers={"Cache-Control": "no-cache"})

    async def _glb(self, request: web.Request) -> web.StreamResponse:
        return web.Response(body=self.assets.glb, content_type="model/gltf-binary")

    async def _description(self, request: web.Request) -> web.StreamResponse:
        return web.json_response(self.assets.description)

    async def _clip(self, request: web.Request) -> web.StreamResponse:
        clip = self.assets.clips.get(request.match_info["name"])
        if clip is None:
            raise web.HTTPNotFound(text=f"no clip {request.match_info['name']!r}; clips: {', '.join(self.assets.clips)}")
        return web.json_response(clip)

    def stats(self) -> dict[str, Any]:
        """Relay counters and per-client state (call from the asyncio thread or via /api/stats)."""
        now = asyncio.get_running_loop().time() if self._loop else 0.0
        return {
            "offered": self.offered,
            "replaced": self.replaced,
            "broadcasts": self.broadcasts,
            "dropped_clients": self.dropped_clients,
            "refused": self.refused,
            "events_dropped": self.events_dropped,
            "camera": self.camera.stats() if self.camera is not None else None,
            "clients": [c.stats(now) for c in self._clients.values()],
        }

    async def _stats(self, request: web.Request) -> web.StreamResponse:
        return web.json_response(self.stats())

    async def _events_get(self, request: web.Request) -> web.StreamResponse:
        try:
            since = int(request.query.get("since", "0"))
        except ValueError:
            raise web.HTTPBadRequest(text=f"since must be an integer event seq, not {request.query['since']!r}") from None
        return web.json_response([e for e in self._events if e["seq"] > since])

    def stages(self, request_host: str = "") -> list[dict[str, Any]]:
        """The stage services of this stack, this one included (``current``), by name.

        A peer's URL carries its access token only when this stage checks one too: a stage
        without a token would hand the other stages' tokens to anyone who can reach it. A peer
        bound to every interface is shown under the host name this request came by.
        """
        records = [dict(r) for r in (self._peers() if self._peers is not None else [])]
        if not any(r.get("name") == self.name for r in records):
            records.append({"name": self.name, "creature": self.assets.hello.get("creature", ""), "host": self.host})
        out = []
        for r in sorted(records, key=lambda r: str(r.get("name", ""))):
            current = r.get("name") == self.name
            url = self.url if current else _peer_url(
                str(r.get("url", "")), str(r.get("host", "")), request_host, keep_token=bool(self.token)
            )
            out.append({"name": r.get("name", ""), "creature": r.get("creature", ""), "url": url, "current": current})
        return out

    async def _stages(self, request: web.Request) -> web.StreamResponse:
        return web.json_response(self.stages(request.headers.get("Host", "")))

    async def _camera_post(self, request: web.Request) -> web.StreamResponse:
        """The camera view (a page showing it polls this): renews the request, answers the newest
        thumbnail and landmarks. POST with a JSON body, so the guard's Origin and Content-Type
        rules apply (a page from elsewhere cannot even switch the thumbnails on), and JSON, not an
        image, so no ``<img>`` of another site can show the camera."""
        await request.read()  # bounded by MAX_REQUEST_BYTES (413 beyond); the body says nothing yet
        if self.camera is None:
            return web.json_response({"ok": False, "why": "this stage has no run directory to find a camera in"})
        cam = self.camera
        loop = asyncio.get_running_loop()

        def look() -> dict[str, Any]:
            cam.request()
            out: dict[str, Any] = cam.latest()
            return out

        return web.json_response(await loop.run_in_executor(None, look), headers={"Cache-Control": "no-store"})

    async def _control_post(self, request: web.Request) -> web.StreamResponse:
        try:
            body = await request.json()
        except ValueError:
            raise web.HTTPBadRequest(text="control body must be a JSON object") from None
        if not isinstance(body, dict) or not isinstance(body.get("op"), str):
            raise web.HTTPBadRequest(text='control body must be a JSON object with an "op" string')
        self._send_control(body)
        return web.json_response({"ok": True, "clients": len(self._clients)})


def _shown_host(host: str) -> str:
    """The host to put in the printed URL (a wildcard bind is shown as loopback)."""
    if host in ("0.0.0.0", "", "::"):
        return "127.0.0.1"
    return f"[{host}]" if ":" in host else host


def _peer_url(url: str, bind_host: str, request_host: str, keep_token: bool) -> str:
    """Another stage's URL as this stage lists it (see :meth:`StageServer.stages`)."""
    parts = urllib.parse.urlsplit(url)
    query = urllib.parse.parse_qsl(parts.query, keep_blank_values=True)
    if not keep_token:
        query = [(k, v) for k, v in query if k != "token"]
    netloc = parts.netloc
    if bind_host in ("0.0.0.0", "", "::") and request_host and parts.port is not None:
        name = request_host.rsplit(":", 1)[0] if not request_host.endswith("]") else request_host
        netloc = f"{name}:{parts.port}"
    return urllib.parse.urlunsplit((parts.scheme, netloc, parts.path, urllib.parse.urlencode(query), ""))
