"""The puppet file: how a physical puppet's servos follow a creature's DOFs (TOML).

One file describes one animatronic: the bus it hangs on, every servo (its ID, model, the creature
DOF it follows, the DOF-units-to-ticks map and its limits), the safety policy and the control loop.

```toml
creature = "mammoth"            # the built-in creature whose DOF names the servos follow

[bus]
port = "/dev/ttyUSB0"           # a U2D2 or any FTDI adapter
baud = 1000000
protocol = 2                    # only Protocol 2.0 (X series) is supported

[[servo]]
id = 1
model = "XM430-W350"            # or "XL430-W250"
dof = "head_pitch"              # a DOF name of the creature
scale = 651.9                   # ticks per DOF unit (4096 / 2 pi for radians)
offset_ticks = 2048             # ticks at DOF value 0
direction = 1                   # +1 or -1 (a mirrored mounting)
min_ticks = 1800                # hard limits, also written to the servo's EEPROM
max_ticks = 2260
rest_ticks = 2048               # where the servo parks (watchdog rest, shutdown)
max_speed_tps = 1500            # ticks per second
max_accel_tps2 = 15000          # ticks per second squared

[safety]
hold_after_s = 0.25             # T1: no fresh pose for this long -> hold the goal
rest_after_s = 3.0              # T2: no fresh pose for this long -> ease to rest
rest_speed_tps = 300            # speed of the ease to rest (and of the shutdown)
estop = "torque_off"            # or "hold"
bus_watchdog_ms = 100           # the servos stop by themselves when the bus is silent this long
recovery = "reboot"             # after a hardware error: "reboot" (and re-enable) or "stay_off"

[loop]
rate_hz = 100
telemetry_every = 4             # read telemetry every Nth cycle
```

Loading validates everything and raises :class:`PuppetFileError` with a message that names the
file, the table and the key. Optional keys beyond the ones above are listed in ``_BUS_KEYS``,
``_SAFETY_KEYS`` and ``_LOOP_KEYS`` with their defaults.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: Model numbers (control table address 0) of the supported servos.
MODELS: dict[str, int] = {"XL430-W250": 1060, "XM430-W350": 1020}
#: Inverse of :data:`MODELS`.
MODEL_NAMES: dict[int, str] = {v: k for k, v in MODELS.items()}
#: One turn of an X-series servo in position mode.
TICKS_PER_TURN = 4096
#: Baud rates the X series can be set to (control table address 8, values 0..7).
BAUD_RATES: dict[int, int] = {
    9600: 0, 57600: 1, 115200: 2, 1_000_000: 3, 2_000_000: 4, 3_000_000: 5, 4_000_000: 6, 4_500_000: 7,
}


class PuppetFileError(ValueError):
    """A puppet file that cannot be used; the message names the file, table and key."""


@dataclass(frozen=True)
class BusConfig:
    """``[bus]``: where the servos hang and how patiently to talk to them."""

    port: str
    baud: int = 1_000_000
    protocol: int = 2
    #: The SDK's LATENCY_TIMER (ms): packet timeout = wire time + 2 x this + 2 ms. 16 matches an
    #: FTDI adapter's default; an adapter set to 1 ms (udev rule) can use 4.
    latency_timer_ms: float = 16.0
    #: Extra attempts of a failed transaction before it counts as an error.
    retries: int = 1


@dataclass(frozen=True)
class ServoSpec:
    """One ``[[servo]]``."""

    id: int
    model: str
    dof: str
    scale: float
    offset_ticks: float
    direction: int
    min_ticks: int
    max_ticks: int
    rest_ticks: int
    max_speed_tps: float
    max_accel_tps2: float

    @property
    def model_number(self) -> int:
        return MODELS[self.model]

    def ticks(self, value: float) -> float:
        """DOF value -> ticks, unclamped."""
        return self.offset_ticks + self.direction * self.scale * value

    def value(self, ticks: float) -> float:
        """Ticks -> DOF value (inverse of :meth:`ticks`)."""
        return (ticks - self.offset_ticks) / (self.direction * self.scale)


@dataclass(frozen=True)
class SafetyConfig:
    """``[safety]``: watchdog times, E-stop and fault policy."""

    hold_after_s: float = 0.25
    rest_after_s: float = 3.0
    rest_speed_tps: float = 300.0
    estop: str = "torque_off"
    bus_watchdog_ms: int = 100
    recovery: str = "reboot"
    #: Reboots per servo before the policy gives up and leaves it off (a fault that keeps
    #: coming back, such as a stalled horn, must not be rebooted into forever).
    max_reboots: int = 3
    #: Wait after a hardware error before rebooting (lets an overheated servo cool a little).
    reboot_delay_s: float = 1.0
    #: Upper bound on the ease to rest at shutdown before torque goes off regardless.
    close_timeout_s: float = 3.0


@dataclass(frozen=True)
class LoopConfig:
    """``[loop]``: the control loop."""

    rate_hz: float = 100.0
    telemetry_every: int = 4


@dataclass(frozen=True)
class Puppet:
    """A validated puppet file."""

    path: str
    creature: str
    bus: BusConfig
    servos: tuple[ServoSpec, ...]
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)

    @property
    def ids(self) -> list[int]:
        return [s.id for s in self.servos]

    def servo(self, servo_id: int) -> ServoSpec:
        for s in self.servos:
            if s.id == servo_id:
                return s
        raise KeyError(f"{self.path}: no servo with id {servo_id} (ids: {self.ids})")


_TOP_KEYS = {"creature", "bus", "servo", "safety", "loop"}
_BUS_KEYS = {"port", "baud", "protocol", "latency_timer_ms", "retries"}
_SERVO_KEYS = {
    "id", "model", "dof", "scale", "offset_ticks", "direction", "min_ticks", "max_ticks",
    "rest_ticks", "max_speed_tps", "max_accel_tps2",
}
_SAFETY_KEYS = {
    "hold_after_s", "rest_after_s", "rest_speed_tps", "estop", "bus_watchdog_ms", "recovery",
    "max_reboots", "reboot_delay_s", "close_timeout_s",
}
_LOOP_KEYS = {"rate_hz", "telemetry_every"}
#: The bus watchdog register counts 20 ms units in one byte (1..127).
_WATCHDOG_UNIT_MS = 20


class _Ctx:
    def __init__(self, path: str) -> None:
        self.path = path

    def fail(self, where: str, msg: str) -> PuppetFileError:
        return PuppetFileError(f"{self.path}: {where}: {msg}")

    def keys(self, where: str, table: Any, allowed: set[str], required: set[str] = frozenset()) -> dict[str, Any]:  # type: ignore[assignment]
        if not isinstance(table, dict):
            raise self.fail(where, f"must be a table, got {type(table).__name__}")
        unknown = sorted(set(table) - allowed)
        if unknown:
            raise self.fail(where, f"unknown key(s) {', '.join(map(repr, unknown))} (known: {', '.join(sorted(allowed))})")
        missing = sorted(required - set(table))
        if missing:
            raise self.fail(where, f"missing key(s) {', '.join(map(repr, missing))}")
        return table

    def num(self, where: str, table: dict[str, Any], key: str, default: Any = None, *, integer: bool = False,
            lo: float | None = None, hi: float | None = None, lo_open: bool = False) -> Any:
        v = table.get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.fail(where, f"{key} must be a number, got {v!r}")
        if integer and not (isinstance(v, int) or float(v).is_integer()):
            raise self.fail(where, f"{key} must be an integer, got {v!r}")
        if not math.isfinite(v):
            raise self.fail(where, f"{key} must be finite, got {v!r}")
        if lo is not None and (v <= lo if lo_open else v < lo):
            raise self.fail(where, f"{key} must be {'>' if lo_open else '>='} {lo:g}, got {v!r}")
        if hi is not None and v > hi:
            raise self.fail(where, f"{key} must be <= {hi:g}, got {v!r}")
        return int(v) if integer else float(v)


def parse_puppet(data: dict[str, Any], path: str = "<puppet>", dof_names: list[str] | None = None) -> Puppet:
    """Validate a parsed TOML document; ``dof_names`` (default: the file's creature's) checks
    each servo's ``dof``."""
    c = _Ctx(path)
    top = c.keys("top level", data, _TOP_KEYS, {"creature", "bus", "servo"})
    creature = top["creature"]
    if not isinstance(creature, str) or not creature:
        raise c.fail("top level", f"creature must be a creature name, got {creature!r}")
    if dof_names is None:
        from puppetry.creatures import load_creature

        try:
            dof_names = list(load_creature(creature).dof_names)
        except KeyError as exc:
            raise c.fail("top level", str(exc.args[0])) from None

    b = c.keys("[bus]", top["bus"], _BUS_KEYS, {"port"})
    if not isinstance(b["port"], str) or not b["port"]:
        raise c.fail("[bus]", f"port must be a device path, got {b['port']!r}")
    baud = c.num("[bus]", b, "baud", 1_000_000, integer=True)
    if baud not in BAUD_RATES:
        raise c.fail("[bus]", f"baud {baud} is not an X-series rate ({', '.join(map(str, BAUD_RATES))})")
    protocol = c.num("[bus]", b, "protocol", 2, integer=True)
    if protocol != 2:
        raise c.fail("[bus]", f"protocol {protocol} is not supported (only 2: X-series Protocol 2.0)")
    bus = BusConfig(
        port=b["port"], baud=baud, protocol=protocol,
        latency_timer_ms=c.num("[bus]", b, "latency_timer_ms", 16.0, lo=0.5, hi=1000),
        retries=c.num("[bus]", b, "retries", 1, integer=True, lo=0, hi=10),
    )

    raw_servos = top["servo"]
    if not isinstance(raw_servos, list) or not raw_servos:
        raise c.fail("[[servo]]", "at least one [[servo]] table is needed")
    servos: list[ServoSpec] = []
    seen: dict[int, int] = {}
    for i, s in enumerate(raw_servos):
        w = f"[[servo]] #{i + 1}"
        s = c.keys(w, s, _SERVO_KEYS, _SERVO_KEYS)
        sid = c.num(w, s, "id", integer=True, lo=0, hi=252)
        w = f"[[servo]] id {sid}"
        if sid in seen:
            raise c.fail(w, f"duplicate id {sid} (also servo #{seen[sid] + 1})")
        seen[sid] = i
        if not isinstance(s["model"], str) or s["model"] not in MODELS:  # a list/table is unhashable
            raise c.fail(w, f"unknown model {s['model']!r} (supported: {', '.join(MODELS)})")
        if s["dof"] not in dof_names:
            raise c.fail(w, f"unknown DOF {s['dof']!r} for creature {creature!r} (DOFs: {', '.join(dof_names)})")
        direction = c.num(w, s, "direction", integer=True)
        if direction not in (1, -1):
            raise c.fail(w, f"direction must be +1 or -1, got {direction}")
        lo = c.num(w, s, "min_ticks", integer=True, lo=0, hi=TICKS_PER_TURN - 1)
        hi = c.num(w, s, "max_ticks", integer=True, lo=0, hi=TICKS_PER_TURN - 1)
        if not lo < hi:
            raise c.fail(w, f"min_ticks ({lo}) must be below max_ticks ({hi})")
        rest = c.num(w, s, "rest_ticks", integer=True)
        if not lo <= rest <= hi:
            raise c.fail(w, f"rest_ticks ({rest}) must lie within min_ticks..max_ticks ({lo}..{hi})")
        servos.append(ServoSpec(
            id=sid, model=s["model"], dof=s["dof"],
            scale=c.num(w, s, "scale", lo=0, lo_open=True, hi=1e6),
            offset_ticks=c.num(w, s, "offset_ticks", lo=-1e6, hi=1e6),
            direction=direction, min_ticks=lo, max_ticks=hi, rest_ticks=rest,
            max_speed_tps=c.num(w, s, "max_speed_tps", lo=0, lo_open=True, hi=1e5),
            max_accel_tps2=c.num(w, s, "max_accel_tps2", lo=0, lo_open=True, hi=1e7),
        ))

    sf = c.keys("[safety]", top.get("safety", {}), _SAFETY_KEYS)
    d = SafetyConfig()
    safety = SafetyConfig(
        # At most a day: the servo core counts these in integer nanoseconds (1e308 s overflowed),
        # and a day is "never" for a show.
        hold_after_s=c.num("[safety]", sf, "hold_after_s", d.hold_after_s, lo=0, lo_open=True, hi=86400),
        rest_after_s=c.num("[safety]", sf, "rest_after_s", d.rest_after_s, lo=0, lo_open=True, hi=86400),
        rest_speed_tps=c.num("[safety]", sf, "rest_speed_tps", d.rest_speed_tps, lo=0, lo_open=True),
        estop=sf.get("estop", d.estop),
        bus_watchdog_ms=c.num("[safety]", sf, "bus_watchdog_ms", d.bus_watchdog_ms, integer=True, lo=0,
                              hi=127 * _WATCHDOG_UNIT_MS),
        recovery=sf.get("recovery", d.recovery),
        max_reboots=c.num("[safety]", sf, "max_reboots", d.max_reboots, integer=True, lo=0, hi=100),
        reboot_delay_s=c.num("[safety]", sf, "reboot_delay_s", d.reboot_delay_s, lo=0, hi=60),
        close_timeout_s=c.num("[safety]", sf, "close_timeout_s", d.close_timeout_s, lo=0, hi=60),
    )
    if safety.estop not in ("torque_off", "hold"):
        raise c.fail("[safety]", f"estop must be 'torque_off' or 'hold', got {safety.estop!r}")
    if safety.recovery not in ("reboot", "stay_off"):
        raise c.fail("[safety]", f"recovery must be 'reboot' or 'stay_off', got {safety.recovery!r}")
    if safety.rest_after_s < safety.hold_after_s:
        raise c.fail("[safety]", f"rest_after_s ({safety.rest_after_s:g}) must not be below hold_after_s "
                                 f"({safety.hold_after_s:g})")

    lp = c.keys("[loop]", top.get("loop", {}), _LOOP_KEYS)
    loop = LoopConfig(
        rate_hz=c.num("[loop]", lp, "rate_hz", 100.0, lo=1, hi=1000),
        telemetry_every=c.num("[loop]", lp, "telemetry_every", 4, integer=True, lo=1, hi=10000),
    )
    if safety.bus_watchdog_ms and safety.bus_watchdog_ms < 3 * 1000.0 / loop.rate_hz:
        # The loop writes goals every cycle; a watchdog shorter than a few cycles would fire on
        # ordinary jitter and freeze the puppet.
        raise c.fail("[safety]", f"bus_watchdog_ms ({safety.bus_watchdog_ms}) must be at least 3 loop periods "
                                 f"({3 * 1000.0 / loop.rate_hz:.0f} ms at {loop.rate_hz:g} Hz), or 0 for off")
    return Puppet(path=path, creature=creature, bus=bus, servos=tuple(servos), safety=safety, loop=loop)


