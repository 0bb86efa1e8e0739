"""Soak: the whole pipeline for a long replay run; memory stays flat and nothing is lost uncounted.

The stack (``tests.faultstack.pipeline_launch``, under the real supervisor, the demo's heartbeat
settings): replay looping the process-replay input (a naive user's 31 s mammoth take at 30 Hz,
``seq`` continuing across loops) -> mapping, classify, blend -> recorder, plus the servo service
on the fake bus and the browser stage (``--no-servo``, ``--no-stage`` leave them out).

Measured:

- **Memory**: every ``--sample-s`` seconds, the RSS (psutil) of every service process, of the
  servo's fake bus emulator and of the supervisor. After the warm-up (the first
  ``--warmup-frac`` of the run: imports done, caches and bounded buffers filled), growth is the
  median of the last few samples against the median of the first few after the warm-up.
  Criterion: under 5 % for every process.
- **Loss**: a subscriber in this process receives ``capture.skeleton``, ``mapping.direct``,
  ``classify.coupled`` and ``creature.pose`` and counts missing ``seq`` (every stage passes the
  skeleton's ``seq`` on, and the replay continues it across loops, so each stream must be
  gap-free); the stack is stopped with SIGINT (the recorder, started first, stops last and
  closes its file); the final heartbeat of every service, recorded in that file, gives what it
  published (``frames_out``) and what it dropped on purpose (``dropped``: superseded inputs of
  latest-value services; ``rejected``: invalid frames). Criteria: the recording holds exactly
  what was published on every topic, the subscriber missed nothing beyond the counted drops
  upstream of it (all of which are 0 on this path: mapping, classify and blend take every
  frame), and no service restarted.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/soak.py --minutes 30

Prints a table, writes ``bench/results/soak.json`` (with the RSS series) and exits 1 if a
criterion failed. ``tests/test_soak.py`` runs :func:`run_soak` for one minute.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:  # runnable as a script from any directory
    sys.path.insert(0, str(REPO))

import psutil

from bench.common import print_table, write_result
from protocol import frames as f
from protocol.codec import decode_strict
from protocol.recording import RecordingReader
from tests.faultstack import Watcher, pipeline_launch

#: RSS growth allowed after the warm-up, per process.
MAX_GROWTH_PCT = 5.0
#: Samples per window (start and end of the post-warm-up series) whose median is compared.
WINDOW = 3
#: Topics a subscriber in this process checks for gaps (each carries the skeleton's seq).
WATCHED = ("capture.skeleton", "mapping.direct", "classify.coupled", "creature.pose")
#: Which service publishes which topics (its heartbeat's frames_out is their sum).
PUBLISHES = {
    "replay": ("capture.skeleton",),
    "mapping": ("mapping.direct",),
    "classify": ("classify.coupled", "classify.state"),
    "blend": ("creature.pose",),
    "servo": ("servo.command", "servo.state"),
}
#: Services upstream of each watched topic (their counted drops could explain a gap there).
UPSTREAM = {
    "capture.skeleton": ("replay",),
    "mapping.direct": ("replay", "mapping"),
    "classify.coupled": ("replay", "classify"),
    "creature.pose": ("replay", "mapping", "classify", "blend"),
}


def _status(run_dir: Path, sup_pid: int) -> dict[str, Any] | None:
    try:
        data = json.loads((run_dir / "supervisor.json").read_text())
    except (OSError, ValueError):
        return None
    return data if data.get("pid") == sup_pid else None


def _rss(pid: int) -> int | None:
    try:
        return int(psutil.Process(pid).memory_info().rss)
    except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
        return None


def _children(pid: int) -> list[int]:
    try:
        return [c.pid for c in psutil.Process(pid).children(recursive=True)]
    except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
        return []


def missing_seqs(seqs: list[int]) -> tuple[int, int]:
    """(frames received, seqs missing between the first and the last received) of one stream."""
    if not seqs:
        return 0, 0
    uniq = sorted(set(seqs))
    return len(seqs), (uniq[-1] - uniq[0] + 1) - len(uniq)


def rss_growth(series: list[tuple[float, int]], warmup_s: float) -> dict[str, float]:
    """Growth of one process's RSS after ``warmup_s``: medians of the first and last windows."""
    post = [rss for t, rss in series if t >= warmup_s]
    if len(post) < 2 * WINDOW:
        return {"samples": float(len(post))}
    first = statistics.median(post[:WINDOW])
    last = statistics.median(post[-WINDOW:])
    return {
        "samples": float(len(post)),
        "rss_start_mb": round(first / 2**20, 1),
        "rss_end_mb": round(last / 2**20, 1),
        "rss_max_mb": round(max(post) / 2**20, 1),
        "growth_pct": round(100.0 * (last - first) / first, 2),
    }


