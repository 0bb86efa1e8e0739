"""The stage in a real browser: Debian chromium (SwiftShader WebGL2) driven by Playwright.

One stage service runs as a real process (``python -m services.node``) for the module, fed by a
:class:`~services.runtime.bus.Bus` publisher in the test process; pages load from it as a
performer's browser would. Chromium is not optional: without it this file fails and says how to
install it (``make test`` does).
"""

from __future__ import annotations

import io
import itertools
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest

from protocol import frames as f
from puppetry.creatures import load_creature
from puppetry.rig.dofs import dof_set_id
from services.runtime.bus import Bus
from services.runtime.config import NodeSpec
from services.stage.node import WEB_DIR
from tests.helpers import short_run_dir, wait_for

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
W, H = 640, 360
BG = np.array([0x1D, 0x21, 0x27])  # the page's opaque background
CREATURE = "mammoth"


def _require_browser() -> Any:
    if not CHROMIUM.exists():
        pytest.fail(
            f"Debian chromium is missing ({CHROMIUM}): install it with "
            "`apt-get update && apt-get install -y chromium` (make test does this)",
            pytrace=False,
        )
    try:
        from playwright.sync_api import sync_playwright
    except ModuleNotFoundError:
        pytest.fail(
            "the Python package playwright is missing: `.venv/bin/pip install -e '.[dev]'` "
            "(never `playwright install`: the tests use Debian's chromium)",
            pytrace=False,
        )
    if not (WEB_DIR / "node_modules" / "three" / "build" / "three.module.js").exists():
        pytest.fail("three.js is missing: run `npm ci --prefix services/stage/web`", pytrace=False)
    return sync_playwright


class Stage:
    """The stage service process plus a publisher on its bus."""

    def __init__(self, run_dir: Path, name: str = "stage", creature: str = CREATURE, url_file: bool = True) -> None:
        self.run_dir = run_dir
        self.name = name
        self.creature_name = creature
        self.use_url_file = url_file  # False: the stage writes its run directory's files itself
        self.proc: subprocess.Popen[bytes] | None = None
        self.url = ""
        self.port = 0
        self.bus = Bus("pub" if name == "stage" else f"pub-{name}", run_dir, [])
        self.creature = load_creature(creature)
        self.dof_set = dof_set_id(self.creature.name, self.creature.dof_names)
        self.seq = 0
        self.skel_seq = 0

    def start(self, port: int = 0) -> None:
        # 4 s: a server held up by a stalled client would hold every page's poses about that long,
        # well clear of what a slow spell of the VM does to a software-GL page (gaps up to 1.3 s).
        config: dict[str, Any] = {"creature": self.creature_name, "port": port, "stall_timeout_s": 4.0}
        if self.use_url_file:
            url_file = self.run_dir / "stage.url"
            config["url_file"] = str(url_file)
        else:
            url_file = self.run_dir / f"stage-{self.name}.url"
        url_file.unlink(missing_ok=True)
        spec = NodeSpec(name=self.name, type="stage", run_dir=str(self.run_dir), config=config)
        path = self.run_dir / f"{self.name}.spec.json"
        path.write_bytes(msgspec.json.encode(spec))
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.node", str(path)],
            stdout=subprocess.DEVNULL,
            stderr=open(self.run_dir / f"{self.name}.log", "ab"),  # noqa: SIM115 - the child owns it
        )
        wait_for(url_file.exists, timeout_s=20, what=f"{url_file.name} written")
        self.url = url_file.read_text().strip()
        self.port = int(self.url.rsplit(":", 1)[1].strip("/"))
        missing = self.bus.wait_for_subscribers({"creature.pose": 1, "capture.skeleton": 1}, 10.0)
        assert not missing, f"stage did not subscribe: {missing}"

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)
        self.proc = None

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.proc = None

    def pose(self, values: np.ndarray) -> int:
        now = time.monotonic_ns()
        seq = self.seq
        self.bus.publish(
            "creature.pose",
            f.CreaturePose(seq=seq, t_ns=now, src_t_ns=now, dof_set=self.dof_set, values=[float(v) for v in values]),
        )
        self.seq += 1
        return seq

    def skeleton(self, phase: float = 0.0) -> int:
        now = time.monotonic_ns()
        pos = np.array(
            [[0, 1.75, 2.5], [0, 1.5, 2.5], [-0.2, 1.45, 2.5], [0.2, 1.45, 2.5], [-0.25, 1.15, 2.5],
             [0.25, 1.15, 2.5], [-0.25, 0.9, 2.4], [0.25, 0.9 + 0.3 * np.sin(phase), 2.4],
             [0, 1.2, 2.5], [-0.1, 0.95, 2.5], [0.1, 0.95, 2.5], [-0.1, 0.5, 2.5], [0.1, 0.5, 2.5],
             [-0.1, 0.05, 2.5], [0.1, 0.05, 2.5]]
        )
        seq = self.skel_seq
        self.bus.publish(
            "capture.skeleton",
            f.Skeleton(seq=seq, t_ns=now, src_t_ns=now, pos=[float(v) for v in pos.reshape(-1)], conf=[1.0] * 15, flags=f.SKEL_TRACKED),
        )
        self.skel_seq += 1
        return seq

    def api(self, path: str, body: dict[str, Any] | None = None) -> Any:
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.url + path.lstrip("/"), data=data, headers={"Content-Type": "application/json"})
        with urllib.request.urlopen(req, timeout=5) as r:
            return json.loads(r.read())


