"""``puppet servo``: the Dynamixel bus from the command line.

- ``scan [--port P] [--baud B]``: every servo that answers, with its model.
- ``ping ID``: model, present position, temperature, voltage, hardware error.
- ``jog ID --to TICKS | --by TICKS [--speed TPS] [--puppet FILE]``: move one servo (for
  calibration); with a puppet file the target is clamped into that servo's limits.
- ``calibrate PUPPET.toml --id N [--seconds S]``: torque off; move the servo by hand through its
  safe range; its min/max present position is recorded until Enter (or ``--seconds``) and written
  back into the puppet file (comments kept).
- ``estop [--release]``: publish ``sys.estop`` to the running stack's servo service.

The port comes from ``--port``, else the puppet file's ``[bus] port``.
"""

from __future__ import annotations

import argparse
import select
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hw.dynamixel.bus import (
    ADDR_BUS_WATCHDOG,
    ADDR_GOAL_POSITION,
    ADDR_HW_ERROR,
    ADDR_INPUT_VOLTAGE,
    ADDR_PRESENT_POSITION,
    ADDR_PROFILE_VELOCITY,
    ADDR_TEMPERATURE,
    VELOCITY_UNIT_TPS,
    BusError,
    describe_hw_error,
)
from hw.dynamixel.puppet_file import (
    MODEL_NAMES,
    TICKS_PER_TURN,
    Puppet,
    PuppetFileError,
    load_puppet,
    update_servo_limits,
)

if TYPE_CHECKING:
    from hw.dynamixel.sdk_bus import DynamixelBus


def _signed(v: int | None) -> int | None:
    return None if v is None else (v - (1 << 32) if v >= 1 << 31 else v)


def _open(args: argparse.Namespace, puppet: Puppet | None = None) -> DynamixelBus:
    """The bus for ``--port``/``--baud`` or the puppet file's ``[bus]``, not yet opened."""
    from hw.dynamixel.sdk_bus import DynamixelBus

    if puppet is None and getattr(args, "puppet", None):
        puppet = load_puppet(args.puppet)
    port = args.port or (puppet.bus.port if puppet else "")
    if not port:
        raise BusError("no port: pass --port DEVICE (or --puppet FILE with a [bus] port)")
    baud = args.baud or (puppet.bus.baud if puppet else 1_000_000)
    latency = puppet.bus.latency_timer_ms if puppet else 16.0
    # Not opened here: every caller opens it with ``with _open(...) as bus`` (``__enter__``), and a
    # second open of the same port would find it locked, by this very process.
    return DynamixelBus(port, baud, latency_timer_ms=latency)


def _model(m: int) -> str:
    return MODEL_NAMES.get(m, f"unsupported model {m}")


def cmd_scan(args: argparse.Namespace) -> int:
    with _open(args) as bus:
        found = bus.scan()
        if not found:
            print(f"no servo answers on {bus.port} at {bus.baud} baud (check power, wiring and --baud)")
            return 1
        for sid, model in found.items():
            print(f"id {sid:3d}  model {model:5d}  {_model(model)}")
    return 0


def cmd_ping(args: argparse.Namespace) -> int:
    with _open(args) as bus:
        model = bus.ping(args.id)
        if model is None:
            print(f"servo {args.id} does not answer on {bus.port} ({bus.stats.last_error})")
            return 1
        pos = _signed(bus.read(args.id, ADDR_PRESENT_POSITION))
        temp = bus.read(args.id, ADDR_TEMPERATURE)
        volt = bus.read(args.id, ADDR_INPUT_VOLTAGE)
        hw = bus.read(args.id, ADDR_HW_ERROR) or 0
        print(f"id {args.id}: {_model(model)} ({model}), position {pos}, {temp} C, "
              f"{(volt or 0) / 10:.1f} V, hardware error 0x{hw:02x} ({describe_hw_error(hw)})")
    return 0


