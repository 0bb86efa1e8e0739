"""Load (issue 17 item 10): a show stack under a garbage flood from a rogue local publisher.

The stack is the demo pipeline under the supervisor (``tests/faultstack.py``): replay (looping the
process-replay take at real time) -> mapping, classify, blend -> creature.pose -> the servo service
on the fake Dynamixel bus (12 servos, 100 Hz loop, 100 ms bus watchdog), plus the recorder. Launch
defaults: heartbeat every 1 s, a service silent for 3 s is killed.

The rogue is what any process of the same user can do (docs/security.md): it binds a publisher of
its own and announces it in the run directory's ``peers/`` like a service, so every subscriber of
the stack dials it. It then sends, at ``--rate`` messages/s in 5 ms bursts, a mix of garbage on
real topics: valid-schema skeletons with random joints (mapping, classify, recorder take them
in), valid-schema creature poses for another rig (the servo refuses them, the recorder records
them), valid-schema direct/coupled poses for another rig (blend), and undecodable bytes on
``capture.skeleton``, ``creature.pose`` and ``sys.estop`` (rejected by every decoder).

Measured from a watcher on the bus (the figures use the services' own clocks: ``t_ns`` stamps):

- servo goal writes (one ``servo.command`` per sync write): rate per 1 s window (min, p1,
  median), the longest gap between two writes, how many gaps exceeded 20 ms and the 100 ms
  watchdog, before and during the flood;
- heartbeats: per service, the longest gap between two (stamped) heartbeats and how many were
  missed (a gap over 1.5 periods counts the periods it skipped), and supervisor restarts;
- the recorder's RSS before, at its peak during, and 5 s after the flood;
- what the services refused: ``rejected`` (undecodable), ``refused`` (valid but meaningless),
  ``dropped`` (latest-value and queue drops) from their heartbeats, over the flood.

Measured here (2 shared cores, load average 3-8 from other work, the stack at nice 5; the
rogue reached 30-45k messages/s): before the item 10 budgets classify missed 4 heartbeats and was
killed once, the recorder went from 27 to 118 MB and stayed there, the servo fell to 33 Hz with
gaps up to 226 ms; after, no heartbeat missed and no restart, the recorder peaks at about 50 MB
(its queue is bounded) and shrinks a little after, but the servo still falls to about 40 Hz with
gaps up to about 240 ms: its loop no longer waits for input (tests/test_flood_budget.py shows
that on a fake clock), it waits for a CPU, which a dozen busy processes on two cores share.

Where the servo's time went under the flood (2026-12-20, a CPU-time profile and per-call timers
in the servo process, schedstat and /proc states from outside): reading input was 82 % of the
loop's CPU (200 messages a tick), the SDK spun while waiting for telemetry replies, the loop
thread was runnable 60 % of the time and got about 13 % of a CPU; even at nice -10 its 10 ms
sleeps ended up to 136 ms late (a nice -10 probe: 95 ms; a SCHED_FIFO probe: 7 ms), and a late
telemetry reply cost the sync-read fallback's three packet timeouts (up to 115 ms without a
write). What changed: garbage screened from its bytes before decoding or latest-value selection
(counted, never decoded), 32 messages a tick, reads as frames, reply waits that sleep, the first
failed fast read of a run deferred, launch-file nice effective under autogroup, short CPU slices,
and the opt-in ``realtime_priority``. Servo writes during the flood on the shared machine (load
average 6-14 from other work, the rogue at 30-59k messages/s), mean / min 1 s window / longest
gap / gaps over the 100 ms watchdog: before (4 runs) 60-75 Hz / 32-43 Hz / 203-270 ms / 11-23;
after, default (8 runs) 85-96 Hz / 50-74 Hz / 70-196 ms / 0-7; after, ``realtime_priority = 50``
(``--servo-realtime 50``, 4 runs) 97-99 Hz / 81-92 Hz / 39-99 ms / 0. No heartbeat missed, no
restart. The variants are in ``flood.json`` under ``variants``.

Session 11 (2026-12-21): launch/demo.toml now sets ``realtime_priority = 50`` and this bench
defaults to it. With the helper of another engineer loading one core, 7 runs still showed 0-2
gaps over the watchdog (99-141 ms); the servo log showed the sync-read fallback and its retry
behind them (three packet timeouts at 16 ms latency, about 100 ms in one call). With staged
telemetry (one read on the wire per call, ``hw/dynamixel/sdk_bus.py``), interleaved A/B runs gave
4 gaps before and 1 after in 3 pairs, and the final 4 runs (load 1.6-7.6) 96.6-98.5 Hz / 82-91 Hz /
39-92 ms / 0; one recorder heartbeat (nice 10) came 1.6 s after the previous in one run, no
restart. The run records the scheduling the servo actually got (``servo scheduling``).

Writes ``bench/results/flood.json`` (with every earlier label's runs under ``variants``) and a
copy of its figures under ``load`` in ``bench/results/hardening.json`` (other keys kept).

Usage: ``.venv/bin/python bench/bench_flood.py [--seconds 25] [--rate 62000] [--repeat 2]
[--servo-realtime 50] [--label after]``
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import random
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from common import REPO_DIR, RESULTS_DIR, machine_info, percentile, print_table, write_result

HEARTBEAT_S = 1.0
HEARTBEAT_TIMEOUT_S = 3.0
SERVO_PERIOD_MS = 10.0  # mammoth.toml [loop] rate_hz = 100
WATCHDOG_MS = 100.0  # mammoth.toml [safety] bus_watchdog_ms


# -- the rogue ------------------------------------------------------------------------------------


def rogue_main(run_dir: str, seconds: float, rate: float, ready_path: str) -> int:
    """The rogue publisher (a child process): announce like a service, then flood."""
    sys.path.insert(0, str(REPO_DIR))
    from protocol import codec
    from protocol import frames as f
    from services.runtime.bus import Bus

    rng = random.Random(17)
    bus = Bus("zz-rogue", Path(run_dir), [], publish=True)
    payloads: list[tuple[bytes, bytes]] = []
    for i in range(64):
        sk = f.Skeleton(
            seq=rng.randrange(1 << 30), src_t_ns=rng.randrange(1 << 62), source="rogue",
            pos=[rng.uniform(-2.0, 2.0) for _ in range(3 * f.NUM_JOINTS)],
            conf=[rng.random() for _ in range(f.NUM_JOINTS)], flags=f.SKEL_TRACKED,
        )
        payloads.append((b"capture.skeleton", codec.encode(sk)))
        pose = f.CreaturePose(seq=rng.randrange(1 << 30), t_ns=rng.randrange(1 << 62), dof_set=f"rogue{i}",
                              values=[rng.uniform(-1, 1) for _ in range(12)])
        payloads.append((b"creature.pose", codec.encode(pose)))
        payloads.append((b"mapping.direct", codec.encode(f.DirectPose(seq=i, dof_set="rogue", values=[0.0] * 12))))
        payloads.append((b"classify.coupled", codec.encode(f.CoupledPose(seq=i, dof_set="rogue", values=[0.0] * 12))))
        junk = bytes(rng.randrange(256) for _ in range(rng.randrange(8, 300)))
        payloads.append((b"capture.skeleton", b"\xc1" + junk))
        payloads.append((b"creature.pose", b"\xc1" + junk))
        payloads.append((b"sys.estop", b"\xc1" + junk))
    rng.shuffle(payloads)
    time.sleep(1.0)  # every subscriber rescans peers/ at 5 Hz
    Path(ready_path).write_text("ready")
    import zmq

    assert bus.pub is not None
    sent = dropped = 0
    burst_s = 0.005
    per_burst = max(1, int(rate * burst_s))
    t0 = time.monotonic()
    nxt = t0
    k = 0
    n = len(payloads)
    while time.monotonic() - t0 < seconds:
        for _ in range(per_burst):
            topic, payload = payloads[k % n]
            k += 1
            try:
                bus.pub.send_multipart((topic, payload), flags=zmq.NOBLOCK)
                sent += 1
            except zmq.Again:
                dropped += 1
        nxt += burst_s
        delay = nxt - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        elif delay < -0.5:
            nxt = time.monotonic()  # cannot keep up: no catch-up burst
    elapsed = time.monotonic() - t0
    bus.close(linger_ms=0)
    print(json.dumps({"sent": sent, "send_dropped": dropped, "seconds": round(elapsed, 2),
                      "rate_sent": round(sent / elapsed)}))
    return 0


# -- the measurement ------------------------------------------------------------------------------


def _rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def _servo_figures(stamps: list[int], t_from: int, t_to: int) -> dict[str, float]:
    ts = sorted(t for t in stamps if t_from <= t < t_to)
    if len(ts) < 2:
        return {"writes": float(len(ts))}
    gaps = [(b - a) / 1e6 for a, b in itertools.pairwise(ts)]
    windows: list[float] = []
    w = t_from
    while w + 1_000_000_000 <= t_to:
        windows.append(float(sum(1 for t in ts if w <= t < w + 1_000_000_000)))
        w += 1_000_000_000
    return {
        "writes": float(len(ts)),
        "rate_mean_hz": round(len(ts) / ((t_to - t_from) / 1e9), 1),
        "rate_min_hz": min(windows) if windows else float("nan"),
        "rate_p1_hz": round(percentile(windows, 1), 1) if windows else float("nan"),
        "rate_p50_hz": round(percentile(windows, 50), 1) if windows else float("nan"),
        "max_gap_ms": round(max(gaps), 1),
        "p99_gap_ms": round(percentile(gaps, 99), 1),
        "gaps_over_20ms": float(sum(1 for g in gaps if g > 20.0)),
        "gaps_over_watchdog": float(sum(1 for g in gaps if g > WATCHDOG_MS)),
    }


def _hb_figures(hbs: list[Any], t_from: int, t_to: int) -> dict[str, float]:
    by_pid: dict[int, list[int]] = {}
    for hb in hbs:
        if t_from <= hb.t_ns < t_to:
            by_pid.setdefault(hb.pid, []).append(hb.t_ns)
    gaps: list[float] = []
    missed = 0
    for ts in by_pid.values():
        ts.sort()
        for a, b in itertools.pairwise(ts):
            g = (b - a) / 1e9
            gaps.append(g)
            if g > 1.5 * HEARTBEAT_S:
                missed += round(g / HEARTBEAT_S) - 1
    return {"heartbeats": float(sum(len(v) for v in by_pid.values())),
            "max_gap_s": round(max(gaps), 2) if gaps else float("nan"), "missed": float(missed),
            "pids": float(len(by_pid))}


def _counts(hbs: list[Any], t_from: int, t_to: int) -> dict[str, float]:
    """Rejected/refused/dropped/frames_in over [t_from, t_to) from one pid's heartbeats."""
    inside = [h for h in hbs if t_from <= h.t_ns < t_to]
    if len(inside) < 2:
        return {}
    pid = inside[-1].pid
    mine = [h for h in inside if h.pid == pid]
    a, b = mine[0], mine[-1]
    return {"frames_in": float(b.frames_in - a.frames_in), "rejected": float(b.rejected - a.rejected),
            "refused": float(b.refused - a.refused), "dropped": float(b.dropped - a.dropped)}


