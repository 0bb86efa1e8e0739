"""The fake-bus process: a pty whose other end behaves like N X-series servos on a Protocol 2.0 bus.

Run ``python -m hw.fakebus --servos 12`` (or ``puppet fakebus``). It prints one line
``PORT /dev/pts/N`` on stdout (flushed) and serves until SIGTERM/SIGINT; open that path with
dynamixel-sdk's ``PortHandler`` like a U2D2.

The emulator is its own process on purpose (hardware.md): the SDK busy-waits, so an emulator
thread inside the controller's process would be starved by the GIL.

Wire simulation (``--simulate-wire``): a real half-duplex bus at ``--baud`` takes 10 bit-times per
byte; the server waits the instruction's transmission time, each servo's Return Delay and each
status packet's transmission time, and writes every status when its last byte would have arrived.
Without it, replies are written at once and Return Delay is not waited (it only matters as time).

Baud check (default on): the client's pty speed (set by pyserial through termios) must equal the
servos' baud (``--baud``, address 8), otherwise they hear noise and stay silent, as on real
hardware. Writing address 8 changes a servo's baud after its status; reopen at the new rate.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import sys
import termios
import time
import tty
from collections.abc import Callable, Sequence
from typing import IO

from hw.fakebus.bus import FakeBus, Reply
from hw.fakebus.config import (
    FakeBusConfig,
    FakeBusConfigError,
    ServoConfig,
    config_from_dict,
    load_config,
)
from hw.fakebus.protocol2 import Packet, PacketParser

#: termios speed constant -> bit/s (for the baud check)
_SPEEDS: dict[int, int] = {
    getattr(termios, name): int(name[1:])
    for name in dir(termios)
    if name.startswith("B") and name[1:].isdigit()
}
_POLL_S = 0.005  # physics/watchdog tick when the bus is idle
_TICK_S = 0.02  # every servo's physics is brought up to date at least this often
_STALL_S = 0.02  # a partial packet untouched this long is abandoned (inter-byte timeout)
_WRITE_TIMEOUT_S = 0.05


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The fake bus's options (shared by ``python -m hw.fakebus`` and ``puppet fakebus``)."""
    p.add_argument("--config", help="TOML file (see hw/fakebus/config.py); flags override it")
    p.add_argument("--servos", type=int, help="emulate IDs 1..N (default 12)")
    p.add_argument("--ids", help="comma-separated IDs instead of --servos")
    p.add_argument("--model", choices=["xl430", "xm430"], help="servo model (default xl430)")
    p.add_argument("--baud", type=int, help="the servos' baud rate (default 1000000)")
    p.add_argument("--simulate-wire", action="store_true", default=None,
                   help="sleep the bus transmission times (10 bits per byte) and return delays")
    p.add_argument("--no-check-baud", dest="check_baud", action="store_false", default=None,
                   help="answer whatever speed the client sets on the pty")
    p.add_argument("--seed", type=int, help="fault-injection RNG seed (default 0)")
    p.add_argument("--reboot-time", type=float, help="seconds of silence after a reboot (default 0.1)")
    p.add_argument("--log", help="append one JSON line per transaction to this file ('-' = stderr)")
    p.add_argument("--fault-crc-rate", type=float, help="fraction of status packets with a bad CRC")
    p.add_argument("--fault-drop-rate", type=float, help="fraction of status packets not sent")
    p.add_argument("--fault-absent", type=int, action="append", metavar="ID",
                   help="this ID never answers (repeatable)")
    p.add_argument("--fault-overheat", action="append", metavar="ID[=SECONDS]",
                   help="overheat this servo SECONDS after start (default 0; repeatable)")
    p.add_argument("--fault-overload", action="append", metavar="ID[=SECONDS]",
                   help="overload this servo SECONDS after start (default 0; repeatable)")
    p.add_argument("--fault-voltage", action="append", metavar="ID=VOLTS",
                   help="input voltage of this servo (repeatable)")
    p.add_argument("--fault-wrong-baud", action="store_true", default=None,
                   help="the servos sit at another baud rate: total silence")
    p.add_argument("--obstacle", action="append", metavar="ID=LO:HI",
                   help="the horn of ID is blocked outside LO..HI ticks (repeatable)")
    p.add_argument("--hand", action="append", metavar="ID=LO:HI:PERIOD",
                   help="with torque off, ID is moved by hand between LO and HI ticks (repeatable)")


