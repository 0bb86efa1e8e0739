"""End-to-end latency of the puppetry pipeline through real processes, at 30 Hz and 120 Hz input.

The stack runs under the supervisor (``python -m services.supervisor``), every service its own
process on the ipc:// bus: the process-replay input played through a capture service
(``source = "replay"``, as launch/demo.toml does: restamped as a live capture, ``t_ns`` and
``src_t_ns`` become the publish time, and conditioned there, once), mapping, classify and blend. 30 Hz is the
recording at speed 1, 120 Hz the same recording at speed 4 (the frames come 4x as often; the
cost per frame does not depend on the motion). This process is a separate subscriber to
``creature.pose``: latency = ``monotonic_ns()`` at receipt (after decoding) minus the frame's
``src_t_ns``, i.e. capture poll -> capture publish -> mapping and classify -> blend -> subscriber
(3 bus hops, two of them in parallel). The first second of each run is discarded (start-up).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_latency.py [--quick]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import itertools
import shutil
import subprocess
import sys
import time

import common
from common import print_table, short_run_dir, stop_process, summarize, write_result

from tests import process_replay as pr
from tests.faultstack import pipeline_launch


def run_rate(rate_hz: float, seconds: float) -> dict[str, float]:
    """Latency (us) and counts for one input rate."""
    from protocol import codec
    from protocol import frames as f
    from services.runtime.bus import Bus

    base = short_run_dir("lat")
    env = {**os.environ, "PUPPET_RUN_BASE": str(base / "run"), "OPENBLAS_NUM_THREADS": "1"}
    # The synthetic take starts at time 0 and the replay leaves a zero src_t_ns alone ("no
    # source time"), so the first frame of every loop would carry none: start its clock at 1 s.
    from protocol.recording import write_frames

    take = base / "take.mcap"
    frames = pr.load_input()
    for sk in frames:
        sk.t_ns += 1_000_000_000
        sk.src_t_ns += 1_000_000_000
    write_frames(take, [("capture.skeleton", sk) for sk in frames])
    launch = base / "lat.toml"
    # mapping/classify/blend fed by the looping capture (no recorder: only the pipeline's hops).
    launch.write_text(pipeline_launch(
        None, name="lat", heartbeat_s=0.5, heartbeat_timeout_s=3.0, wait_subscribers_s=5.0,
        take=take, replay={"speed": rate_hz / 30.0, "loop": True}, capture=True,
    ))
    proc = subprocess.Popen([sys.executable, "-m", "services.supervisor", str(launch), "--no-table"],
                            cwd=common.REPO_DIR, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    lat: list[float] = []
    partial = received = 0
    seqs: list[int] = []
    try:
        run_dir = base / "run" / "lat"
        deadline = time.monotonic() + 15.0
        while not (run_dir / "peers").is_dir() and time.monotonic() < deadline:
            time.sleep(0.01)
        bus = Bus("_bench", run_dir, ["creature.pose"], publish=False)
        first: int | None = None
        end = time.monotonic() + seconds + 8.0
        while time.monotonic() < end:
            if bus.sub.poll(20):
                for topic, payload in bus.recv_all():
                    now = time.monotonic_ns()
                    fr = codec.decode_strict(payload)
                    assert isinstance(fr, f.CreaturePose)
                    received += 1
                    if first is None:
                        first = now
                        end = time.monotonic() + seconds + 1.0
                    if now - first < 1_000_000_000:
                        continue  # start-up second
                    lat.append((now - fr.src_t_ns) / 1e3)
                    seqs.append(fr.seq)
                    partial += bool(fr.flags & f.POSE_PARTIAL)
            else:
                bus.refresh_peers()
        bus.close()
    finally:
        stop_process(proc, 15)
        shutil.rmtree(base, ignore_errors=True)
    s = summarize(lat)
    gaps = sum(max(0, b - a - 1) for a, b in itertools.pairwise(seqs))
    return {"p50_us": s.get("p50", float("nan")), "p90_us": s.get("p90", float("nan")),
            "p99_us": s.get("p99", float("nan")), "max_us": s.get("max", float("nan")),
            "frames": float(len(lat)), "missing_seq": float(gaps), "partial": float(partial)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="5 s per rate instead of 20 s")
    args = ap.parse_args()
    seconds = 5.0 if args.quick else 20.0
    figures = {f"{hz:g} Hz": run_rate(hz, seconds) for hz in (30.0, 120.0)}
    print_table(figures, "end-to-end latency, capture src_t_ns -> creature.pose at a subscriber (us)")
    write_result("latency", {
        "title": "end-to-end latency replay -> mapping/classify -> blend -> subscriber (us)",
        "figures": figures,
        "ratios": {"e2e_p99_ms_30hz": round(figures["30 Hz"]["p99_us"] / 1e3, 2),
                   "e2e_p99_ms_120hz": round(figures["120 Hz"]["p99_us"] / 1e3, 2)},
        "params": {"seconds_per_rate": seconds, "input": str(pr.INPUT.relative_to(common.REPO_DIR)),
                   "goal_p99_ms": 10.0},
    })


if __name__ == "__main__":
    main()
