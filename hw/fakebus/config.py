"""Configuration of the fake bus: servos, wire simulation and fault injection (TOML or flags).

A TOML file (``--config FILE.toml``) looks like::

    servos = 12            # IDs 1..12 (or: ids = [1, 2, 5])
    model = "xl430"        # or "xm430"
    baud = 1000000         # the servos' baud rate (also written to address 8)
    simulate_wire = true   # sleep the transmission time of instructions and replies
    check_baud = true      # silence if the client's pty speed differs from the servos' baud
    seed = 0
    reboot_time = 0.1      # s of silence after a REBOOT / FACTORY RESET
    log = "fakebus.jsonl"  # one JSON line per transaction

    [fault]
    crc_rate = 0.01        # fraction of status packets sent with a corrupted CRC
    drop_rate = 0.01       # fraction of status packets never sent
    absent_ids = [7]       # configured but silent (as if unplugged)
    overheat = {3 = 0.5}   # ID -> seconds after start when it overheats (latches, torque off)
    overload = {4 = 1.0}   # ID -> seconds after start when it overloads
    voltage = {5 = 5.0}    # ID -> input voltage in volts (latches if Shutdown bit 0 is set)
    wrong_baud = false     # the servos sit at another baud: total silence

    [[servo]]              # per-servo overrides
    id = 2
    model = "xm430"
    obstacle = [1500, 2600]  # the horn is blocked outside this tick range (load rises)
    hand = [1000, 3000, 2.0] # with torque off, moved by hand between these ticks, period s
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hw.fakebus.control_table import BAUD_INDEX, MODELS


class FakeBusConfigError(ValueError):
    """A configuration value the emulator cannot use."""


@dataclass(slots=True)
class FaultConfig:
    """Fault injection; every random choice comes from the bus's seeded generator."""

    crc_rate: float = 0.0
    drop_rate: float = 0.0
    absent_ids: list[int] = field(default_factory=list)
    overheat: dict[int, float] = field(default_factory=dict)
    overload: dict[int, float] = field(default_factory=dict)
    voltage: dict[int, float] = field(default_factory=dict)
    wrong_baud: bool = False


@dataclass(slots=True)
class ServoConfig:
    """Per-servo settings."""

    dxl_id: int
    model: str = "xl430"
    obstacle: tuple[int, int] | None = None
    hand: tuple[int, int, float] | None = None
    start_position: int = 2048


@dataclass(slots=True)
class FakeBusConfig:
    """Everything the emulator needs."""

    servos: list[ServoConfig] = field(default_factory=list)
    baud: int = 1_000_000
    simulate_wire: bool = False
    check_baud: bool = True
    seed: int = 0
    reboot_time: float = 0.1
    log: str | None = None
    fault: FaultConfig = field(default_factory=FaultConfig)

    def validate(self) -> None:
        """Raise :class:`FakeBusConfigError` for unusable values."""
        if self.baud not in BAUD_INDEX:
            raise FakeBusConfigError(f"baud {self.baud} is not an X-series rate {sorted(BAUD_INDEX)}")
        ids = [s.dxl_id for s in self.servos]
        if not ids:
            raise FakeBusConfigError("no servos")
        for s in self.servos:
            if not 0 <= s.dxl_id <= 252:
                raise FakeBusConfigError(f"servo ID {s.dxl_id} outside 0..252")
            if s.model not in MODELS:
                raise FakeBusConfigError(f"model {s.model!r}: one of {sorted(MODELS)}")
        for name in ("crc_rate", "drop_rate"):
            v = getattr(self.fault, name)
            if not 0.0 <= v <= 1.0:
                raise FakeBusConfigError(f"fault.{name} = {v} outside [0, 1]")


def _int_keys(d: dict[Any, Any], what: str) -> dict[int, float]:
    try:
        return {int(k): float(v) for k, v in d.items()}
    except (TypeError, ValueError) as exc:
        raise FakeBusConfigError(f"{what}: expected ID = number pairs") from exc


def config_from_dict(doc: dict[str, Any]) -> FakeBusConfig:
    """Build a config from a parsed TOML document (see the module docstring)."""
    model = str(doc.get("model", "xl430"))
    if "ids" in doc:
        ids = [int(i) for i in doc["ids"]]
    else:
        ids = list(range(1, int(doc.get("servos", 12)) + 1))
    servos = {i: ServoConfig(i, model) for i in ids}
    for entry in doc.get("servo", []):
        sid = int(entry["id"])
        s = servos.setdefault(sid, ServoConfig(sid, model))
        s.model = str(entry.get("model", s.model))
        if "obstacle" in entry:
            lo, hi = entry["obstacle"]
            s.obstacle = (int(lo), int(hi))
        if "hand" in entry:
            lo, hi, period = entry["hand"]
            s.hand = (int(lo), int(hi), float(period))
        if "start_position" in entry:
            s.start_position = int(entry["start_position"])
    f = doc.get("fault", {})
    fault = FaultConfig(
        crc_rate=float(f.get("crc_rate", 0.0)),
        drop_rate=float(f.get("drop_rate", 0.0)),
        absent_ids=[int(i) for i in f.get("absent_ids", [])],
        overheat=_int_keys(f.get("overheat", {}), "fault.overheat"),
        overload=_int_keys(f.get("overload", {}), "fault.overload"),
        voltage=_int_keys(f.get("voltage", {}), "fault.voltage"),
        wrong_baud=bool(f.get("wrong_baud", False)),
    )
    cfg = FakeBusConfig(
        servos=[servos[i] for i in sorted(servos)],
        baud=int(doc.get("baud", 1_000_000)),
        simulate_wire=bool(doc.get("simulate_wire", False)),
        check_baud=bool(doc.get("check_baud", True)),
        seed=int(doc.get("seed", 0)),
        reboot_time=float(doc.get("reboot_time", 0.1)),
        log=doc.get("log"),
        fault=fault,
    )
    cfg.validate()
    return cfg


def load_config(path: str | Path) -> FakeBusConfig:
    """Read a TOML config file."""
    with open(path, "rb") as fh:
        return config_from_dict(tomllib.load(fh))