def _id_value(text: str, default: float | None = None) -> tuple[int, float]:
    if "=" in text:
        k, v = text.split("=", 1)
        return int(k), float(v)
    if default is None:
        raise FakeBusConfigError(f"{text!r}: expected ID=VALUE")
    return int(text), default


def config_from_args(args: argparse.Namespace) -> FakeBusConfig:
    """Merge ``--config`` with the flags given (flags win)."""
    if args.config:
        import tomllib

        with open(args.config, "rb") as fh:
            doc = tomllib.load(fh)
    else:
        doc = {}
    for key in ("servos", "model", "baud", "simulate_wire", "check_baud", "seed", "reboot_time", "log"):
        v = getattr(args, key)
        if v is not None:
            doc[key] = v
    if args.ids:
        doc["ids"] = [int(x) for x in args.ids.split(",") if x.strip()]
        doc.pop("servos", None)
    elif args.servos is not None:
        doc.pop("ids", None)
    fault = doc.setdefault("fault", {})
    if args.fault_crc_rate is not None:
        fault["crc_rate"] = args.fault_crc_rate
    if args.fault_drop_rate is not None:
        fault["drop_rate"] = args.fault_drop_rate
    if args.fault_absent:
        fault["absent_ids"] = list(fault.get("absent_ids", [])) + args.fault_absent
    for name in ("overheat", "overload"):
        for text in getattr(args, f"fault_{name}") or []:
            sid, after = _id_value(text, 0.0)
            fault.setdefault(name, {})[str(sid)] = after
    for text in args.fault_voltage or []:
        sid, volts = _id_value(text)
        fault.setdefault("voltage", {})[str(sid)] = volts
    if args.fault_wrong_baud:
        fault["wrong_baud"] = True
    servo_entries = doc.setdefault("servo", [])
    for text in args.obstacle or []:
        sid, rng = text.split("=", 1)
        lo, hi = rng.split(":")
        servo_entries.append({"id": int(sid), "obstacle": [int(lo), int(hi)]})
    for text in args.hand or []:
        sid, rng = text.split("=", 1)
        lo, hi, period = rng.split(":")
        servo_entries.append({"id": int(sid), "hand": [int(lo), int(hi), float(period)]})
    return config_from_dict(doc)