@pytest.fixture(scope="module")
def stage() -> Iterator[Stage]:
    with short_run_dir() as d:
        s = Stage(d)
        try:
            s.start()
            yield s
        finally:
            s.stop()
            s.bus.close()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    sync_playwright = _require_browser()
    with sync_playwright() as pw:
        # launch() gives every browser a fresh temporary profile (user data dir).
        b = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


def open_page(browser: Any, stage: Stage, query: str = "") -> Any:
    page = browser.new_page(viewport={"width": W, "height": H})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(stage.url + query)
    page.wait_for_function("window.stageStats && (window.stageStats.ready || window.stageStats.error)", timeout=20000)
    assert page.evaluate("stageStats.error") is None, page.evaluate("stageStats.error")
    page.wait_for_function("stageStats.connected && stageStats.clockOffsetMs !== null", timeout=10000)
    assert not errors, errors
    page.errors = errors  # type: ignore[attr-defined]
    return page


def show(page: Any, stage: Stage, values: np.ndarray) -> None:
    """Publish ``values`` and wait until the page has drawn it (two frames after applying)."""
    seq = stage.pose(values)
    page.wait_for_function(f"stageStats.lastAppliedSeq >= {seq}", timeout=10000)
    frames = page.evaluate("stageStats.frames")
    page.wait_for_function(f"stageStats.frames >= {frames + 2}", timeout=10000)


def shot(page: Any, **kw: Any) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(page.screenshot(**kw))))


def projected_bbox(page: Any, stage: Stage, values: np.ndarray) -> tuple[float, float, float, float]:
    """Screen bbox (x0, y0, x1, y1) of the creature skinned in Python, through the page's camera."""
    cam = page.evaluate("stage.cameraInfo()")
    view = np.array(cam["view"]).reshape(4, 4).T
    proj = np.array(cam["proj"]).reshape(4, 4).T
    verts = stage.creature.skin(values)
    clip = np.c_[verts, np.ones(len(verts))] @ (proj @ view).T
    ndc = clip[:, :3] / clip[:, 3:4]
    x = (ndc[:, 0] + 1) / 2 * cam["width"]
    y = (1 - ndc[:, 1]) / 2 * cam["height"]
    return float(x.min()), float(y.min()), float(x.max()), float(y.max())


def mask_bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    ys, xs = np.nonzero(mask)
    return int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1


# -- tests -------------------------------------------------------------------------------------


def test_page_loads_with_webgl2_and_the_rig(browser: Any, stage: Stage) -> None:
    page = open_page(browser, stage)
    st = page.evaluate("({w: stageStats.webgl2, r: stageStats.renderer, c: stageStats.creature, d: stageStats.dofSet})")
    assert st["w"] is True and st["r"]
    assert st["c"] == CREATURE and st["d"] == stage.dof_set
    # Served from node_modules, pinned in package.json: the page's three is that version.
    pinned = json.loads((WEB_DIR / "package.json").read_text())["dependencies"]["three"]
    rev = page.evaluate("import('three').then(t => t.REVISION)")
    assert pinned.split(".")[1] == rev
    page.close()