def load_puppet(path: str | Path, dof_names: list[str] | None = None) -> Puppet:
    """Read and validate a puppet file; :class:`PuppetFileError` says what is wrong."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise PuppetFileError(f"{p}: no such puppet file") from None
    except UnicodeDecodeError as exc:
        raise PuppetFileError(f"{p}: not UTF-8 text (TOML files are UTF-8): {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise PuppetFileError(f"{p}: not valid TOML: {exc}") from None
    return parse_puppet(data, str(p), dof_names)


def watchdog_units(ms: int) -> int:
    """Bus watchdog register value (20 ms units, rounded up; 0 = off)."""
    return 0 if ms <= 0 else min(127, -(-ms // _WATCHDOG_UNIT_MS))


_SERVO_HEADER = re.compile(r"^\s*\[\[\s*servo\s*\]\]\s*(#.*)?$")
_TABLE_HEADER = re.compile(r"^\s*\[")


def update_servo_limits(path: str | Path, servo_id: int, min_ticks: int, max_ticks: int,
                        rest_ticks: int | None = None) -> None:
    """Rewrite ``min_ticks``/``max_ticks`` (and ``rest_ticks`` if given, else clamp it into the
    new range) of servo ``servo_id`` in place, keeping every comment and the layout.

    The result is validated before it replaces the file, so a failed update leaves it untouched.
    """
    p = Path(path)
    lines = p.read_text(encoding="utf-8").splitlines(keepends=True)
    # Find the [[servo]] block whose id is servo_id.
    blocks: list[tuple[int, int]] = []
    start: int | None = None
    for i, line in enumerate(lines):
        if _TABLE_HEADER.match(line):
            if start is not None:
                blocks.append((start, i))
                start = None
            if _SERVO_HEADER.match(line):
                start = i
    if start is not None:
        blocks.append((start, len(lines)))
    target: tuple[int, int] | None = None
    for a, b in blocks:
        for line in lines[a:b]:
            m = re.match(r"^\s*id\s*=\s*(\d+)", line)
            if m and int(m.group(1)) == servo_id:
                target = (a, b)
    if target is None:
        raise PuppetFileError(f"{p}: no [[servo]] with id {servo_id}")
    old = load_puppet(p).servo(servo_id)
    rest = rest_ticks if rest_ticks is not None else min(max(old.rest_ticks, min_ticks), max_ticks)
    values = {"min_ticks": min_ticks, "max_ticks": max_ticks, "rest_ticks": rest}
    a, b = target
    for i in range(a, b):
        m = re.match(r"^(\s*)(min_ticks|max_ticks|rest_ticks)(\s*=\s*)(-?\d+)(.*)$", lines[i], re.DOTALL)
        if m:
            lines[i] = f"{m.group(1)}{m.group(2)}{m.group(3)}{values[m.group(2)]}{m.group(5)}"
    text = "".join(lines)
    parse_puppet(tomllib.loads(text), str(p))  # refuse to write an invalid file
    tmp = p.with_suffix(p.suffix + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(p)