class FakeBusServer:
    """Owns the pty and runs the bus until :meth:`stop`."""

    def __init__(self, cfg: FakeBusConfig, clock: Callable[[], float] = time.monotonic) -> None:
        self.cfg = cfg
        self.clock = clock
        self.master, self.slave = os.openpty()
        # raw, no echo: otherwise the line discipline would mangle 0x0D/0x11 and echo our replies
        tty.setraw(self.slave)
        tty.setraw(self.master)
        os.set_blocking(self.master, False)
        self.port = os.ttyname(self.slave)
        self.bus = FakeBus(cfg, self.clock())
        self.parser = PacketParser()
        self._stop = False
        self._wire_free_at = 0.0
        self._log: IO[str] | None = None
        if cfg.log == "-":
            self._log = sys.stderr
        elif cfg.log:
            self._log = open(cfg.log, "a", buffering=1)  # noqa: SIM115 (lives as long as the server)

    def stop(self) -> None:
        """Ask :meth:`serve` to return (safe from a signal handler)."""
        self._stop = True

    def client_baud(self) -> int | None:
        """The speed the client set on its end of the pty (None if not a standard constant)."""
        try:
            attrs = termios.tcgetattr(self.slave)
        except termios.error:
            return None
        return _SPEEDS.get(attrs[5])

    def _byte_time(self) -> float:
        return 10.0 / self.cfg.baud

    def _write_all(self, data: bytes) -> None:
        view = memoryview(data)
        deadline = time.monotonic() + _WRITE_TIMEOUT_S
        flushed = False
        while view:
            try:
                n = os.write(self.master, view)
                view = view[n:]
            except BlockingIOError:
                if time.monotonic() > deadline:
                    if flushed:
                        return  # nobody reads: drop, never hang
                    # the client stopped reading and its input queue is full of stale replies
                    termios.tcflush(self.slave, termios.TCIFLUSH)
                    flushed = True
                    deadline = time.monotonic() + _WRITE_TIMEOUT_S
                select.select([], [self.master], [], 0.005)
            except OSError:
                return

    def _send(self, replies: list[Reply], t_instr_end: float) -> float:
        """Write the replies (on their wire schedule if simulated); returns when the bus is free."""
        if not self.cfg.simulate_wire:
            if replies:
                self._write_all(b"".join(r.data for r in replies))
            return t_instr_end
        bt = self._byte_time()
        t = t_instr_end
        for r in replies:
            t += r.delay + len(r.data) * bt
            wait = t - self.clock()
            if wait > 0:
                time.sleep(wait)
            self._write_all(r.data)
        return t

    def _log_tx(self, now: float, record: dict[str, object]) -> None:
        if self._log is not None:
            record["t"] = round(now - self.bus.t0, 6)
            self._log.write(json.dumps(record) + "\n")

    def serve(self) -> None:
        """Serve until stopped."""
        last_rx = last_tick = self.clock()
        while not self._stop:
            try:
                ready, _, _ = select.select([self.master], [], [], _POLL_S)
            except InterruptedError:
                continue
            now = self.clock()
            if ready:
                try:
                    data = os.read(self.master, 4096)
                except (BlockingIOError, InterruptedError):
                    data = b""
                except OSError:
                    data = b""
                    time.sleep(_POLL_S)  # no client has the slave open (EIO): wait for one
                if data:
                    last_rx = now
                    self._handle(self.parser.feed(data), now)
            elif self.parser.pending and now - last_rx > _STALL_S:
                self._handle(self.parser.expire(), now)
            now = self.clock()
            if now - last_tick >= _TICK_S:
                self.bus.tick(now)  # bounds the lazy catch-up and fires fault events on time
                last_tick = now

    def _handle(self, packets: list[Packet], now: float) -> None:
        if not packets:
            return
        baud = self.client_baud()
        for pkt in packets:
            # half duplex: an instruction starts once the bus is free (after earlier replies)
            t_start = max(now, self._wire_free_at) if self.cfg.simulate_wire else now
            t_end = t_start + (len(pkt.params) + 10) * self._byte_time()
            if self.cfg.simulate_wire:
                wait = t_end - self.clock()
                if wait > 0:
                    time.sleep(wait)  # the instruction is still on the wire
            replies, tx = self.bus.handle(pkt, self.clock(), baud)
            self._log_tx(now, tx.as_dict())
            self._wire_free_at = self._send(replies, t_end)

    def close(self) -> None:
        """Release the pty and the log."""
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass
        if self._log is not None and self._log is not sys.stderr:
            self._log.close()


def run(cfg: FakeBusConfig, out: IO[str] = sys.stdout) -> int:
    """Start the server, print the PORT line, serve until SIGTERM/SIGINT."""
    server = FakeBusServer(cfg)
    handler = lambda _sig, _frame: server.stop()
    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    ids = ",".join(str(s.dxl_id) for s in server.bus.servos)
    print(f"PORT {server.port}", file=out, flush=True)
    print(f"fakebus: {len(server.bus.servos)} servo(s) [{ids}] at {cfg.baud} baud on {server.port}"
          f"{' (wire simulated)' if cfg.simulate_wire else ''}", file=sys.stderr, flush=True)
    try:
        server.serve()
    finally:
        server.close()
    return 0


def run_args(args: argparse.Namespace, prog: str) -> int:
    """Serve the bus :func:`add_arguments` describes; a bad option or file is one line on
    stderr prefixed with ``prog``, exit code 2."""
    try:
        cfg = config_from_args(args)
    except (FakeBusConfigError, ValueError, OSError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    return run(cfg)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hw.fakebus`` entry point."""
    p = argparse.ArgumentParser(prog="python -m hw.fakebus", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    return run_args(p.parse_args(argv), "fakebus")


__all__ = ["FakeBusServer", "ServoConfig", "add_arguments", "config_from_args", "load_config", "main", "run", "run_args"]
