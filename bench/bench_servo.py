"""Servo control loop through the real dynamixel-sdk on the fake bus, 1 Mbps wire time simulated.

For 12 servos (the mammoth puppet) and 20 servos (one per mammoth DOF):

- **max loop rate**: the servo service's ``on_tick`` (goal sync write every cycle, fast sync read
  of the 21-byte telemetry block every 4th cycle) run back to back for ``--seconds``; cycles per
  second, and the time of write-only and telemetry cycles. Goal: >= 100 Hz.
- **latency**: the loop paced at 100 Hz, creature poses arriving at 30 Hz at random phases (the
  node's ``on_frame``, as the runner calls it when the pose is received); time from pose received
  to the completion of the first goal sync write that follows it (``ServoNode.latency``). With
  interpolation (the default) that write starts the motion toward the pose, which is reached
  one pose interval later by design (see services/servo/core.py).
- **bring-up**: ``ServoNode.start`` on a fresh fake bus, in group packets (as the service does)
  and one servo at a time (its fallback): milliseconds and transactions; and again on the
  same bus, as a restarted service finds it (configured, torque on).

The emulator (``hw.fakebus``) runs as its own process with ``--simulate-wire`` (it sleeps each
packet's transmission time at 1 Mbps and the return delay, 0 after configuration).

Usage: ``.venv/bin/python bench/bench_servo.py [--seconds S] [--quick]``
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from common import print_table, summarize, write_result

REPO = Path(__file__).resolve().parents[1]


def puppet_toml(n: int) -> str:
    """A puppet of ``n`` servos: the mammoth's for 12, else one servo per mammoth DOF."""
    if n == 12:
        return (REPO / "hw/dynamixel/puppets/mammoth.toml").read_text()
    from puppetry.creatures import load_creature

    c = load_creature("mammoth")
    head = (REPO / "hw/dynamixel/puppets/mammoth.toml").read_text().split("[[servo]]")[0]
    out = [head]
    for i, d in enumerate(c.dofs[:n]):
        lo, hi = int(2048 + 651.9 * d.lower) - 35, int(2048 + 651.9 * d.upper) + 35
        out.append(
            f'[[servo]]\nid = {i + 1}\nmodel = "XL430-W250"\ndof = "{d.name}"\nscale = 651.9\n'
            f"offset_ticks = 2048\ndirection = 1\nmin_ticks = {lo}\nmax_ticks = {hi}\nrest_ticks = 2048\n"
            "max_speed_tps = 2000\nmax_accel_tps2 = 20000\n\n"
        )
    return "".join(out)


def run_case(n: int, seconds: float) -> dict[str, object]:
    import numpy as np

    from hw.dynamixel.fake import fakebus_for
    from hw.dynamixel.puppet_file import load_puppet
    from protocol import frames as f
    from services.servo.node import ServoNode, ServoServiceConfig

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"puppet{n}.toml"
        path.write_text(puppet_toml(n))
        puppet = load_puppet(path)
        with fakebus_for(puppet, simulate_wire=True) as fb:
            node = ServoNode("bench", ServoServiceConfig(puppet=str(path), port=fb.port, telemetry_every=4))
            node.start(time.monotonic_ns())
            names = node.core.dof_names
            rng = np.random.default_rng(0)
            seq = 0

            def send_pose() -> None:
                nonlocal seq
                now = time.monotonic_ns()
                v = list(rng.uniform(-0.1, 0.1, len(names)))
                node.on_frame("creature.pose", f.CreaturePose(seq=seq, t_ns=now, src_t_ns=now,
                                                              dof_set=node.core.dof_set, values=v), now)
                seq += 1

            # 1) back to back
            write_us: list[float] = []
            tel_us: list[float] = []
            end = time.monotonic() + seconds
            cycles = 0
            t0 = time.monotonic()
            while time.monotonic() < end:
                if cycles % 3 == 0:
                    send_pose()
                a = time.monotonic_ns()
                node.on_tick(a)
                dt = (time.monotonic_ns() - a) / 1e3
                (tel_us if node._cycle % 4 == 0 else write_us).append(dt)
                cycles += 1
            rate = cycles / (time.monotonic() - t0)
            errors_fast = node.bus.stats.errors if node.bus else -1

            # 2) paced at 100 Hz, poses at 30 Hz with random phase
            node.latency.samples.clear()
            period = 0.01
            nxt = time.monotonic() + period
            next_pose = time.monotonic() + rng.uniform(0, 1 / 30)
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                now = time.monotonic()
                if now >= next_pose:
                    send_pose()
                    next_pose += 1 / 30 + rng.uniform(-0.003, 0.003)
                if now >= nxt:
                    node.on_tick(time.monotonic_ns())
                    nxt += period
                wait = min(nxt, next_pose) - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
            lat_ms = list(node.latency.samples)
            stats = node.bus.stats.as_dict() if node.bus else {}
            node.close(time.monotonic_ns())
    return {
        "servos": n,
        "max_loop_hz": round(rate, 1),
        "write_cycle_us": summarize(write_us),
        "telemetry_cycle_us": summarize(tel_us),
        "latency_us": summarize([x * 1000 for x in lat_ms]),
        "bus_errors_back_to_back": errors_fast,
        "bus": stats,
    }