def run_soak(
    minutes: float,
    *,
    sample_s: float = 5.0,
    warmup_frac: float = 0.2,
    servo: bool = True,
    stage: bool = True,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run the soak; returns ``{"ok", "failures", "figures", "rss", "loss", "params"}``."""
    duration_s = minutes * 60.0
    warmup_s = warmup_frac * duration_s
    base = Path(tempfile.mkdtemp(prefix="ps-", dir="/tmp"))  # short: ipc:// paths
    rec_dir = base / "rec"
    launch = base / "soak.toml"
    launch.write_text(
        pipeline_launch(
            rec_dir,
            name="soak",
            heartbeat_s=1.0,
            heartbeat_timeout_s=3.0,
            servos={"servo": {}} if servo else None,
            stage=stage,
            recorder_flush_s=0.5,  # the recorder's default, as the demo runs it
        )
    )
    env = dict(os.environ, PUPPET_RUN_BASE=str(base / "run"), OPENBLAS_NUM_THREADS="1")
    run_dir = base / "run" / "soak"
    err_path = base / "supervisor.err"
    with open(base / "supervisor.out", "wb") as out, open(err_path, "wb") as err:
        sup = subprocess.Popen(
            [sys.executable, "-m", "services.supervisor", str(launch), "--no-table"],
            cwd=REPO, stdout=out, stderr=err, env=env,
        )
    watch = Watcher(run_dir, [*WATCHED, "sys.heartbeat"])
    failures: list[str] = []
    rss: dict[str, list[tuple[float, int]]] = {}
    pids_seen: dict[str, set[int]] = {}
    try:
        status = watch.wait(
            lambda: (st := _status(run_dir, sup.pid)) and st["services"]
            and all(v["state"] == "running" for v in st["services"].values()) and st,
            60.0,
            lambda: "every service running: " + err_path.read_text()[-3000:],
        )
        names = list(status["services"])
        log(f"soak: {len(names)} services running ({', '.join(names)}); {minutes:g} min, "
            f"RSS every {sample_s:g} s, warm-up {warmup_s:.0f} s")
        t0 = time.monotonic()
        next_sample = t0
        next_report = t0 + 60.0
        while (now := time.monotonic()) < t0 + duration_s:
            if sup.poll() is not None:
                raise RuntimeError(f"supervisor exited early ({sup.returncode}): "
                                   + err_path.read_text()[-3000:])
            if now >= next_sample:
                next_sample += sample_s
                st = _status(run_dir, sup.pid)
                t = now - t0
                procs: dict[str, int] = {"supervisor": sup.pid}
                for name, v in (st or {}).get("services", {}).items():
                    if v["pid"] and v["state"] == "running":
                        procs[name] = v["pid"]
                        pids_seen.setdefault(name, set()).add(v["pid"])
                        for i, child in enumerate(_children(v["pid"])):
                            procs[f"{name}.child{i}" if i else f"{name}.child"] = child
                for name, pid in procs.items():
                    value = _rss(pid)
                    if value is not None:
                        rss.setdefault(name, []).append((t, value))
            if now >= next_report:
                next_report += 60.0
                pose = watch.topics["creature.pose"].seq
                log(f"  {now - t0:6.0f} s: {len(pose)} creature poses received, RSS "
                    + ", ".join(f"{n} {s[-1][1] / 2**20:.0f}" for n, s in rss.items()) + " MB")
            watch.pump(min(100.0, max(0.0, (min(next_sample, t0 + duration_s) - time.monotonic()) * 1000)))
        final_status = _status(run_dir, sup.pid) or {}
        sup.send_signal(signal.SIGINT)
        # Keep receiving while the stack drains and stops (the recorder stops last).
        watch.wait(lambda: sup.poll() is not None, 60.0, "the supervisor to stop")
        if sup.returncode != 0:
            failures.append(f"supervisor exit code {sup.returncode}")
    finally:
        watch.close()
        if sup.poll() is None:
            sup.kill()
            sup.wait(10)

    # -- what was published, recorded and dropped ---------------------------------------------
    files = sorted(rec_dir.glob("rec-*.mcap"))
    recorded: dict[str, int] = {}
    final_hb: dict[str, f.Heartbeat] = {}
    truncated = False
    for p in files:
        with RecordingReader(p) as reader:
            for msg in reader.messages():
                recorded[msg.topic] = recorded.get(msg.topic, 0) + 1
                if msg.topic == "sys.heartbeat":
                    beat = decode_strict(msg.payload)
                    assert isinstance(beat, f.Heartbeat)
                    final_hb[beat.service] = beat  # the last one of each service: at its close
            truncated = truncated or reader.truncated
    # The recorder splits its output every split_s (default 300 s), so a long run leaves
    # several complete files; more than that would mean a recorder restart.
    from services.recorder.node import RecorderConfig

    expected_files = 1 + int(minutes * 60 // RecorderConfig().split_s)
    if not 1 <= len(files) <= expected_files + 1:
        failures.append(f"{len(files)} recordings (expected about {expected_files}: a recorder restarted?)")
    if truncated:
        failures.append("the recording is truncated")
    restarts = {n: v["restarts"] for n, v in final_status.get("services", {}).items() if v["restarts"]}
    if restarts:
        failures.append(f"services restarted: {restarts}")

    loss: dict[str, dict[str, Any]] = {}
    for service, topics in PUBLISHES.items():
        hb = final_hb.get(service)
        if hb is None:
            if service != "servo" or servo:
                failures.append(f"no final heartbeat of {service} in the recording")
            continue
        got = sum(recorded.get(t, 0) for t in topics)
        row = {"published": hb.frames_out, "recorded": got, "lost_to_recorder": hb.frames_out - got}
        loss[service] = row
        if got != hb.frames_out:
            failures.append(f"{service}: published {hb.frames_out} frames on {topics}, {got} recorded")
    for topic in WATCHED:
        received, missing = missing_seqs(watch.topics[topic].seq)
        counted = sum(final_hb[s].dropped + final_hb[s].rejected for s in UPSTREAM[topic] if s in final_hb)
        loss[topic] = {"received": received, "missing": missing, "counted_drops": counted}
        if received == 0:
            failures.append(f"the subscriber received nothing on {topic}")
        if missing > counted:
            failures.append(f"{topic}: {missing} seqs missing at the subscriber, {counted} drops counted")
    for service, beat in final_hb.items():
        if service in loss:
            loss[service]["dropped"] = beat.dropped
            loss[service]["rejected"] = beat.rejected
        else:
            loss[service] = {"frames_in": beat.frames_in, "dropped": beat.dropped,
                             "rejected": beat.rejected}

    # -- memory --------------------------------------------------------------------------------
    memory = {name: rss_growth(series, warmup_s) for name, series in rss.items()}
    for name, m in memory.items():
        if "growth_pct" not in m:
            failures.append(f"{name}: only {m['samples']:.0f} RSS samples after the warm-up")
        elif m["growth_pct"] >= MAX_GROWTH_PCT:
            failures.append(f"{name}: RSS grew {m['growth_pct']:.1f} % after the warm-up")

    shutil.rmtree(base, ignore_errors=True)
    return {
        "ok": not failures,
        "failures": failures,
        "params": {"minutes": minutes, "sample_s": sample_s, "warmup_s": warmup_s,
                   "servo": servo, "stage": stage, "max_growth_pct": MAX_GROWTH_PCT},
        "memory": memory,
        "loss": loss,
        "recorded": recorded,
        "rss_series_mb": {n: [[round(t, 1), round(v / 2**20, 2)] for t, v in s] for n, s in rss.items()},
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--sample-s", type=float, default=5.0, help="RSS sampling period")
    ap.add_argument("--warmup-frac", type=float, default=0.2, help="warm-up share of the run")
    ap.add_argument("--no-servo", action="store_true", help="leave the servo service out")
    ap.add_argument("--no-stage", action="store_true", help="leave the stage out")
    ap.add_argument("--name", default="soak", help="result file bench/results/NAME.json")
    args = ap.parse_args()
    res = run_soak(args.minutes, sample_s=args.sample_s, warmup_frac=args.warmup_frac,
                   servo=not args.no_servo, stage=not args.no_stage)
    print()
    print_table(res["memory"], f"RSS after the warm-up ({args.minutes:g} min run)")
    print_table(res["loss"], "published, recorded, received, dropped")
    figures: dict[str, dict[str, Any]] = {}
    for name, m in res["memory"].items():
        if "growth_pct" in m:
            figures[f"soak {name}"] = {"rss_mb": m["rss_end_mb"], "rss_growth_pct": m["growth_pct"]}
    for topic in WATCHED:
        row = res["loss"][topic]
        figures[f"soak {topic}"] = {"received": row["received"], "missing": row["missing"],
                                    "counted_drops": row["counted_drops"]}
    path = write_result(args.name, {**res, "figures": figures})
    print("PASS" if res["ok"] else "FAIL: " + "; ".join(res["failures"]))
    print(f"wrote {path}")
    return 0 if res["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