def demo_realtime_priority() -> int:
    """The servo's ``realtime_priority`` in launch/demo.toml, the show launch file (0 if unset)."""
    import tomllib

    doc = tomllib.loads((REPO_DIR / "launch" / "demo.toml").read_text())
    return int(doc["services"]["servo"].get("config", {}).get("realtime_priority", 0))


def _policy(pid: int) -> dict[str, float]:
    """A process's scheduling: ``fifo`` 1 if SCHED_FIFO, and its real-time priority."""
    try:
        return {"fifo": float(os.sched_getscheduler(pid) == os.SCHED_FIFO),
                "rt_priority": float(os.sched_getparam(pid).sched_priority)}
    except OSError:
        return {"fifo": float("nan"), "rt_priority": float("nan")}


def run(seconds: float, rate: float, settle_s: float, recorder_nice: int = 10,
        servo_nice: int = 0, servo_realtime: int = 0) -> dict[str, Any]:
    sys.path.insert(0, str(REPO_DIR))
    from protocol import frames as f
    from tests.faultstack import Watcher, pipeline_launch
    from tests.test_supervisor import Stack

    base = Path(tempfile.mkdtemp(prefix="pfl-", dir="/tmp"))
    os.environ["PUPPET_RUN_BASE"] = str(base / "run")
    text = pipeline_launch(base / "rec", name="flood", heartbeat_s=HEARTBEAT_S,
                           heartbeat_timeout_s=HEARTBEAT_TIMEOUT_S, servos={"servo": {}})
    if recorder_nice:
        # As launch/demo.toml: the recorder can wait, the servo cannot.
        text = text.replace('[services.recorder]\ntype = "recorder"\n',
                            f'[services.recorder]\ntype = "recorder"\nnice = {recorder_nice}\n', 1)
        assert f"nice = {recorder_nice}" in text, "the recorder's table was not found"
    if servo_nice:
        # A show machine that grants the servo a higher priority (root or CAP_SYS_NICE).
        text = text.replace('[services.servo]\ntype = "servo"\n',
                            f'[services.servo]\ntype = "servo"\nnice = {servo_nice}\n', 1)
        assert f"nice = {servo_nice}" in text, "the servo's table was not found"
    if servo_realtime:
        # A show machine that lets the servo's loop run real-time (CAP_SYS_NICE or an rtprio limit).
        text = text.replace("[services.servo.config]\n",
                            f"[services.servo.config]\nrealtime_priority = {servo_realtime}\n", 1)
        assert f"realtime_priority = {servo_realtime}" in text, "the servo's config table was not found"
    stack = Stack(base, "flood", text)
    watch = Watcher(stack.run_dir, ["servo.command", "sys.heartbeat"], keep=["servo.command", "sys.heartbeat"])
    rogue: subprocess.Popen[bytes] | None = None
    try:
        watch.wait(lambda: (st := stack.status()) and all(v["state"] == "running" for v in st["services"].values()),
                   60.0, lambda: f"every service running: {stack.status()}\n{stack.stderr()[-3000:]}")
        watch.wait(lambda: len(watch.topics["servo.command"].t_ns) >= 200, 20.0, "servo goal writes")
        rec_pid = stack.svc("recorder")["pid"]
        servo_policy = _policy(int(stack.svc("servo")["pid"]))  # what the servo got, not what it asked for
        restarts0 = {k: v["restarts"] for k, v in stack.status()["services"].items()}  # type: ignore[index]
        rss: list[tuple[int, float]] = []

        def sample_for(s: float) -> None:
            end = time.monotonic() + s
            nxt = 0.0
            while time.monotonic() < end:
                watch.pump(20.0)
                if time.monotonic() >= nxt:
                    rss.append((time.monotonic_ns(), _rss_mb(rec_pid)))
                    nxt = time.monotonic() + 0.5

        t_base0 = time.monotonic_ns()
        sample_for(settle_s)
        ready = base / "rogue.ready"
        rogue = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "--rogue", str(stack.run_dir), str(seconds), str(rate),
             str(ready)], stdout=subprocess.PIPE)
        watch.wait(lambda: ready.exists(), 20.0, "the rogue publisher")
        t_flood0 = time.monotonic_ns()
        rss_before = rss[-1][1]
        sample_for(seconds)
        t_flood1 = time.monotonic_ns()
        out, _ = rogue.communicate(timeout=30)
        rogue_stats = json.loads(out.decode().strip().splitlines()[-1])
        rogue = None
        sample_for(settle_s)
        t_end = time.monotonic_ns()
        status = stack.status() or {}
        restarts = {k: v["restarts"] - restarts0.get(k, 0) for k, v in status.get("services", {}).items()}
        cmd = [fr.t_ns for fr in watch.topics["servo.command"].frames]
        hbs = [fr for fr in watch.topics["sys.heartbeat"].frames if isinstance(fr, f.Heartbeat)]
        services = sorted({h.service for h in hbs})
        figures: dict[str, dict[str, float]] = {
            "servo before flood": _servo_figures(cmd, t_base0, t_flood0),
            "servo during flood": _servo_figures(cmd, t_flood0, t_flood1),
        }
        hb_rows = {}
        for s in services:
            mine = [h for h in hbs if h.service == s]
            row = _hb_figures(mine, t_flood0, t_flood1 + 1_000_000_000)
            row["restarts"] = float(restarts.get(s, 0))
            row.update(_counts(mine, t_flood0, t_flood1 + 1_000_000_000))
            hb_rows[s] = row
            figures[f"heartbeats {s}"] = row
        during = [m for t, m in rss if t_flood0 <= t < t_flood1]
        after = [m for t, m in rss if t >= t_end - 1_000_000_000]
        figures["recorder rss"] = {"before_mb": round(rss_before, 1), "peak_during_mb": round(max(during), 1),
                                   "after_mb": round(after[-1] if after else rss[-1][1], 1)}
        log = stack.stderr()
        figures["servo log"] = {"watchdog_rearm_lines": float(log.count("re-arm")),
                                "heartbeat_kills": float(log.count("no heartbeat for")),
                                "realtime_not_permitted": float(log.count("not permitted"))}
        figures["servo scheduling"] = servo_policy
        return {"figures": figures, "rogue": rogue_stats,
                "params": {"seconds": seconds, "rate_target": rate, "settle_s": settle_s,
                           "heartbeat_s": HEARTBEAT_S, "heartbeat_timeout_s": HEARTBEAT_TIMEOUT_S,
                           "servo_period_ms": SERVO_PERIOD_MS, "watchdog_ms": WATCHDOG_MS}}
    finally:
        if rogue is not None:
            rogue.kill()
            rogue.wait()
        watch.close()
        stack.cleanup()
        shutil.rmtree(base, ignore_errors=True)