def cmd_jog(args: argparse.Namespace) -> int:
    puppet = load_puppet(args.puppet) if args.puppet else None
    lo, hi = 0, TICKS_PER_TURN - 1
    speed = args.speed
    if puppet is not None:
        spec = puppet.servo(args.id)
        lo, hi = spec.min_ticks, spec.max_ticks
        speed = min(speed, spec.max_speed_tps) if speed else spec.max_speed_tps
    speed = speed or 200.0
    with _open(args, puppet) as bus:
        if bus.ping(args.id) is None:
            print(f"servo {args.id} does not answer ({bus.stats.last_error})")
            return 1
        pos = _signed(bus.read(args.id, ADDR_PRESENT_POSITION))
        if pos is None:
            print(f"cannot read servo {args.id}'s position ({bus.stats.last_error})")
            return 1
        target = args.to if args.to is not None else pos + args.by
        clamped = max(lo, min(hi, target))
        if clamped != target:
            print(f"target {target} clamped to {clamped} (limits {lo}..{hi})")
        # The bus watchdog would stop the servo once this command exits and the bus is silent;
        # a jog is meant to stay where it went.
        bus.write(args.id, ADDR_BUS_WATCHDOG, 0)
        bus.write(args.id, ADDR_PROFILE_VELOCITY, max(1, round(speed / VELOCITY_UNIT_TPS)))
        if bus.set_torque([args.id], True):
            print(f"cannot enable torque on servo {args.id} ({bus.stats.last_error})")
            return 1
        if not bus.write(args.id, ADDR_GOAL_POSITION, clamped):
            print(f"goal {clamped} refused by servo {args.id} ({bus.stats.last_error})")
            return 1
        deadline = time.monotonic() + abs(clamped - pos) / speed * 1.5 + 1.0
        now_pos = pos
        while time.monotonic() < deadline:
            now_pos = _signed(bus.read(args.id, ADDR_PRESENT_POSITION)) or now_pos
            if abs(now_pos - clamped) <= 2:
                break
            time.sleep(0.02)
        print(f"servo {args.id}: {pos} -> {now_pos} (goal {clamped})")
        if args.release:
            bus.set_torque([args.id], False)
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    puppet = load_puppet(args.puppet)
    spec = puppet.servo(args.id)
    with _open(args, puppet) as bus:
        if bus.ping(args.id) is None:
            print(f"servo {args.id} does not answer ({bus.stats.last_error})")
            return 1
        if bus.set_torque([args.id], False):
            print(f"cannot switch servo {args.id}'s torque off ({bus.stats.last_error})")
            return 1
        bus.write(args.id, ADDR_BUS_WATCHDOG, 0)
        print(f"servo {args.id} ({spec.dof}): torque off. Move it by hand through its whole safe range, "
              + ("then press Enter." if not args.seconds else f"for {args.seconds:g} s."), flush=True)
        lo = hi = None
        end = time.monotonic() + args.seconds if args.seconds else None
        interactive = not args.seconds and sys.stdin.isatty()
        while True:
            p = _signed(bus.read(args.id, ADDR_PRESENT_POSITION))
            if p is not None:
                lo = p if lo is None else min(lo, p)
                hi = p if hi is None else max(hi, p)
                if interactive:
                    print(f"\r  position {p:5d}   min {lo:5d}   max {hi:5d} ", end="", flush=True)
            if end is not None and time.monotonic() >= end:
                break
            if end is None:
                r, _, _ = select.select([sys.stdin], [], [], 0.05)
                if r:
                    sys.stdin.readline()
                    break
            else:
                time.sleep(0.05)
        print()
    if lo is None or hi is None:
        print("no position could be read; the puppet file is unchanged")
        return 1
    lo_m, hi_m = lo + args.margin, hi - args.margin
    if lo_m >= hi_m:
        print(f"range {lo}..{hi} is too small (margin {args.margin}); the puppet file is unchanged")
        return 1
    update_servo_limits(args.puppet, args.id, lo_m, hi_m)
    print(f"servo {args.id}: min_ticks {lo_m}, max_ticks {hi_m} written to {args.puppet} "
          f"(recorded {lo}..{hi}, margin {args.margin})")
    return 0