def bring_up_case(n: int, repeats: int) -> dict[str, object]:
    """``ServoNode.start`` on a fresh fake bus (factory defaults, so the configuration is
    written), in group packets (the service's way) and one servo at a time (the fallback):
    wall time and transactions, ``repeats`` times each."""
    from hw.dynamixel.fake import fakebus_for
    from hw.dynamixel.puppet_file import load_puppet
    from hw.dynamixel.sdk_bus import DynamixelBus
    from services.servo.node import ServoNode, ServoServiceConfig

    out: dict[str, object] = {"servos": n}
    group = DynamixelBus.bring_up
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"puppet{n}.toml"
        path.write_text(puppet_toml(n))
        puppet = load_puppet(path)
        for how in ("group", "one_by_one"):
            ms: list[float] = []
            again_ms: list[float] = []
            txns = again_txns = ok = 0
            try:
                if how == "one_by_one":
                    DynamixelBus.bring_up = lambda self, specs: {}  # type: ignore[method-assign]
                for _ in range(repeats):
                    with fakebus_for(puppet, simulate_wire=True) as fb:
                        node = ServoNode("bench", ServoServiceConfig(puppet=str(path), port=fb.port))
                        t0 = time.perf_counter()
                        node.start(time.monotonic_ns())
                        ms.append((time.perf_counter() - t0) * 1e3)
                        txns = node.bus.stats.transactions if node.bus else -1
                        ok = sum(s.status == "ok" for s in node.servos)
                        # A restart: the port let go as a killed service leaves it (servos
                        # configured, torque on), then a new node on it.
                        if node.bus:
                            node.bus.close()
                        node = ServoNode("bench", ServoServiceConfig(puppet=str(path), port=fb.port))
                        t0 = time.perf_counter()
                        node.start(time.monotonic_ns())
                        again_ms.append((time.perf_counter() - t0) * 1e3)
                        again_txns = node.bus.stats.transactions if node.bus else -1
                        node.close(time.monotonic_ns())
            finally:
                DynamixelBus.bring_up = group  # type: ignore[method-assign]
            out[how] = {"start_ms": summarize(ms), "transactions": txns, "servos_ok": ok,
                        "restart_ms": summarize(again_ms), "restart_transactions": again_txns}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    seconds = 1.5 if args.quick else args.seconds
    cases = [run_case(n, seconds) for n in (12, 20)]
    figures = {}
    for c in cases:
        lat = c["latency_us"]  # type: ignore[index]
        w = c["write_cycle_us"]  # type: ignore[index]
        t = c["telemetry_cycle_us"]  # type: ignore[index]
        figures[f"{c['servos']} servos"] = {
            "loop_hz": c["max_loop_hz"],
            "goal_100hz": bool(c["max_loop_hz"] >= 100),  # type: ignore[operator]
            "write_cycle_p50_us": w.get("p50"),
            "telemetry_cycle_p50_us": t.get("p50"),
            "telemetry_cycle_p99_us": t.get("p99"),
            "latency_p50_us": lat.get("p50"),
            "latency_p99_us": lat.get("p99"),
        }
    print_table(figures, "servo loop (real SDK, fake bus, 1 Mbps wire time)")
    bring_ups = [bring_up_case(n, 2 if args.quick else 5) for n in (12, 20)]
    bring_up_figures = {}
    for b in bring_ups:
        g, o = b["group"], b["one_by_one"]  # type: ignore[index]
        bring_up_figures[f"{b['servos']} servos"] = {
            "group_ms_p50": g["start_ms"].get("p50"), "group_transactions": g["transactions"],
            "one_by_one_ms_p50": o["start_ms"].get("p50"), "one_by_one_transactions": o["transactions"],
            "restart_group_ms_p50": g["restart_ms"].get("p50"),
            "restart_one_by_one_ms_p50": o["restart_ms"].get("p50"),
            "all_ok": bool(g["servos_ok"] == o["servos_ok"] == b["servos"]),
        }
    print_table(bring_up_figures, "bring-up: ServoNode.start on a fresh fake bus (1 Mbps wire time)")
    path = write_result("servo", {
        "figures": figures, "cases": cases, "bring_up": bring_up_figures, "bring_up_cases": bring_ups,
        "seconds": seconds, "telemetry_every": 4, "wire": "1 Mbps simulated",
        "latency_definition": "creature pose received (on_frame) -> first goal sync write completed after it",
    })
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