def test_dof_values_pose_the_bones_as_the_python_rig_does(browser: Any, stage: Stage) -> None:
    page = open_page(browser, stage, "?hud=0")
    c = stage.creature
    rng = np.random.default_rng(3)
    values = c.lower() + rng.uniform(0.1, 0.9, c.num_dofs) * (c.upper() - c.lower())
    page.evaluate("v => stage.setLive(false) || stage.applyPose(v)", [float(v) for v in values])
    got = np.array(page.evaluate("stage.jointGlobals()")).reshape(-1, 4, 4).transpose(0, 2, 1)
    want = c.global_transforms(values)
    np.testing.assert_allclose(got, want, atol=2e-5)
    page.close()


def test_poses_arrive_and_are_applied(browser: Any, stage: Stage) -> None:
    page = open_page(browser, stage)
    before = page.evaluate("stageStats.posesApplied")
    rest = stage.creature.rest_values()
    last = -1
    # 40 poses at 60 Hz, then on until the page has applied 5 of them (bounded): how many a page
    # applies in a given time is its software-GL render rate, which a slow spell of the VM cut to
    # a few a second (4 in 0.7 s once), not what this test is about.
    i = 0
    t0 = time.monotonic()
    while i < 40 or (page.evaluate("stageStats.posesApplied") - before < 5 and time.monotonic() - t0 < 20.0):
        v = rest.copy()
        v[1] += 0.2 * np.sin(i / 5)
        last = stage.pose(v)
        stage.skeleton(i / 5)
        i += 1
        time.sleep(1 / 60)
    page.wait_for_function(f"stageStats.lastAppliedSeq === {last}", timeout=10000)
    st = page.evaluate("({a: stageStats.posesApplied, s: stageStats.lastSeq, k: stageStats.skeletonsApplied, l: stageStats.poseLog.slice(-5)})")
    assert st["s"] == last
    assert st["a"] - before >= 5  # newest-only: fewer than sent is fine, but they keep coming
    assert st["k"] > 0
    for e in st["l"]:  # stage-clock timestamps in causal order, latency plausible
        assert e["src"] <= e["rx"] <= e["relay"] and e["arrive"] <= e["apply"] + 0.2
        assert 0 < e["apply"] - e["src"] < 1000
    page.close()


def test_screenshot_has_the_creature_where_the_rig_puts_it(browser: Any, stage: Stage) -> None:
    page = open_page(browser, stage, "?hud=0&skeleton=0&grid=0")
    c = stage.creature
    rest = c.rest_values()
    show(page, stage, rest)
    a = shot(page)[..., :3].astype(int)
    mask_a = np.abs(a - BG).max(axis=2) > 8
    pa = projected_bbox(page, stage, rest)
    assert np.allclose(mask_bbox(mask_a), pa, atol=3), (mask_bbox(mask_a), pa)
    assert mask_a.mean() > 0.05  # the creature fills a real part of the view
    # A large DOF change: every DOF near its upper limit.
    posed = c.lower() + 0.95 * (c.upper() - c.lower())
    show(page, stage, posed)
    b = shot(page)[..., :3].astype(int)
    mask_b = np.abs(b - BG).max(axis=2) > 8
    pb = projected_bbox(page, stage, posed)
    assert np.allclose(mask_bbox(mask_b), pb, atol=3), (mask_bbox(mask_b), pb)
    changed = (np.abs(a - b).max(axis=2) > 8).mean()
    assert changed > 0.02, changed
    # Same pose again -> the same picture (rendering is deterministic here).
    show(page, stage, rest)
    assert (np.abs(shot(page)[..., :3].astype(int) - a).max(axis=2) > 8).mean() < 0.001
    page.close()


def test_transparent_mode_has_transparent_pixels(browser: Any, stage: Stage) -> None:
    page = open_page(browser, stage, "?transparent=1&hud=0&grid=0&skeleton=0")
    rest = stage.creature.rest_values()
    show(page, stage, rest)
    img = shot(page, omit_background=True)
    assert img.shape[2] == 4
    alpha = img[..., 3]
    x0, y0, x1, y1 = projected_bbox(page, stage, rest)
    outside = np.ones_like(alpha, dtype=bool)
    outside[max(0, int(y0) - 2): int(y1) + 3, max(0, int(x0) - 2): int(x1) + 3] = False
    assert (alpha[outside] == 0).mean() > 0.99  # the background is see-through
    assert (alpha == 255).mean() > 0.05  # the creature is opaque
    page.close()


