"""Per-hop latency of the project's bus versus raw pyzmq PUB/SUB, and through a Runner/Node.

Each trial runs separate processes (multiprocessing 'spawn'): a publisher sending Skeleton
frames (45 positions + 15 confidences, ~620 bytes encoded) at a fixed rate, and a subscriber
that blocks in a ``zmq.Poller`` (as the node loop does), drains what is waiting, decodes each
payload with ``FrameDecoder.decode`` (validation included) and records
``time.monotonic_ns() - frame.t_ns``. The publisher stamps ``t_ns`` immediately before sending.
**Decode is included in every mode** (the subscriber needs the frame to read ``t_ns``).

Modes (interleaved trial by trial, the order rotated each trial, so machine noise and order
effects hit them alike):

- ``raw``: plain ``zmq.PUB`` bind / ``zmq.SUB`` connect over ipc://, ``send_multipart([topic,
  payload])`` / ``recv_multipart``; the payload is the same ``codec.encode`` bytes.
- ``bus``: :class:`services.runtime.bus.Bus` on both ends (XPUB + SUB, ipc://, peer files),
  ``Bus.publish`` / ``Bus.recv_all``.
- ``node``: Bus publisher -> a relay :class:`~services.runtime.runner.Runner` around a Node that
  republishes on ``h1/capture.skeleton`` -> Bus subscriber. Two figures: the *node hop*
  (measured inside the relay at ``on_frame``, i.e. what a service step sees) and the *2-hop*
  total at the final subscriber.
- ``xraw`` (diagnostic, not in the default set): the raw code path on an ``XPUB`` socket with
  ``XPUB_VERBOSE``, to separate the socket type from the Bus's Python layer.

Slow joiners: the raw publisher cannot see subscriptions, so every mode sends warm-up frames
(``source="warmup"``, never measured) until the final subscriber reports one arrived; the Bus
publisher additionally waits with ``Bus.wait_for_subscribers`` first. The first few measured
frames of each trial are discarded too (cold caches).

Usage: ``.venv/bin/python bench/bench_bus.py [--quick] [--frames N] [--trials T] [--rate HZ]``
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import queue
import shutil
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import common
from common import median_of, print_table, short_run_dir, summarize, write_result

TOPIC = "capture.skeleton"
RELAY_TOPIC = "h1/capture.skeleton"
DISCARD = 5  # first measured frames dropped from each trial's statistics
QS = ("p50", "p90", "p99")


# -- child processes ------------------------------------------------------------------------------


def _publisher(mode: str, run_dir: str, n: int, rate_hz: float, ready: Any, warm: Any, done: Any, q: Any) -> None:
    """Send ``n`` paced Skeleton frames after the warm-up handshake."""
    import msgspec
    import zmq
    from relay import MEASURED, WARMUP, make_skeleton

    from protocol import codec

    frame = make_skeleton()
    warmup = msgspec.structs.replace(frame, source=WARMUP)
    payload_bytes = len(codec.encode(frame))
    if mode in ("raw", "xraw"):
        ctx = zmq.Context()
        sock = ctx.socket(zmq.PUB if mode == "raw" else zmq.XPUB)
        if mode == "xraw":  # diagnostic: raw code path on an XPUB socket configured like the Bus's
            sock.setsockopt(zmq.XPUB_VERBOSE, 1)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.SNDHWM, 1000)
        sock.bind(f"ipc://{run_dir}/raw.sock")
        topic_b = TOPIC.encode()

        def send(fr: Any) -> None:
            sock.send_multipart([topic_b, codec.encode(fr)])

        ready.set()
    else:
        from services.runtime.bus import Bus

        bus = Bus("pub", Path(run_dir), publish=True)
        ready.set()
        missing = bus.wait_for_subscribers({TOPIC: 1}, 15.0)
        if missing:
            print(f"bench_bus: publisher still missing subscribers {missing}", file=sys.stderr)

        def send(fr: Any) -> None:
            bus.publish(TOPIC, fr)

    deadline = time.monotonic() + 15.0
    while not warm.is_set() and time.monotonic() < deadline:
        warmup.t_ns = time.monotonic_ns()
        send(warmup)
        warm.wait(0.005)
    for _ in range(10):  # a few more warm-ups at the measured rate, after the path is up
        warmup.t_ns = time.monotonic_ns()
        send(warmup)
        time.sleep(1.0 / rate_hz)

    assert frame.source == MEASURED
    period_ns = int(1e9 / rate_hz)
    t0 = time.monotonic_ns() + period_ns
    for i in range(n):
        delay = (t0 + i * period_ns - time.monotonic_ns()) / 1e9
        if delay > 0:
            time.sleep(delay)
        frame.seq = i
        now = time.monotonic_ns()
        frame.t_ns = now
        frame.src_t_ns = now
        send(frame)
    done.wait(20.0)  # keep the socket open until the subscriber has finished
    q.put(("pub", {"sent": n, "payload_bytes": payload_bytes}))


def _subscriber(mode: str, run_dir: str, topic: str, n: int, rate_hz: float, warm: Any, done: Any, q: Any) -> None:
    """Poller wait, drain, decode, record latency; until the last frame or 1 s of silence."""
    import zmq
    from relay import WARMUP

    from protocol.codec import FrameDecoder

    decoder = FrameDecoder()
    if mode in ("raw", "xraw"):
        ctx = zmq.Context()
        sock = ctx.socket(zmq.SUB)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RCVHWM, 1000)
        sock.setsockopt(zmq.SUBSCRIBE, topic.encode())
        sock.connect(f"ipc://{run_dir}/raw.sock")

        def drain() -> list[tuple[str, bytes]]:
            out: list[tuple[str, bytes]] = []
            while True:
                try:
                    parts = sock.recv_multipart(zmq.NOBLOCK)
                except zmq.Again:
                    return out
                out.append((parts[0].decode(), parts[1]))

        refresh = None
    else:
        from services.runtime.bus import Bus

        bus = Bus("sub", Path(run_dir), [topic], publish=False)
        sock = bus.sub
        drain = bus.recv_all
        refresh = bus.refresh_peers

    poller = zmq.Poller()
    poller.register(sock, zmq.POLLIN)
    lat: list[float] = []
    seqs: set[int] = set()
    hard_deadline = time.monotonic() + 30.0 + n / rate_hz
    last_rx = time.monotonic()
    last_refresh = last_rx
    measuring = False
    finished = False
    while not finished:
        events = poller.poll(100)
        mono = time.monotonic()
        if refresh is not None and mono - last_refresh > 0.2:
            refresh()
            last_refresh = mono
        if events:
            for t, p in drain():
                fr = decoder.decode(t, p)
                now = time.monotonic_ns()
                if fr is None:
                    continue
                if fr.source == WARMUP:  # type: ignore[union-attr]
                    warm.set()
                    continue
                measuring = True
                last_rx = mono
                lat.append((now - fr.t_ns) / 1000.0)
                seqs.add(fr.seq)
                if fr.seq == n - 1:
                    finished = True
        if (measuring and mono - last_rx > 1.0) or mono > hard_deadline:
            finished = True
    done.set()
    q.put(("sub", {"lat_us": lat, "received": len(seqs), "rejected": decoder.rejected}))


# -- one trial ------------------------------------------------------------------------------------


def run_trial(mode: str, n: int, rate_hz: float) -> dict[str, Any]:
    """One trial of ``mode``: start the processes, collect latencies, clean up."""
    from relay import run_relay

    ctx = mp.get_context("spawn")
    run_dir = short_run_dir("bus")
    q = ctx.Queue()
    ready, warm, done = ctx.Event(), ctx.Event(), ctx.Event()
    procs: list[Any] = []
    try:
        pub = ctx.Process(target=_publisher, args=(mode, str(run_dir), n, rate_hz, ready, warm, done, q))
        pub.start()
        procs.append(pub)
        if not ready.wait(20.0):
            raise RuntimeError("publisher did not start")
        expected = 2
        relay = None
        sub_topic = TOPIC
        if mode == "node":
            cfg = {"in_topic": TOPIC, "out_topic": RELAY_TOPIC, "policy": "latest", "record": True}
            relay = ctx.Process(target=run_relay, args=("relay", str(run_dir), cfg, {RELAY_TOPIC: 1}, q))
            relay.start()
            procs.append(relay)
            peer = run_dir / "peers" / "relay.json"
            t_end = time.monotonic() + 20.0
            while not peer.exists() and time.monotonic() < t_end:
                time.sleep(0.01)
            sub_topic = RELAY_TOPIC
            expected = 3
        sub = ctx.Process(target=_subscriber, args=(mode, str(run_dir), sub_topic, n, rate_hz, warm, done, q))
        sub.start()
        procs.append(sub)
        results: dict[str, Any] = {}
        t_end = time.monotonic() + 60.0 + n / rate_hz
        while len(results) < expected and time.monotonic() < t_end:
            if len(results) == 2 and relay is not None and "relay" not in results:
                relay.terminate()  # SIGTERM: the Runner stops, closes and reports
            try:
                name, data = q.get(timeout=0.5)
            except queue.Empty:
                continue
            results[name] = data
        for p in procs:
            p.join(5.0)
            if p.is_alive():
                p.kill()
                p.join(2.0)
        return results
    finally:
        for p in procs:
            if p.is_alive():
                p.kill()
        shutil.rmtree(run_dir, ignore_errors=True)


# -- main -----------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    """Run interleaved trials, print the table, write bench/results/bus.json."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short run (fewer frames and trials)")
    ap.add_argument("--frames", type=int, default=0, help="measured frames per trial")
    ap.add_argument("--trials", type=int, default=0, help="trials per mode")
    ap.add_argument("--rate", type=float, default=120.0, help="publish rate in Hz")
    ap.add_argument("--modes", default="raw,bus,node", help="comma-separated: raw,bus,node (xraw: diagnostic)")
    args = ap.parse_args(argv)
    n = args.frames or (120 if args.quick else 360)
    trials = args.trials or (2 if args.quick else 4)
    modes = [m for m in args.modes.split(",") if m]

    series = {
        "raw": "raw pyzmq PUB->SUB",
        "xraw": "raw pyzmq XPUB->SUB (diagnostic)",
        "bus": "Bus->Bus",
        "node_hop": "node hop (Bus->Runner.on_frame)",
        "node_2hop": "node 2-hop (Bus->Runner->Bus)",
    }
    per_trial: dict[str, list[dict[str, float]]] = {k: [] for k in series}
    pooled: dict[str, list[float]] = {k: [] for k in series}
    payload_bytes = 0
    t_start = time.monotonic()
    for t in range(trials):
        for mode in modes[t % len(modes):] + modes[: t % len(modes)]:  # rotate the order
            res = run_trial(mode, n, rate_hz=args.rate)
            payload_bytes = res.get("pub", {}).get("payload_bytes", payload_bytes)
            sub = res.get("sub", {"lat_us": [], "received": 0})
            key = "node_2hop" if mode == "node" else mode
            lat = sub["lat_us"][DISCARD:]
            s = summarize(lat)
            s["loss_pct"] = round(100.0 * (1 - sub["received"] / n), 2)
            per_trial[key].append(s)
            pooled[key].extend(lat)
            line = f"trial {t + 1}/{trials} {key:9s} p50 {s.get('p50', float('nan')):7.1f} us  p99 {s.get('p99', float('nan')):8.1f} us  loss {s['loss_pct']}%"
            if mode == "node" and "relay" in res:
                hop = res["relay"]["lat_us"][DISCARD:]
                hs = summarize(hop)
                hs["loss_pct"] = round(100.0 * (1 - len(res["relay"]["lat_us"]) / n), 2)
                per_trial["node_hop"].append(hs)
                pooled["node_hop"].extend(hop)
                line += f"  | node hop p50 {hs.get('p50', float('nan')):7.1f} us"
            print(line, flush=True)

    figures: dict[str, dict[str, Any]] = {}
    for key, label in series.items():
        if not per_trial[key]:
            continue
        med = median_of(per_trial[key], (*QS, "loss_pct"))
        figures[label] = {
            "p50_us": med.get("p50", float("nan")),
            "p90_us": med.get("p90", float("nan")),
            "p99_us": med.get("p99", float("nan")),
            "loss_pct": med.get("loss_pct", float("nan")),
            "trials": len(per_trial[key]),
        }

    def ratio(a: str, b: str) -> float | None:
        """Median over trials of the paired p50 ratio a/b (trial i of a with trial i of b)."""
        pairs = [x["p50"] / y["p50"] for x, y in zip(per_trial[a], per_trial[b]) if "p50" in x and y.get("p50")]
        return round(statistics.median(pairs), 3) if pairs else None

    ratios = {
        "bus_over_raw_p50": ratio("bus", "raw"),
        "node_hop_over_raw_p50": ratio("node_hop", "raw"),
        "node_2hop_over_raw_p50": ratio("node_2hop", "raw"),
    }
    if per_trial["xraw"]:
        ratios["xraw_over_raw_p50"] = ratio("xraw", "raw")
    if per_trial["bus"] and per_trial["raw"]:
        ratios["bus_over_raw_p50_of_medians"] = round(
            figures[series["bus"]]["p50_us"] / figures[series["raw"]]["p50_us"], 3
        )
    title = (
        f"bench_bus: Skeleton {payload_bytes} B at {args.rate:g} Hz, {n} frames x {trials} trials "
        f"(median of per-trial percentiles; decode included in all)"
    )
    print()
    print_table(figures, title)
    for k, v in ratios.items():
        print(f"{k}: {v}")
    goal = ratios["bus_over_raw_p50"]
    if goal is not None:
        print(f"goal bus/raw p50 <= 1.3: {'met' if goal <= 1.3 else 'NOT met'} ({goal})")
    path = write_result(
        "bus",
        {
            "title": title,
            "figures": figures,
            "ratios": ratios,
            "params": {
                "frames": n,
                "trials": trials,
                "rate_hz": args.rate,
                "payload_bytes": payload_bytes,
                "transport": "ipc",
                "discarded_per_trial": DISCARD,
                "decode_included": True,
                "quick": args.quick,
            },
            "pooled": {series[k]: summarize(v) for k, v in pooled.items() if v},
            "per_trial": {series[k]: v for k, v in per_trial.items() if v},
            "elapsed_s": round(time.monotonic() - t_start, 1),
        },
    )
    print(f"wrote {path.relative_to(common.REPO_DIR)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