def _stack_specs(run_dir: Path) -> list[Any]:
    """The service specs the stack's supervisor wrote (``specs/*.json``; unreadable ones skipped)."""
    import msgspec

    from services.runtime.config import NodeSpec

    out = []
    for p in sorted((run_dir / "specs").glob("*.json")):
        try:
            out.append(msgspec.json.decode(p.read_bytes(), type=NodeSpec))
        except (OSError, msgspec.DecodeError, msgspec.ValidationError):
            continue
    return out


def estop_keys(run_dir: Path, specs: list[Any]) -> tuple[Any, str]:
    """CurveZMQ keys for the E-stop publisher, and where they came from ("" for plain).

    A secured stack (its specs carry ``[bus] curve``, or a peer announces a CURVE key) only
    subscribes to secured publishers (with ``force_curve`` even on loopback), so the E-stop must
    be a CURVE server with a key the servo trusts: the stack's own keys from its specs (this
    user's private run dir), else ``$PUPPET_CURVE_SECRET`` (the machine's stack key). A secured
    stack without either is an error, never a plain E-stop the servo would ignore.
    """
    import os

    from services.runtime.bus import CURVE_SECRET_ENV, CurveKeys, read_peers
    from services.runtime.config import CurveSpec

    curve = next((s.curve for s in specs if s.type == "servo" and s.curve is not None), None)
    curve = curve or next((s.curve for s in specs if s.curve is not None), None)
    if curve is not None:
        return CurveKeys.load(curve), "the stack's [bus] curve keys"
    secured = any(p.curve_public for p in read_peers(run_dir))
    env = os.environ.get(CURVE_SECRET_ENV)
    if env:
        return CurveKeys.load(CurveSpec(server_secret=env, force=secured)), f"${CURVE_SECRET_ENV}"
    if secured:
        raise RuntimeError(
            f"stack {run_dir.name} is secured with CurveZMQ and no key is available for the E-stop: "
            f"set {CURVE_SECRET_ENV} to the stack's secret key file (puppet keys list)"
        )
    return None, ""


def cmd_estop(args: argparse.Namespace) -> int:
    """Publish ``sys.estop`` and wait until every servo service of the stack acknowledges it
    (its ``servo.state`` shows the new state). Exit 1, with what is missing, otherwise: the E-stop
    is the one command that must never fail silently."""
    from protocol import frames as f
    from protocol.codec import FrameDecoder
    from protocol.topics import with_namespace
    from services.cli.stack import find_stack, tool_name
    from services.runtime.bus import Bus

    what = "release" if args.release else "E-stop"
    d = find_stack(args.run)
    specs = _stack_specs(d)
    servos = {s.name: with_namespace(str(s.config.get("namespace", "") or ""), "servo.state")
              for s in specs if s.type == "servo"}
    keys, source = estop_keys(d, specs)
    state_topics = sorted(set(servos.values()) or {"servo.state"})
    bus = Bus(tool_name("estop"), d, state_topics, curve=keys)
    try:
        expected = {"sys.estop": max(1, len(servos))}
        missing = bus.wait_for_subscribers(expected, args.timeout, names=list(servos))
        if missing:
            via = f" over CurveZMQ ({source})" if keys is not None else ""
            refused = "; ".join(f"{ep}: {why}" for ep, why in bus.refused.items())
            print(f"puppet servo estop: {what} NOT delivered: no servo service subscribes to sys.estop{via} "
                  f"within {args.timeout:g} s (expected {', '.join(servos) or 'a servo service'} in stack {d.name}); "
                  f"is the servo running?{' Refused: ' + refused if refused else ''}", file=sys.stderr)
            return 1
        frame = f.EStop(t_ns=time.monotonic_ns(), engage=not args.release, origin=tool_name("cli"),
                        reason=args.reason)
        bus.publish("sys.estop", frame)
        # Acknowledgement: each servo publishes its state at once on an E-stop (and at its
        # telemetry rate anyway). Publish again until every one shows the wanted state.
        want_estop = not args.release
        decoder = FrameDecoder()
        acked: set[str] = set()
        topics_left = {t for t in servos.values()} or {"servo.state"}
        deadline = time.monotonic() + args.timeout
        next_send = time.monotonic() + 0.5
        while topics_left and time.monotonic() < deadline:
            bus.refresh_peers()
            bus.sub.poll(50)
            for topic, payload in bus.recv_all():
                st = decoder.decode(topic, payload) if topic else None
                if isinstance(st, f.ServoState) and (st.state == "estop") == want_estop and topic in topics_left:
                    topics_left.discard(topic)
                    acked.add(topic)
            if topics_left and time.monotonic() >= next_send:
                bus.publish("sys.estop", frame)  # idempotent: a servo ignores a repeat
                next_send = time.monotonic() + 0.5
        if topics_left:
            print(f"puppet servo estop: {what} sent but NOT acknowledged within {args.timeout:g} s by "
                  f"{', '.join(sorted(topics_left))} (acknowledged: {', '.join(sorted(acked)) or 'none'}); "
                  "check the servo service's log, cut the puppet's power if it still moves", file=sys.stderr)
            return 1
        print(("E-stop released" if args.release else "E-stop engaged")
              + f" (acknowledged by {', '.join(sorted(acked))}"
              + (f"; over CurveZMQ with {source})" if keys is not None else ")"))
    finally:
        bus.close()
    return 0