def _skeleton_shown(page: Any, stage: Stage) -> dict[str, Any]:
    seq = stage.skeleton(0.0)
    page.wait_for_function(f"stageStats.lastSkeletonSeq >= {seq} && stageStats.skeletonsApplied > 0", timeout=10000)
    frames = page.evaluate("stageStats.frames")
    page.wait_for_function(f"stageStats.frames >= {frames + 2}", timeout=10000)
    info: dict[str, Any] = page.evaluate("stage.skeletonInfo()")
    return info


def test_skeleton_stands_beside_the_creature_at_a_readable_scale(browser: Any, stage: Stage) -> None:
    page = open_page(browser, stage, "?hud=0")
    info = _skeleton_shown(page, stage)
    c, j = info["creature"], info["joints"]
    height = c["max"][1] - c["min"][1]
    # Beside it (clear of its bounding box on +x), not on its foot, feet on its floor...
    assert j["min"][0] > c["max"][0], info
    assert c["min"][2] <= info["torso"][2] <= c["max"][2], info
    assert abs(j["min"][1] - min(0.0, c["min"][1])) < 0.02, info
    # ...and about as tall as the creature (the test performer is 1.7 m), never below life size.
    assert 0.6 * height < j["max"][1] - j["min"][1] < 1.1 * height, info
    assert info["scale"] >= 1.0
    page.close()


def test_transparent_mode_hides_the_grid_unless_asked(browser: Any, stage: Stage) -> None:
    for query, grid in (("", True), ("?transparent=1", False), ("?transparent=1&grid=1", True), ("?grid=0", False)):
        page = open_page(browser, stage, query)
        assert page.evaluate("stageStats.grid") is grid, query
        page.close()


def test_skeleton_keeps_an_outline_on_a_light_background(browser: Any, stage: Stage) -> None:
    page = open_page(browser, stage, "?transparent=1&hud=0")
    info = _skeleton_shown(page, stage)
    cam = page.evaluate("stage.cameraInfo()")
    view = np.array(cam["view"]).reshape(4, 4).T
    proj = np.array(cam["proj"]).reshape(4, 4).T
    corners = np.array([[x, y, z, 1.0] for x in (info["joints"]["min"][0], info["joints"]["max"][0])
                        for y in (info["joints"]["min"][1], info["joints"]["max"][1])
                        for z in (info["joints"]["min"][2], info["joints"]["max"][2])])
    clip = corners @ (proj @ view).T
    ndc = clip[:, :2] / clip[:, 3:4]
    xs = (ndc[:, 0] + 1) / 2 * cam["width"]
    ys = (1 - ndc[:, 1]) / 2 * cam["height"]
    img = shot(page, omit_background=True).astype(int)  # RGBA; see-through where nothing is drawn
    x0, x1 = max(0, int(xs.min()) - 4), int(xs.max()) + 5
    y0, y1 = max(0, int(ys.min()) - 4), int(ys.max()) + 5
    region = img[y0:y1, x0:x1]
    drawn = region[..., 3] == 255
    dark = drawn & (region[..., :3].max(axis=2) < 50)
    light = drawn & (region[..., :3].min(axis=2) > 120)
    # The skeleton is drawn there, light bones and joints edged with dark outline pixels: on a
    # white page it still stands out (and on the dark stage the light part does).
    assert light.sum() > 150 and dark.sum() > 150, (light.sum(), dark.sum())
    page.close()


def test_hud_shows_calibration_and_explains_w_and_the_bars(browser: Any, stage: Stage) -> None:
    missing = stage.bus.wait_for_subscribers({"classify.state": 1}, 10.0)
    assert not missing, missing
    page = open_page(browser, stage)
    legend = page.inner_text("#hud-legend")
    assert "w:" in legend and "direct mapping" in legend and "active cycle" in legend and "threshold" in legend
    for seq, (calibrating, as_, text) in enumerate([
        (True, "", "calibrating\u2026 stand still"),
        (False, "auto", "calibrated as auto"),
        (True, "auto", "calibrating\u2026 stand still (now: auto)"),
        (False, "kid", "calibrated as kid"),
    ]):
        stage.bus.publish("classify.state", f.ClassifierState(
            seq=seq, classes=["walk", "ear_flap"], fill=[0.2, 0.6], active=1, weight=0.5,
            calibrating=calibrating, calibrated_as=as_))
        page.wait_for_function(f"stageStats.lastStateSeq >= {seq}", timeout=10000)
        assert page.inner_text("#hud-cal").startswith(text), (page.inner_text("#hud-cal"), text)
    page.close()
    page = open_page(browser, stage, "?legend=0")
    assert not page.is_visible("#hud-legend")
    page.close()


