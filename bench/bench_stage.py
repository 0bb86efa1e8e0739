"""Benchmark: the stage, creature pose -> applied in a real browser page; page fps.

A stage service runs as its own process (``python -m services.node``) for the mammoth; this
process publishes ``creature.pose`` (and ``capture.skeleton``) at 30 Hz on the bus, stamping
``src_t_ns`` with CLOCK_MONOTONIC at publish; Debian chromium (headless, SwiftShader WebGL2,
software rendering) shows the page at 640x360 through Playwright.

Latency per pose, all on the stage service's CLOCK_MONOTONIC (the page converts its own times
with the clock offset its worker measures against the service, error <= rtt/2, reported):

- ``relay``: publish -> the stage's asyncio thread hands the frame to the clients;
- ``arrive``: publish -> the page's WebSocket onmessage;
- ``apply``: publish -> the pose written into the bones in the next animation frame (the goal's
  figure: "applied in the page");
- ``drawn``: publish -> ``renderer.render`` returned for that frame.

Page fps: animation frames per second over the measured window, with the default options
(antialiasing off in software rendering, HUD on, skeleton on) and with antialiasing forced on.

Writes bench/results/stage.json. Run: ``.venv/bin/python bench/bench_stage.py [--quick]``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import common
import msgspec
import numpy as np

from protocol import frames as f
from puppetry.creatures import load_creature
from puppetry.rig.dofs import dof_set_id
from services.runtime.bus import Bus
from services.runtime.config import NodeSpec

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless=new", "--no-sandbox", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]
RATE_HZ = 30.0


def start_stage(run_dir: Path, creature: str) -> tuple[subprocess.Popen[bytes], str]:
    url_file = run_dir / "stage.url"
    spec = NodeSpec(name="stage", type="stage", run_dir=str(run_dir),
                    config={"creature": creature, "port": 0, "url_file": str(url_file)})
    path = run_dir / "stage.spec.json"
    path.write_bytes(msgspec.json.encode(spec))
    proc = subprocess.Popen([sys.executable, "-m", "services.node", str(path)],
                            stdout=subprocess.DEVNULL, stderr=open(run_dir / "stage.log", "wb"))  # noqa: SIM115
    deadline = time.monotonic() + 30
    while not url_file.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            raise SystemExit(f"stage did not start: {(run_dir / 'stage.log').read_text()[-2000:]}")
        time.sleep(0.05)
    return proc, url_file.read_text().strip()


def skeleton_pos(phase: float) -> list[float]:
    base = [0, 1.75, 2.5, 0, 1.5, 2.5, -0.2, 1.45, 2.5, 0.2, 1.45, 2.5, -0.25, 1.15, 2.5, 0.25, 1.15,
            2.5, -0.25, 0.9, 2.4, 0.25, 0.9, 2.4, 0, 1.2, 2.5, -0.1, 0.95, 2.5, 0.1, 0.95, 2.5, -0.1,
            0.5, 2.5, 0.1, 0.5, 2.5, -0.1, 0.05, 2.5, 0.1, 0.05, 2.5]
    base[22] += 0.3 * float(np.sin(phase))
    return [float(v) for v in base]


def run_config(browser: Any, url: str, query: str, bus: Bus, creature: Any, dof_set: str,
               seconds: float, seq0: int) -> tuple[dict[str, Any], int]:
    page = browser.new_page(viewport={"width": 640, "height": 360})
    page.goto(url + query)
    page.wait_for_function("window.stageStats && stageStats.ready && stageStats.connected && stageStats.clockOffsetMs !== null", timeout=30000)
    time.sleep(1.5)  # the clock worker's first burst of pings settles the offset
    lo, hi = creature.lower(), creature.upper()
    mid = (lo + hi) / 2
    amp = (hi - lo) / 4
    seq = seq0
    frames0 = page.evaluate("stageStats.frames")
    t0 = time.monotonic()
    period = 1.0 / RATE_HZ
    next_t = t0
    first = seq
    while time.monotonic() - t0 < seconds:
        k = seq - seq0
        now = time.monotonic_ns()
        vals = mid + amp * np.sin(k / 15.0 + np.arange(len(mid)))
        bus.publish("creature.pose", f.CreaturePose(seq=seq, t_ns=now, src_t_ns=now, dof_set=dof_set,
                                                    values=[float(v) for v in vals]))
        bus.publish("capture.skeleton", f.Skeleton(seq=seq, t_ns=now, src_t_ns=now, pos=skeleton_pos(k / 10),
                                                   conf=[1.0] * 15, flags=f.SKEL_TRACKED))
        seq += 1
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))
    elapsed = time.monotonic() - t0
    frames = page.evaluate("stageStats.frames") - frames0
    page.wait_for_function(f"stageStats.lastSeq >= {seq - 1}", timeout=10000)
    time.sleep(0.2)
    st = page.evaluate(f"({{log: stageStats.poseLog.filter(e => e.seq >= {first}), rtt: stageStats.rttMs, "
                       "renderer: stageStats.renderer, aa: stageStats.antialias, received: stageStats.posesReceived})")
    page.close()
    log = st["log"]
    out: dict[str, Any] = {
        "sent": seq - first,
        "applied": len(log),
        "fps": round(frames / elapsed, 1),
        "clock_rtt_ms": st["rtt"],
        "antialias": st["aa"],
        "renderer": st["renderer"],
    }
    for key in ("relay", "arrive", "apply", "drawn"):
        vals = [e[key] - e["src"] for e in log if e.get(key) is not None]
        out[key] = common.summarize(vals)
    return out, seq


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs")
    ap.add_argument("--creature", default="mammoth")
    args = ap.parse_args(argv)
    if not Path(CHROMIUM).exists():
        print(f"{CHROMIUM} missing: apt-get install -y chromium", file=sys.stderr)
        return 1
    from playwright.sync_api import sync_playwright

    seconds = 4.0 if args.quick else 12.0
    run_dir = common.short_run_dir("stage")
    creature = load_creature(args.creature)
    dof_set = dof_set_id(creature.name, creature.dof_names)
    proc, url = start_stage(run_dir, args.creature)
    bus = Bus("bench", run_dir, [])
    results: dict[str, Any] = {}
    try:
        missing = bus.wait_for_subscribers({"creature.pose": 1, "capture.skeleton": 1}, 10.0)
        if missing:
            raise SystemExit(f"stage did not subscribe: {missing}")
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            seq = 0
            for name, query in (("default", ""), ("antialias", "?aa=1")):
                results[name], seq = run_config(browser, url, query, bus, creature, dof_set, seconds, seq)
            browser.close()
    finally:
        bus.close()
        common.stop_process(proc, 10, signal.SIGTERM)
        shutil.rmtree(run_dir, ignore_errors=True)

    figures: dict[str, dict[str, Any]] = {}
    for name, r in results.items():
        figures[f"{name}: pose -> applied (ms)"] = {
            "p50": r["apply"].get("p50"), "p99": r["apply"].get("p99"), "max": r["apply"].get("max"), "n": r["apply"].get("n"),
        }
        figures[f"{name}: pose -> drawn (ms)"] = {"p50": r["drawn"].get("p50"), "p99": r["drawn"].get("p99")}
        figures[f"{name}: pose -> WS arrive (ms)"] = {"p50": r["arrive"].get("p50"), "p99": r["arrive"].get("p99")}
        figures[f"{name}: pose -> stage relay (ms)"] = {"p50": r["relay"].get("p50"), "p99": r["relay"].get("p99")}
        figures[f"{name}: page fps 640x360"] = {"p50": r["fps"]}
    common.print_table(figures, f"stage ({args.creature}, {RATE_HZ:g} Hz poses, {results['default']['renderer']})")
    for name, r in results.items():
        print(f"{name}: {r['applied']}/{r['sent']} poses applied, antialias {r['antialias']}, clock rtt {r['clock_rtt_ms']} ms")
    path = common.write_result("stage", {
        "figures": figures,
        "params": {"creature": args.creature, "rate_hz": RATE_HZ, "seconds": seconds, "viewport": [640, 360]},
        "runs": results,
    })
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