def summary_of(res: dict[str, Any]) -> dict[str, Any]:
    """One run's figures that matter for the spread: the servo during the flood, heartbeats
    missed and restarts over all services, the rogue's rate."""
    figs = res["figures"]
    hb = [v for k, v in figs.items() if k.startswith("heartbeats ")]
    return {"servo during flood": figs["servo during flood"],
            "heartbeats missed": sum(v.get("missed", 0.0) for v in hb),
            "restarts": sum(v.get("restarts", 0.0) for v in hb),
            "rogue rate_sent": res["rogue"].get("rate_sent")}


def spread_of(runs: list[dict[str, Any]]) -> dict[str, list[float]]:
    """[min, max] over runs of each servo-during-flood figure, heartbeats missed and restarts."""
    rows = [summary_of(r) for r in runs]
    out: dict[str, list[float]] = {}
    for key in rows[0]["servo during flood"]:
        vals = [r["servo during flood"][key] for r in rows]
        out[f"servo {key}"] = [min(vals), max(vals)]
    for key in ("heartbeats missed", "restarts", "rogue rate_sent"):
        vals = [float(r[key] or 0) for r in rows]
        out[key] = [min(vals), max(vals)]
    return out


def merge_into_hardening(doc: dict[str, Any]) -> Path:
    """Put ``doc`` under ``load`` in hardening.json (and its rows as ``load: ...`` figures);
    every other key, the machine of the other benchmarks included, is kept as it is."""
    path = RESULTS_DIR / "hardening.json"
    existing: dict[str, Any] = {}
    if path.exists():
        try:
            existing = json.loads(path.read_text())
        except (OSError, ValueError):
            existing = {}
    existing.setdefault("name", "hardening")
    existing.setdefault("title", "issue 17 hardening")
    figures = {k: v for k, v in (existing.get("figures") or {}).items() if not str(k).startswith("load: ")}
    figures.update({f"load: {k}": v for k, v in doc["figures"].items()})
    existing["figures"] = figures
    existing["load"] = doc
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(existing, indent=2) + "\n")
    os.replace(tmp, path)
    return path


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--rogue":
        return rogue_main(sys.argv[2], float(sys.argv[3]), float(sys.argv[4]), sys.argv[5])
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=25.0, help="flood duration (default 25)")
    ap.add_argument("--rate", type=float, default=62000.0, help="target flood rate, messages/s (default 62000)")
    ap.add_argument("--settle", type=float, default=5.0, help="seconds measured before and after the flood")
    ap.add_argument("--label", default="", help="a note stored with the figures (e.g. before/after)")
    ap.add_argument("--no-write", action="store_true", help="print only")
    ap.add_argument("--recorder-nice", type=int, default=10,
                    help="the recorder's launch-file nice (default 10, as launch/demo.toml; 0 = as the servo)")
    ap.add_argument("--servo-nice", type=int, default=0,
                    help="the servo's launch-file nice (negative needs root or CAP_SYS_NICE; default 0)")
    ap.add_argument("--servo-realtime", type=int, default=demo_realtime_priority(),
                    help="the servo's realtime_priority (SCHED_FIFO 1..99; needs CAP_SYS_NICE or an rtprio limit; "
                         "0: normal scheduling; default: launch/demo.toml's, %(default)s)")
    ap.add_argument("--repeat", type=int, default=1,
                    help="run the whole measurement this many times (a busy machine is noisy): the figures "
                         "of the last run, every run's servo and heartbeat figures under runs, their spread")
    args = ap.parse_args()
    runs: list[dict[str, Any]] = []
    for i in range(max(1, args.repeat)):
        res = run(args.seconds, args.rate, args.settle, args.recorder_nice, args.servo_nice, args.servo_realtime)
        print(json.dumps(res["rogue"]))
        print_table(res["figures"], f"garbage flood: {args.rate:g} msg/s for {args.seconds:g} s "
                                    f"(run {i + 1} of {max(1, args.repeat)})")
        runs.append(res)
    extra: dict[str, Any] = {}
    if len(runs) > 1:
        extra = {"runs": [summary_of(r) for r in runs], "spread": spread_of(runs)}
        print(json.dumps({"spread": extra["spread"]}))
    if args.no_write:
        return 0
    doc = {"title": "issue 17 item 10: a show stack under a garbage flood from a rogue local publisher",
           "label": args.label, **res, **extra,
           "settings": {"recorder_nice": args.recorder_nice, "servo_nice": args.servo_nice,
                        "servo_realtime": args.servo_realtime}}
    # Other settings measured before (other labels) are kept under variants, this one added.
    variants: dict[str, Any] = {}
    with contextlib.suppress(OSError, ValueError, AttributeError):
        variants = dict(json.loads((RESULTS_DIR / "flood.json").read_text()).get("variants") or {})
    variants[args.label or "unlabelled"] = {
        "settings": doc["settings"], "machine": machine_info(),
        "runs": [summary_of(r) for r in runs], **({"spread": extra["spread"]} if extra else {})}
    doc["variants"] = variants
    write_result("flood", doc)
    merge_into_hardening({**doc, "machine": machine_info()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