def test_control_messages_reach_the_page_and_events_come_back(browser: Any, stage: Stage) -> None:
    page = open_page(browser, stage)
    assert stage.api("/api/control", {"op": "prompt", "text": "walk like a mammoth"})["clients"] >= 1
    page.wait_for_function("document.getElementById('prompt').textContent === 'walk like a mammoth'", timeout=5000)
    stage.api("/api/control", {"op": "play_clip", "name": "ear_flap"})
    page.wait_for_function("stageStats.clip === 'ear_flap'", timeout=5000)
    wait_for(lambda: any(e["event"] == "clip_start" and e["clip"] == "ear_flap" for e in stage.api("/api/events")), what="clip_start event")
    page.wait_for_function("stageStats.clip === null", timeout=5000)  # 48 frames at 30 fps
    page.close()


def _stalled_ws_client(port: int) -> socket.socket:
    """A WebSocket client that handshakes and then never reads."""
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(("127.0.0.1", port))
    s.sendall(
        b"GET /ws HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
    )
    return s


#: Poses each page must have applied before the stalled-client test reads its medians.
MIN_APPLIED = 10


def test_two_pages_receive_and_a_stalled_client_does_not_slow_them(browser: Any, stage: Stage) -> None:
    pages = [open_page(browser, stage, "?hud=0"), open_page(browser, stage, "?hud=0")]
    stalled = _stalled_ws_client(stage.port)
    try:
        wait_for(lambda: len(stage.api("/api/stats")["clients"]) >= 3, what="three clients")
        rest = stage.creature.rest_values()
        # 3 s at 100 Hz of poses and skeletons: more than the stalled socket can buffer (about
        # 200 kB with the kernel's and asyncio's buffers). A loaded machine publishes fewer in
        # 3 s, and its pages render fewer, so go on until the stall has shown and each page
        # has applied enough of these poses for the medians below (bounded).
        t0 = time.monotonic()
        n = 0
        stall_seen = False
        applied = 0
        first = -1
        while (elapsed := time.monotonic() - t0) < 3.0 or (
            (not stall_seen or applied < MIN_APPLIED) and elapsed < 20.0
        ):
            v = rest.copy()
            v[0] += 0.05 * np.sin(n / 10)
            last = stage.pose(v)
            first = last if first < 0 else first
            stage.skeleton(n / 10)
            n += 1
            time.sleep(0.01)
            if n % 25 == 0:
                clients = stage.api("/api/stats")["clients"]
                stall_seen = stall_seen or any(c["stalled_s"] > 0.3 for c in clients)
                applied = min(p.evaluate(f"stageStats.poseLog.filter(e => e.seq >= {first}).length")
                              for p in pages)
        assert stall_seen, "the raw client never stalled: the test did not test anything"
        for p in pages:
            p.wait_for_function(f"stageStats.lastAppliedSeq === {last}", timeout=10000)
            # This test's n poses only: seq last - n is the previous test's final pose, which the
            # stage hands a new page on connect, possibly before its clock handshake (arrive null).
            log = p.evaluate(f"stageStats.poseLog.filter(e => e.seq > {last - n})")
            # Enough poses for the medians below; that they kept coming through the stall is the
            # gap bound further down. How many a page applies is its render rate (newest-only
            # per page): two software-GL pages with the outlined meshes on 2 cores measured
            # 21-28 in CI-like runs, so a count near the publish rate would test the renderer.
            assert len(log) >= MIN_APPLIED, len(log)
            relay = sorted(e["relay"] - e["rx"] for e in log)
            deliver = sorted(e["arrive"] - e["relay"] for e in log)
            assert relay[len(relay) // 2] < 5.0, relay  # the service side stays fast
            # A server blocked on the stalled socket would hold these pages' poses back for up to
            # stall_timeout_s (4 s). What is left is the page's own main thread: a message waits
            # for the frame being rendered (two software-GL pages share 2 cores with the test),
            # a few tens of ms (CI measured a 65 ms median once, 224 ms in a slow spell of the
            # VM), so the bound is an eighth of the stall timeout: a server blocked on the
            # stalled socket would put most of these poses near 4 s.
            assert deliver[len(deliver) // 2] < 500.0, deliver
            arrivals = sorted(e["arrive"] for e in log)
            gaps = [b - a for a, b in itertools.pairwise(arrivals)]
            # Poses kept arriving through the stall: a blocked server's gap would be the 4 s
            # stall timeout; a page busy rendering in a slow spell of the VM measured 1.3 s.
            assert max(gaps) < 2000.0, max(gaps)
        # The stalled client is cut off after stall_timeout_s (4 s here); the pages stay.
        wait_for(lambda: stage.api("/api/stats")["dropped_clients"] >= 1, timeout_s=10, what="stalled client dropped")
        assert len(stage.api("/api/stats")["clients"]) == 2
    finally:
        stalled.close()
        for p in pages:
            p.close()


def test_page_reconnects_after_the_stage_restarts(browser: Any, stage: Stage) -> None:
    page = open_page(browser, stage)
    rest = stage.creature.rest_values()
    show(page, stage, rest)
    applied = page.evaluate("stageStats.posesApplied")
    stage.kill()
    page.wait_for_function("!stageStats.connected", timeout=5000)
    stage.start(port=stage.port)  # the same URL, as a restarted launch would serve
    page.wait_for_function("stageStats.connected && stageStats.reconnects >= 1", timeout=10000)
    t0 = time.monotonic()
    while page.evaluate("stageStats.posesApplied") <= applied:
        assert time.monotonic() - t0 < 10, "no poses applied after the restart"
        stage.pose(rest)
        time.sleep(0.03)
    assert not page.errors  # type: ignore[attr-defined]
    page.close()


# -- several creatures: one stage service each, a selector on the page --------------------------


@pytest.fixture(scope="module")
def two_stages() -> Iterator[tuple[Stage, Stage]]:
    """Two stage services of one stack (one run directory), each with its own creature."""
    with short_run_dir() as d:
        a = Stage(d, name="left", creature="mammoth", url_file=False)
        b = Stage(d, name="right", creature="spider", url_file=False)
        try:
            a.start()
            b.start()
            yield a, b
        finally:
            for s in (b, a):
                s.stop()
                s.bus.close()


def test_each_stage_lists_the_stacks_stages(two_stages: tuple[Stage, Stage]) -> None:
    a, b = two_stages
    d = a.run_dir
    # Per service files, 0600; stage.url stays with the first stage to start.
    for s in (a, b):
        assert (d / f"stage-{s.name}.url").read_text().strip() == s.url
        assert json.loads((d / f"stage-{s.name}.json").read_text())["url"] == s.url
        for suffix in ("url", "json"):
            assert (d / f"stage-{s.name}.{suffix}").stat().st_mode & 0o777 == 0o600
    assert (d / "stage.url").read_text().strip() == a.url
    for me in (a, b):
        got = me.api("/api/stages")
        assert [(e["name"], e["creature"], e["url"]) for e in got] == [
            ("left", "mammoth", a.url), ("right", "spider", b.url)
        ], got
        assert [e["current"] for e in got] == [me is a, me is b]


def test_one_stage_shows_no_creature_selector(browser: Any, stage: Stage) -> None:
    page = open_page(browser, stage)
    page.wait_for_function("stageStats.stages.length === 1", timeout=10000)
    assert not page.is_visible("#hud-stages")
    page.close()


def test_the_page_switches_to_the_other_creatures_stage(browser: Any, two_stages: tuple[Stage, Stage]) -> None:
    a, b = two_stages
    page = open_page(browser, a, "?transparent=1&legend=0")
    page.wait_for_function("stageStats.stages.length === 2", timeout=10000)
    assert page.is_visible("#hud-stages")
    options = page.eval_on_selector_all("#hud-stage-select option", "os => os.map(o => [o.value, o.textContent, o.selected])")
    assert options == [["left", "mammoth (left)", True], ["right", "spider (right)", False]], options
    # Key c: the next stage, with the page's options.
    page.keyboard.press("c")
    page.wait_for_url(f"{b.url}?transparent=1&legend=0", timeout=10000)
    page.wait_for_function("window.stageStats && stageStats.ready && stageStats.connected", timeout=20000)
    assert page.evaluate("stageStats.creature") == "spider"
    assert page.evaluate("stageStats.grid") is False  # ?transparent=1 came along
    assert not page.is_visible("#hud-legend")
    # The selector: back to the first.
    page.wait_for_function("stageStats.stages.length === 2", timeout=10000)
    page.select_option("#hud-stage-select", "left")
    page.wait_for_url(f"{a.url}?transparent=1&legend=0", timeout=10000)
    page.wait_for_function("window.stageStats && stageStats.ready", timeout=20000)
    assert page.evaluate("stageStats.creature") == "mammoth"
    assert not page.errors  # type: ignore[attr-defined]
    page.close()


# -- the camera view (a webcam capture; issue 14) -----------------------------------------------------

SQUATS = (Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "video" / "pose_squats.mp4").resolve()
LM_COLOR = np.array([0x33, 0xFF, 0x66])  # stage.js LM_COLOR
SHOTS = Path(os.environ["STAGE_SHOTS"]) if os.environ.get("STAGE_SHOTS") else None  # keep screenshots here


def test_the_camera_view_shows_the_webcam_image_and_its_landmarks(browser: Any, stage: Stage) -> None:
    """Real footage through the real webcam worker, which writes its thumbnails into the stage's
    run directory only while the page asks; the page draws the image and the landmarks."""
    from hw.sources import webcam as wc

    if not SQUATS.is_file():
        pytest.fail(f"webcam footage missing: {SQUATS} (../shared/data/video, see its SOURCE.md)", pytrace=False)
    record, want = wc.preview_paths(stage.run_dir)
    plain = open_page(browser, stage, "?hud=0")
    src = wc.WebcamSource(wc.WebcamOptions(video=str(SQUATS), loop=True, preview_hz=5.0))
    src.open()
    try:
        src.set_run_dir(stage.run_dir)
        time.sleep(1.0)
        # A page without the view asks for nothing, so the worker encodes nothing.
        assert plain.evaluate("stageStats.camera.polls") == 0 and not want.exists() and not record.exists()
        plain.close()
        page = open_page(browser, stage, "?hud=0&camera=1")
        page.wait_for_function("stageStats.camera.drawn >= 3", timeout=20000)
        st = page.evaluate("stageStats.camera")
        assert st["shown"] and st["why"] is None and st["landmarks"] >= 25, st
        assert 0 <= st["ageMs"] < 1000, st  # the thumbnail is of a frame grabbed moments ago
        view = page.evaluate("stage.cameraView()")
        assert (view["width"], view["height"], view["thumb_width"], view["thumb_height"]) == (720, 1280, 135, 240)
        lm = np.array(view["landmarks"])
        # She faces the camera: her left shoulder (11) on the image's right, nose above hips, feet lowest.
        assert lm[11, 0] > lm[12, 0] and lm[0, 1] < lm[23, 1] < lm[27, 1], lm[[0, 11, 12, 23, 27]]
        # On screen: the thumbnail (not blank) in the lower right, at most 40 % of the window's
        # height (144 px here), the landmark lines over it.
        box = page.locator("#camera-canvas").bounding_box()
        assert box["x"] > W // 2 and box["x"] + box["width"] > W - 30 and box["y"] + box["height"] > H - 50, box
        assert abs(box["height"] - 0.4 * H) < 2 and abs(box["width"] / box["height"] - 135 / 240) < 0.02, box
        if SHOTS:
            page.screenshot(path=str(SHOTS / "stage-camera-view.png"))
        img = shot(page, clip=box)[..., :3].astype(int)
        green = (np.abs(img - LM_COLOR).max(axis=2) < 40).sum()
        assert green > 150, green  # 30-odd lines and dots
        assert img.std() > 20  # an image, not a flat panel
        # Key v hides it: the polls stop, the request lapses and the worker stops writing.
        page.keyboard.press("v")
        polls = page.evaluate("stageStats.camera.polls")
        time.sleep(wc.PREVIEW_LEASE_S + 1.0)
        assert page.evaluate("stageStats.camera.polls") <= polls + 1
        assert page.locator("#camera").is_hidden()
        last = json.loads(record.read_bytes())["grab_ns"]
        time.sleep(1.0)
        assert json.loads(record.read_bytes())["grab_ns"] == last
        assert not page.errors, page.errors  # type: ignore[attr-defined]
        page.close()
    finally:
        src.close()
    assert not record.exists()
