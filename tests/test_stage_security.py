"""The stage as a web server facing hostile pages and peers (issue 17 item 4).

The server runs alone (no bus, no browser): real HTTP and WebSocket on loopback.
"""

from __future__ import annotations

import asyncio
import json
import os
import urllib.error
import urllib.request
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import aiohttp
import pytest

from services.stage import server as srv
from services.stage.server import StageAssets, StageServer

WEB_DIR = Path(__file__).resolve().parents[1] / "services" / "stage" / "web"


def _assets() -> StageAssets:
    return StageAssets(
        web_dir=WEB_DIR, three_dir=None, glb=b"glTF", description={"creature": "x"}, clips={},
        hello={"creature": "x", "dof_set": "x-0", "topics": []},
    )


@pytest.fixture
def stage() -> Iterator[StageServer]:
    s = StageServer(_assets(), host="127.0.0.1", port=0)
    s.start()
    try:
        yield s
    finally:
        s.stop()


def _base(s: StageServer) -> str:
    return s.url.split("?", 1)[0]


def http(url: str, body: bytes | None = None, headers: dict[str, str] | None = None) -> tuple[int, bytes]:
    req = urllib.request.Request(url, data=body, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def control(s: StageServer, headers: dict[str, str], body: dict[str, Any] | None = None) -> int:
    data = json.dumps(body or {"op": "prompt", "text": "hi"}).encode()
    return http(_base(s) + "api/control", data, headers)[0]


def test_control_from_another_origin_is_refused(stage: StageServer) -> None:
    evil = {"Content-Type": "application/json", "Origin": "http://evil.example"}
    assert control(stage, evil) == 403
    assert control(stage, evil, {"op": "live", "live": False}) == 403
    assert control(stage, evil, {"op": "reload"}) == 403
    port = stage.url.rsplit(":", 1)[1].strip("/")
    same = {"Content-Type": "application/json", "Origin": f"http://127.0.0.1:{port}"}
    assert control(stage, same) == 200
    assert control(stage, {"Content-Type": "application/json"}) == 200  # no Origin: not a browser page


def test_control_needs_a_json_content_type(stage: StageServer) -> None:
    # A no-cors fetch may only send text/plain, form or multipart bodies.
    for ct in ("text/plain", "application/x-www-form-urlencoded", "multipart/form-data; boundary=x"):
        assert control(stage, {"Content-Type": ct}) == 415, ct


def test_dns_rebinding_host_is_refused(stage: StageServer) -> None:
    port = stage.url.rsplit(":", 1)[1].strip("/")
    assert http(_base(stage) + "api/stats", headers={"Host": f"evil.example:{port}"})[0] == 403
    assert http(_base(stage) + "api/stats", headers={"Host": f"localhost:{port}"})[0] == 200


def test_the_app_registers_only_coroutine_handlers() -> None:
    """aiohttp deprecates bare-function handlers and warned on every stage start (the favicon's
    lambda); the favicon is a 204 with no body."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")  # the server thread's warnings land here too (global)
        s = StageServer(_assets(), host="127.0.0.1", port=0)
        s.start()
        try:
            assert http(_base(s) + "favicon.ico") == (204, b"")
        finally:
            s.stop()
    assert not [w for w in caught if issubclass(w.category, DeprecationWarning)], [str(w.message) for w in caught]


def test_bad_since_is_400_with_a_message(stage: StageServer) -> None:
    code, body = http(_base(stage) + "api/events?since=abc")
    assert code == 400
    assert b"since" in body


def _ws(url: str, origin: str | None, fn: Any) -> Any:
    async def run() -> Any:
        headers = {"Origin": origin} if origin else {}
        async with aiohttp.ClientSession() as session, session.ws_connect(url, headers=headers, max_msg_size=0) as ws:
            return await fn(ws)

    return asyncio.run(run())


def test_websocket_from_another_origin_is_refused(stage: StageServer) -> None:
    url = _base(stage).replace("http", "ws") + "ws"

    async def hello(ws: aiohttp.ClientWebSocketResponse) -> Any:
        return (await ws.receive(timeout=5)).json()

    with pytest.raises(aiohttp.WSServerHandshakeError) as e:
        _ws(url, "http://evil.example", hello)
    assert e.value.status == 403
    port = stage.url.rsplit(":", 1)[1].strip("/")
    assert _ws(url, f"http://127.0.0.1:{port}", hello)["type"] == "hello"


def test_allowed_origins_are_let_in() -> None:
    s = StageServer(_assets(), port=0, allowed_origins=["http://obs.local:9000"])
    s.start()
    try:
        headers = {"Content-Type": "application/json", "Origin": "http://obs.local:9000"}
        assert control(s, headers) == 200
        assert control(s, {**headers, "Origin": "http://obs.local:9001"}) == 403
    finally:
        s.stop()


def test_websocket_messages_and_stored_events_are_bounded(stage: StageServer) -> None:
    url = _base(stage).replace("http", "ws") + "ws"

    async def big(ws: aiohttp.ClientWebSocketResponse) -> Any:
        await ws.receive(timeout=5)  # hello
        await ws.send_str(json.dumps({"type": "event", "pad": "x" * (srv.MAX_WS_MESSAGE_BYTES + 10)}))
        while True:
            msg = await ws.receive(timeout=5)
            if msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.CLOSING):
                return ws.close_code

    assert _ws(url, None, big) == 1009  # message too big

    async def many(ws: aiohttp.ClientWebSocketResponse) -> Any:
        await ws.receive(timeout=5)
        pad = "x" * (srv.MAX_EVENT_BYTES - 200)
        for i in range(3 * srv.MAX_EVENT_STORE_BYTES // srv.MAX_EVENT_BYTES):
            await ws.send_str(json.dumps({"type": "event", "event": "e", "i": i, "pad": pad}))
        await ws.send_str(json.dumps({"type": "event", "event": "over", "pad": "y" * srv.MAX_EVENT_BYTES}))
        await ws.send_str(json.dumps({"type": "event", "event": "last"}))
        await asyncio.sleep(0.3)
        return None

    _ws(url, None, many)
    code, body = http(_base(stage) + "api/events")
    assert code == 200
    events = json.loads(body)
    assert len(body) <= srv.MAX_EVENT_STORE_BYTES + 4096
    assert events[-1]["event"] == "last"
    assert not any(e["event"] == "over" for e in events)
    stats = json.loads(http(_base(stage) + "api/stats")[1])
    assert stats["events_dropped"] == 1


def test_control_body_size_is_bounded(stage: StageServer) -> None:
    body = {"op": "prompt", "text": "x" * (srv.MAX_REQUEST_BYTES + 1)}
    assert control(stage, {"Content-Type": "application/json"}, body) == 413


def test_a_non_loopback_host_needs_an_opt_in() -> None:
    with pytest.raises(ValueError, match="allow_remote"):
        StageServer(_assets(), host="0.0.0.0", port=0)


def test_a_remote_stage_needs_the_token(caplog: pytest.LogCaptureFixture) -> None:
    s = StageServer(_assets(), host="0.0.0.0", port=0, allow_remote=True)
    with caplog.at_level("WARNING", logger="services.stage"):
        s.start()
    try:
        assert "?token=" in s.url and len(s.token) >= 24
        assert any("token" in r.getMessage() and "network" in r.getMessage() for r in caplog.records)
        base = _base(s)
        assert http(base + "api/stats")[0] == 403
        assert http(base + "api/stats?token=wrong")[0] == 403
        assert http(base + f"api/stats?token={s.token}")[0] == 200
        assert http(base + "api/stats", headers={"Authorization": f"token {s.token}"})[0] == 200
        assert http(base + "api/stats", headers={"Cookie": f"{srv.TOKEN_COOKIE}={s.token}"})[0] == 200
        assert control(s, {"Content-Type": "application/json"}) == 403
        # The first visit with ?token= sets the cookie the page's own requests then carry.
        req = urllib.request.Request(base + f"creature.json?token={s.token}")
        with urllib.request.urlopen(req, timeout=5) as r:
            assert srv.TOKEN_COOKIE in (r.headers.get("Set-Cookie") or "")
    finally:
        s.stop()


def test_stage_config_takes_the_access_keys() -> None:
    import msgspec

    from services.stage.node import StageConfig

    c = msgspec.convert({"creature": "mammoth", "allowed_origins": ["http://a:1"], "allow_remote": True, "token": "t"}, StageConfig)
    assert c.allow_remote and c.allowed_origins == ["http://a:1"]


def test_stage_list_follows_the_access_rules() -> None:
    """``GET /api/stages``: same-origin and token checks as every endpoint; a stage without a
    token lists the others' URLs without theirs; a peer on every interface under the request's host."""
    peers = [
        {"name": "a", "creature": "mammoth", "url": "http://127.0.0.1:1/", "host": "127.0.0.1"},
        {"name": "b", "creature": "spider", "url": "http://192.0.2.7:2/?token=secret", "host": "192.0.2.7"},
        {"name": "c", "creature": "fox", "url": "http://127.0.0.1:3/?token=other", "host": "0.0.0.0"},
    ]
    open_stage = StageServer(_assets(), port=0, name="a", peers=lambda: peers)
    guarded = StageServer(_assets(), port=0, name="a", peers=lambda: peers, token="mine")
    for s in (open_stage, guarded):
        s.start()
    try:
        code, body = http(_base(open_stage) + "api/stages")
        assert code == 200
        got = json.loads(body)
        assert [(e["name"], e["current"]) for e in got] == [("a", True), ("b", False), ("c", False)]
        assert got[0]["url"] == open_stage.url  # this stage: its own URL
        assert got[1]["url"] == "http://192.0.2.7:2/" and got[2]["url"] == "http://127.0.0.1:3/"
        port = open_stage.url.rsplit(":", 1)[1].strip("/")
        assert http(_base(open_stage) + "api/stages", headers={"Origin": "http://evil.example"})[0] == 403
        got = json.loads(http(_base(open_stage) + "api/stages", headers={"Host": f"localhost:{port}"})[1])
        assert got[2]["url"] == "http://localhost:3/"
        assert http(_base(guarded) + "api/stages")[0] == 403  # no token
        got = json.loads(http(guarded.url.replace("/?", "/api/stages?"))[1])
        assert got[1]["url"] == "http://192.0.2.7:2/?token=secret" and got[2]["url"] == "http://127.0.0.1:3/?token=other"
    finally:
        for s in (open_stage, guarded):
            s.stop()


# -- the camera view (POST /api/camera) ------------------------------------------------------------


def _preview(grab_ns: int, jpeg: str = "/9j/4AAQSkZJRg==", **kw: Any) -> bytes:
    rec = {"v": 1, "index": 7, "grab_ns": grab_ns, "width": 640, "height": 480, "thumb_width": 240,
           "thumb_height": 180, "found": True, "landmarks": [[0.5, 0.5, 0.9]] * 33, "jpeg": jpeg, **kw}
    return json.dumps(rec).encode()


def test_camera_view_obeys_the_access_rules(tmp_path: Path) -> None:
    """The camera image is the performer's: same Origin, JSON POST and token rules as the control
    API, so a page from elsewhere can neither read it nor switch the thumbnails on."""
    import time

    from hw.sources.webcam import preview_paths
    from services.stage.camera import CameraView

    record, want = preview_paths(tmp_path)
    record.write_bytes(_preview(time.monotonic_ns()))
    open_stage = StageServer(_assets(), port=0, camera=CameraView(tmp_path))
    guarded = StageServer(_assets(), port=0, token="mine", camera=CameraView(tmp_path))
    for s in (open_stage, guarded):
        s.start()
    try:
        url = _base(open_stage) + "api/camera"
        port = open_stage.url.rsplit(":", 1)[1].strip("/")
        js = {"Content-Type": "application/json"}
        assert http(url, b"{}", {**js, "Origin": "http://evil.example"})[0] == 403
        assert not want.exists()  # refused before it could ask the worker for anything
        assert http(url, b"{}", {"Content-Type": "text/plain"})[0] == 415  # a no-cors form or beacon
        assert http(url)[0] == 405  # GET: an <img> or <script> of another site gets nothing
        assert http(url, b"{}", {**js, "Host": f"evil.example:{port}"})[0] == 403  # DNS rebinding
        assert http(url, b"x" * (srv.MAX_REQUEST_BYTES + 1), js)[0] == 413
        code, body = http(url, b"{}", {**js, "Origin": f"http://127.0.0.1:{port}"})
        assert code == 200
        got = json.loads(body)
        assert got["ok"] and got["index"] == 7 and len(got["landmarks"]) == 33 and 0 <= got["age_ms"] < 5000
        assert want.exists() and want.stat().st_mode & 0o777 == 0o600  # the request for the worker
        assert http(_base(guarded) + "api/camera", b"{}", js)[0] == 403  # no token
        assert http(_base(guarded) + "api/camera", b"{}", {**js, "Authorization": "token mine"})[0] == 200
        stats = json.loads(http(_base(open_stage) + "api/stats")[1])
        assert stats["camera"]["served"] == 1 and stats["camera"]["requests"] == 1
    finally:
        for s in (open_stage, guarded):
            s.stop()
    nocam = StageServer(_assets(), port=0)
    nocam.start()
    try:
        code, body = http(_base(nocam) + "api/camera", b"{}", {"Content-Type": "application/json"})
        assert code == 200 and json.loads(body)["ok"] is False
    finally:
        nocam.stop()


def test_camera_records_are_validated_and_bounded(tmp_path: Path) -> None:
    """A damaged, foreign, oversized or stale record is not passed on (the run directory is
    private, but the stage hands nothing to a browser it has not checked)."""
    import time

    from hw.sources.webcam import PREVIEW_MAX_BYTES, preview_paths
    from services.stage.camera import CameraView

    now = time.monotonic_ns()
    view = CameraView(tmp_path, namespace="p1")
    assert not view.latest()["ok"] and "no camera image yet" in view.latest()["why"]
    record, _ = preview_paths(tmp_path, "p1")
    plain, _ = preview_paths(tmp_path, "")
    plain.write_bytes(_preview(now))  # a capture with one stream per performer writes it unprefixed
    assert view.latest()["ok"]
    for bad, why in [
        (b"{not json", "unreadable"),
        (_preview(now, jpeg="PHN2Zz4="), "not a JPEG"),  # an SVG, say
        (_preview(now, thumb_width=5000), "unreadable"),  # beyond PREVIEW_MAX_SIZE
        (_preview(now, extra="x"), "unreadable"),
        (_preview(now, landmarks=[[0.1, 0.2, 0.3]] * 34), "unreadable"),
        (_preview(now, jpeg="/9j/" + "A" * PREVIEW_MAX_BYTES), "larger than"),
    ]:
        record.write_bytes(bad)
        os.utime(record, (time.time() + 5, time.time() + 5))  # the newest of the two
        got = view.latest()
        assert not got["ok"] and why in got["why"], (bad[:60], got)
    record.write_bytes(_preview(now - 5 * 10**9))
    os.utime(record, (time.time() + 5, time.time() + 5))
    got = view.latest()
    assert not got["ok"] and "old" in got["why"]
    assert view.refused == 6
