"""Throughput, loss and end-to-end latency through a 3-hop chain of real node Runners.

Four processes (multiprocessing 'spawn'), all on the project's bus over ipc:// in a run dir
under /tmp::

    source (Bus) --capture.skeleton--> relay r1 (Runner) --h1/...--> relay r2 (Runner)
        --h2/capture.skeleton--> sink (Bus + Poller)

Each relay is a :class:`services.runtime.runner.Runner` around ``bench.relay.RelayNode``, which
republishes each decoded frame unchanged, so ``t_ns`` set by the source survives to the sink:
latency there is ``monotonic_ns() - t_ns`` after the sink's decode (3 bus hops, 2 node loops).

Runs:

- ``max``: the source publishes a fixed count as fast as ``Bus.publish`` returns (never blocks;
  the bus drops at a full HWM, by design). Relays use the ``all`` input policy so nothing is
  superseded on purpose. Reported: frames/s delivered at the sink ((received - 1) / (last arrival -
  send time of the first received)), the source's send rate, and loss.
- ``max-nodrop``: the same with ``nodrop`` publishers (XPUB_NODROP + blocking publish, replay
  ``--max`` style): lossless throughput under back-pressure.
- ``30 Hz`` / ``120 Hz``: paced sources, relays with the ``latest`` policy (as skeleton consumers
  use it): end-to-end latency percentiles.

Warm-up frames (``source="warmup"``) flow until the sink has seen one; they are not measured.
Usage: ``.venv/bin/python bench/bench_chain.py [--quick]``
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import queue
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import common
from common import median_of, print_table, short_run_dir, summarize, write_result

T0 = "capture.skeleton"
T1 = "h1/capture.skeleton"
T2 = "h2/capture.skeleton"
DISCARD = 5  # first measured frames dropped from latency statistics (paced runs)


def _source(run_dir: str, n: int, rate_hz: float, nodrop: bool, warm: Any, done: Any, q: Any) -> None:
    """Publish ``n`` Skeletons at ``rate_hz`` (0 = as fast as possible) after the warm-up."""
    import msgspec
    from relay import WARMUP, make_skeleton

    from services.runtime.bus import Bus

    bus = Bus("src", Path(run_dir), publish=True, nodrop=nodrop)
    missing = bus.wait_for_subscribers({T0: 1}, 20.0)
    if missing:
        print(f"bench_chain: source missing subscribers {missing}", file=sys.stderr)
    frame = make_skeleton()
    warmup = msgspec.structs.replace(frame, source=WARMUP)
    deadline = time.monotonic() + 20.0
    while not warm.is_set() and time.monotonic() < deadline:
        warmup.t_ns = time.monotonic_ns()
        bus.publish(T0, warmup)
        warm.wait(0.01)
    time.sleep(0.05)  # let the warm-up frames clear the chain
    block = 2000 if nodrop else 0
    period_ns = int(1e9 / rate_hz) if rate_hz > 0 else 0
    t_first = time.monotonic_ns()
    for i in range(n):
        if period_ns:
            delay = (t_first + (i + 1) * period_ns - time.monotonic_ns()) / 1e9
            if delay > 0:
                time.sleep(delay)
        frame.seq = i
        now = time.monotonic_ns()
        frame.t_ns = now
        frame.src_t_ns = now
        bus.publish(T0, frame, block_ms=block)
    t_last = time.monotonic_ns()
    done.wait(60.0)
    q.put(
        (
            "src",
            {
                "sent": bus.sent,
                "send_dropped": bus.send_dropped,
                "send_s": (t_last - t_first) / 1e9,
                "cpu_s": time.process_time(),
            },
        )
    )
    bus.close()


def _sink(run_dir: str, n: int, warm: Any, done: Any, q: Any) -> None:
    """Count measured frames and record latency until the last seq or 1 s of silence."""
    import zmq
    from relay import WARMUP

    from protocol.codec import FrameDecoder
    from services.runtime.bus import Bus

    bus = Bus("sink", Path(run_dir), [T2], publish=False, recv_hwm=1000)
    decoder = FrameDecoder()
    poller = zmq.Poller()
    poller.register(bus.sub, zmq.POLLIN)
    lat: list[float] = []
    received = 0
    first_t_ns = 0
    last_rx_ns = 0
    max_seq = -1
    last_refresh = time.monotonic()
    hard = time.monotonic() + 120.0
    while True:
        events = poller.poll(100)
        mono = time.monotonic()
        if mono - last_refresh > 0.2:
            bus.refresh_peers()
            last_refresh = mono
        if events:
            for t, p in bus.recv_all():
                fr = decoder.decode(t, p)
                now = time.monotonic_ns()
                if fr is None:
                    continue
                if fr.source == WARMUP:  # type: ignore[union-attr]
                    warm.set()
                    continue
                if not received:
                    first_t_ns = fr.t_ns
                received += 1
                last_rx_ns = now
                max_seq = max(max_seq, fr.seq)
                lat.append((now - fr.t_ns) / 1000.0)
        if max_seq == n - 1 or (received and time.monotonic_ns() - last_rx_ns > 1_000_000_000) or mono > hard:
            break
    done.set()
    q.put(
        (
            "sink",
            {
                "received": received,
                "lat_us": lat,
                "first_t_ns": first_t_ns,
                "last_rx_ns": last_rx_ns,
                "cpu_s": time.process_time(),
            },
        )
    )
    bus.close()


def _wait_file(path: Path, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while not path.exists() and time.monotonic() < end:
        time.sleep(0.01)


def run_trial(n: int, rate_hz: float, policy: str, nodrop: bool) -> dict[str, Any]:
    """Start source, r1, r2, sink in order; collect their reports; clean up."""
    from relay import run_relay

    ctx = mp.get_context("spawn")
    run_dir = short_run_dir("chain")
    q = ctx.Queue()
    warm, done = ctx.Event(), ctx.Event()
    procs: dict[str, Any] = {}
    try:
        procs["src"] = ctx.Process(target=_source, args=(str(run_dir), n, rate_hz, nodrop, warm, done, q))
        procs["src"].start()
        _wait_file(run_dir / "peers" / "src.json", 20.0)
        for name, tin, tout in (("r1", T0, T1), ("r2", T1, T2)):
            cfg = {"in_topic": tin, "out_topic": tout, "policy": policy, "nodrop": nodrop}
            procs[name] = ctx.Process(target=run_relay, args=(name, str(run_dir), cfg, {tout: 1}, q))
            procs[name].start()
            _wait_file(run_dir / "peers" / f"{name}.json", 20.0)
        procs["sink"] = ctx.Process(target=_sink, args=(str(run_dir), n, warm, done, q))
        procs["sink"].start()
        results: dict[str, Any] = {}
        end = time.monotonic() + 150.0
        stopped = False
        while len(results) < 4 and time.monotonic() < end:
            if not stopped and "sink" in results and "src" in results:
                for r in ("r1", "r2"):
                    procs[r].terminate()  # SIGTERM: the Runner stops and reports
                stopped = True
            try:
                name, data = q.get(timeout=0.5)
            except queue.Empty:
                continue
            results[name] = data
        for p in procs.values():
            p.join(5.0)
            if p.is_alive():
                p.kill()
                p.join(2.0)
        return results
    finally:
        for p in procs.values():
            if p.is_alive():
                p.kill()
        shutil.rmtree(run_dir, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    """Run the max-rate and paced trials, print the tables, write bench/results/chain.json."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short run")
    ap.add_argument("--count", type=int, default=0, help="frames per max-rate trial")
    ap.add_argument("--trials", type=int, default=0, help="trials per configuration")
    ap.add_argument("--runs", default="max,max-nodrop,30 Hz,120 Hz", help="comma-separated subset")
    args = ap.parse_args(argv)
    count = args.count or (5000 if args.quick else 20000)
    trials = args.trials or (1 if args.quick else 3)
    paced_s = 1.5 if args.quick else 4.0

    runs: list[tuple[str, float, str, bool, int]] = [
        ("max", 0.0, "all", False, count),
        ("max-nodrop", 0.0, "all", True, count),
        ("30 Hz", 30.0, "latest", False, int(30 * paced_s)),
        ("120 Hz", 120.0, "latest", False, int(120 * paced_s)),
    ]
    wanted = {r.strip() for r in args.runs.split(",")}
    runs = [r for r in runs if r[0] in wanted]
    per: dict[str, list[dict[str, float]]] = {r[0]: [] for r in runs}
    t_start = time.monotonic()
    for t in range(trials):
        for label, rate, policy, nodrop, n in runs:
            res = run_trial(n, rate, policy, nodrop)
            sink = res.get("sink", {"received": 0, "lat_us": [], "first_t_ns": 0, "last_rx_ns": 0})
            src = res.get("src", {"send_s": float("nan"), "send_dropped": 0})
            lat = sink["lat_us"] if rate == 0 else sink["lat_us"][DISCARD:]
            s: dict[str, float] = {k: v for k, v in summarize(lat).items() if k in ("p50", "p90", "p99")}
            span_s = (sink["last_rx_ns"] - sink["first_t_ns"]) / 1e9
            s["delivered_fps"] = round((sink["received"] - 1) / span_s, 0) if sink["received"] > 1 and span_s > 0 else 0.0
            s["source_fps"] = round(n / src["send_s"], 0) if src["send_s"] > 0 else float("nan")
            s["loss_pct"] = round(100.0 * (1 - sink["received"] / n), 2)
            for r in ("r1", "r2"):
                if r in res:
                    s[f"{r}_in"] = float(res[r]["frames_in"])
                    s[f"{r}_superseded"] = float(res[r]["dropped"])
                    s[f"{r}_cpu_s"] = round(res[r]["cpu_s"], 2)
            s["src_cpu_s"] = round(src.get("cpu_s", float("nan")), 2)
            per[label].append(s)
            print(
                f"trial {t + 1}/{trials} {label:10s} n={n:6d} delivered {s['delivered_fps']:8.0f} f/s  "
                f"source {s['source_fps']:8.0f} f/s  loss {s['loss_pct']:6.2f}%  "
                f"p50 {s.get('p50', float('nan')):9.1f} us  p99 {s.get('p99', float('nan')):9.1f} us  "
                f"cpu s src/r1/r2 {s['src_cpu_s']}/{s.get('r1_cpu_s')}/{s.get('r2_cpu_s')}",
                flush=True,
            )

    figures: dict[str, dict[str, Any]] = {}
    for label, rate, policy, nodrop, n in runs:
        med = median_of(per[label], ("delivered_fps", "source_fps", "loss_pct", "p50", "p90", "p99"))
        row: dict[str, Any] = {
            "delivered_fps": med.get("delivered_fps", float("nan")),
            "source_fps": med.get("source_fps", float("nan")),
            "loss_pct": med.get("loss_pct", float("nan")),
            "e2e_p50_us": med.get("p50", float("nan")),
            "e2e_p90_us": med.get("p90", float("nan")),
            "e2e_p99_us": med.get("p99", float("nan")),
            "frames": n,
            "policy": policy + ("+nodrop" if nodrop else ""),
        }
        figures[f"chain {label}"] = row
    title = f"bench_chain: source -> r1 -> r2 -> sink (3 hops, 2 Runners), median of {trials} trial(s)"
    print()
    print_table(figures, title)
    print("max: latency is queueing under overload; paced rows are the end-to-end figures")
    path = write_result(
        "chain",
        {
            "title": title,
            "figures": figures,
            "params": {"count": count, "trials": trials, "paced_s": paced_s, "transport": "ipc",
                       "decode_included": True, "quick": args.quick},
            "per_trial": per,
            "elapsed_s": round(time.monotonic() - t_start, 1),
        },
    )
    print(f"wrote {path.relative_to(common.REPO_DIR)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
