"""Transaction times of the real dynamixel-sdk against the fake bus (hw.fakebus) over a pty.

For 12 and 20 servos, with and without the wire time of 1 Mbps simulated (return delay 0):
sync write of goal positions (4 bytes), sync read and fast sync read of a telemetry block
(present load .. present position, 126..135, 10 bytes), and one control cycle as the servo
service runs it (sync write every cycle, fast sync read every 4th) as a loop rate.
Figures are milliseconds (``_ms``) or Hz; each is the median of ``--calls`` calls, with p90.

Usage: ``.venv/bin/python bench/bench_fakebus.py [--calls N]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from common import percentile, print_table, write_result
from dynamixel_sdk import port_handler as sdk_port_handler

sdk_port_handler.LATENCY_TIMER = 200  # hardware.md: avoids spurious timeouts under load

from dynamixel_sdk import COMM_SUCCESS, GroupSyncRead, GroupSyncWrite, PacketHandler, PortHandler

from hw.fakebus.launcher import running_fakebus

TELEMETRY_ADDR, TELEMETRY_LEN, GOAL_ADDR = 126, 10, 116


def _times(fn, calls: int) -> tuple[list[float], int]:  # type: ignore[no-untyped-def]
    out, failures = [], 0
    for _ in range(calls):
        t = time.perf_counter()
        if fn() != COMM_SUCCESS:
            failures += 1
        out.append((time.perf_counter() - t) * 1e3)
    return out, failures


def run_case(n: int, wire: bool, calls: int) -> dict[str, float]:
    with running_fakebus(servos=n, simulate_wire=wire) as fb:
        port = PortHandler(fb.port)
        assert port.openPort()
        ph = PacketHandler(2.0)
        try:
            for i in range(1, n + 1):
                ph.write1ByteTxRx(port, i, 9, 0)  # return delay 0, as the adapter configures
            sw = GroupSyncWrite(port, ph, GOAL_ADDR, 4)
            for i in range(1, n + 1):
                sw.addParam(i, list((2048).to_bytes(4, "little")))
            sr = GroupSyncRead(port, ph, TELEMETRY_ADDR, TELEMETRY_LEN)
            for i in range(1, n + 1):
                sr.addParam(i)
            res: dict[str, float] = {}
            fails = 0
            for name, fn in (("sync_write", sw.txPacket), ("sync_read", sr.txRxPacket),
                             ("fast_sync_read", sr.fastSyncRead)):
                ts, f = _times(fn, calls)
                fails += f
                res[f"{name}_ms"] = round(statistics.median(ts), 3)
                res[f"{name}_p90_ms"] = round(percentile(ts, 90), 3)
            k = [0]

            def cycle() -> int:
                r = sw.txPacket()
                k[0] += 1
                if k[0] % 4 == 0:
                    r = r or sr.fastSyncRead()
                return r

            t0 = time.perf_counter()
            _, f = _times(cycle, calls * 2)
            fails += f
            res["loop_hz"] = round(calls * 2 / (time.perf_counter() - t0), 1)
            res["failures"] = fails
            return res
        finally:
            port.closePort()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=300)
    args = ap.parse_args()
    figures: dict[str, dict[str, float]] = {}
    for n in (12, 20):
        for wire in (False, True):
            figures[f"{n} servos{' 1 Mbps wire' if wire else ' pty only'}"] = run_case(n, wire, args.calls)
    print_table(figures, "dynamixel-sdk on the fake bus (ms, median / p90)")
    path = write_result("fakebus", {"figures": figures, "params": {
        "calls": args.calls, "telemetry_bytes": TELEMETRY_LEN, "return_delay": 0,
        "loop": "sync write every cycle, fast sync read every 4th"}})
    print(path)


if __name__ == "__main__":
    main()