def _guard(fn):  # type: ignore[no-untyped-def]
    def run(args: argparse.Namespace) -> int:
        try:
            return int(fn(args))
        except (RuntimeError, PuppetFileError, KeyError) as exc:  # BusError, PortBusyError, NoStack
            print(f"puppet servo {args.servo_command}: {exc}", file=sys.stderr)
            return 2

    return run


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``puppet servo ...``."""
    p = subparsers.add_parser("servo", help="Dynamixel servos: scan, ping, jog, calibrate, E-stop")
    sub = p.add_subparsers(dest="servo_command", metavar="SUBCOMMAND", required=True)

    def bus_args(q: argparse.ArgumentParser, puppet: bool = True) -> None:
        q.add_argument("--port", default="", help="serial device (default: the puppet file's)")
        q.add_argument("--baud", type=int, default=0, help="baud rate (default: puppet file's, or 1000000)")
        if puppet:
            q.add_argument("--puppet", default="", help="puppet file (port, baud, limits)")

    q = sub.add_parser("scan", help="list every servo that answers")
    bus_args(q)
    q.set_defaults(func=_guard(cmd_scan))

    q = sub.add_parser("ping", help="one servo's model and state")
    q.add_argument("id", type=int)
    bus_args(q)
    q.set_defaults(func=_guard(cmd_ping))

    q = sub.add_parser("jog", help="move one servo (limits from --puppet)")
    q.add_argument("id", type=int)
    g = q.add_mutually_exclusive_group(required=True)
    g.add_argument("--to", type=int, help="goal ticks")
    g.add_argument("--by", type=int, help="ticks relative to the present position")
    q.add_argument("--speed", type=float, default=0.0, help="ticks/s (default: the puppet's max, or 200)")
    q.add_argument("--release", action="store_true", help="torque off when there")
    bus_args(q)
    q.set_defaults(func=_guard(cmd_jog))

    q = sub.add_parser("calibrate", help="record a servo's limits by moving it by hand")
    q.add_argument("puppet", help="puppet file to update")
    q.add_argument("--id", type=int, required=True)
    q.add_argument("--seconds", type=float, default=0.0, help="record this long instead of until Enter")
    q.add_argument("--margin", type=int, default=10, help="ticks kept inside the recorded range (default 10)")
    bus_args(q, puppet=False)
    q.set_defaults(func=_guard(cmd_calibrate))

    q = sub.add_parser("estop", help="E-stop the running stack's servos (sys.estop)")
    q.add_argument("--release", action="store_true", help="release the E-stop")
    q.add_argument("--reason", default="", help="logged with the E-stop")
    q.add_argument("--run", default=None, help="stack name (default: the only running one)")
    q.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for the servo service")
    q.set_defaults(func=_guard(cmd_estop))
