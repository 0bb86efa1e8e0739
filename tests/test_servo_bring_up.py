"""Bringing a puppet up: all servos at once in group packets, one by one only for those that did
not come up that way. Through the real dynamixel-sdk against the fake bus (its own process).

The group path exists for a restarted service: each round trip waits for replies, and one by
one costs about twenty per servo (252 for the mammoth's 12). It must leave every servo exactly
as the one-by-one path does, and leave a servo it cannot bring up to that path, which names
what is wrong."""

from __future__ import annotations

import logging
import re
from pathlib import Path

import pytest

from hw.dynamixel.bus import (
    ADDR_BUS_WATCHDOG,
    ADDR_GOAL_POSITION,
    ADDR_MAX_POSITION,
    ADDR_MIN_POSITION,
    ADDR_OPERATING_MODE,
    ADDR_PROFILE_ACCEL,
    ADDR_PROFILE_VELOCITY,
    ADDR_RETURN_DELAY,
    ADDR_TORQUE_ENABLE,
    ADDR_VELOCITY_LIMIT,
)
from hw.dynamixel.fake import fakebus_toml
from hw.dynamixel.puppet_file import load_puppet, watchdog_units
from hw.fakebus.launcher import running_fakebus
from services.servo.node import ServoNode, ServoServiceConfig

REPO = Path(__file__).resolve().parents[1]
MAMMOTH = REPO / "hw" / "dynamixel" / "puppets" / "mammoth.toml"
#: The watchdog at its longest (2.54 s): it must not expire, nothing writing goals, before the
#: test has read every register back (the expiry sets the goal to the present position).
WATCHDOG_MS = 2540


@pytest.fixture
def puppet_path(tmp_path: Path) -> Path:
    text, n = re.subn(r"(?m)^bus_watchdog_ms = \d+", f"bus_watchdog_ms = {WATCHDOG_MS}", MAMMOTH.read_text())
    assert n == 1
    path = tmp_path / "puppet.toml"
    path.write_text(text)
    return path


PUPPET = load_puppet(MAMMOTH)
#: What a bring-up sets on each servo.
REGISTERS = {
    "return delay": ADDR_RETURN_DELAY, "operating mode": ADDR_OPERATING_MODE,
    "velocity limit": ADDR_VELOCITY_LIMIT, "max position": ADDR_MAX_POSITION,
    "min position": ADDR_MIN_POSITION, "torque": ADDR_TORQUE_ENABLE, "watchdog": ADDR_BUS_WATCHDOG,
    "profile accel": ADDR_PROFILE_ACCEL, "profile velocity": ADDR_PROFILE_VELOCITY,
    "goal": ADDR_GOAL_POSITION,
}


def _bus_config(tmp_path: Path, models: dict[int, str] | None = None) -> Path:
    """The puppet's fake bus; servo 1 starts below its lower limit and servo 2 above its upper
    one. ``models``: servo id -> another model for it."""
    text = fakebus_toml(PUPPET)
    s1, s2 = PUPPET.servos[0], PUPPET.servos[1]
    blocks = text.split("[[servo]]")
    blocks[1] = re.sub(r"start_position = \d+", f"start_position = {s1.min_ticks - 100}", blocks[1])
    blocks[2] = re.sub(r"start_position = \d+", f"start_position = {s2.max_ticks + 100}", blocks[2])
    for sid, model in (models or {}).items():
        blocks[sid] = re.sub(r'model = "\w+"', f'model = "{model}"', blocks[sid])
    path = tmp_path / "fb.toml"
    path.write_text("[[servo]]".join(blocks))
    return path


def _started(puppet: Path, port: str, one_by_one: bool, monkeypatch: pytest.MonkeyPatch) -> ServoNode:
    node = ServoNode("servo", ServoServiceConfig(puppet=str(puppet), port=port, latency_timer_ms=8))
    if one_by_one:
        from hw.dynamixel.sdk_bus import DynamixelBus

        monkeypatch.setattr(DynamixelBus, "bring_up", lambda self, specs: {})
    node.start(0)
    return node


def _registers(node: ServoNode) -> dict[int, dict[str, int]]:
    assert node.bus is not None
    return {s.id: {k: node.bus.read(s.id, a) for k, a in REGISTERS.items()} for s in PUPPET.servos}  # type: ignore[misc]


def test_group_bring_up_leaves_every_register_as_one_by_one_does_in_a_few_round_trips(
    tmp_path: Path, puppet_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = _bus_config(tmp_path)
    seen: dict[bool, tuple[dict[int, dict[str, int]], int, list[str]]] = {}
    for one_by_one in (False, True):
        with running_fakebus(servos=len(PUPPET.ids), config=str(cfg)) as fb, monkeypatch.context() as mp:
            node = _started(puppet_path, fb.port, one_by_one, mp)
            try:
                assert node.bus is not None
                transactions = node.bus.stats.transactions
                seen[one_by_one] = (_registers(node), transactions, [s.status for s in node.servos])
            finally:
                node.close(0)
    group, one = seen[False], seen[True]
    assert group[2] == one[2] == ["ok"] * len(PUPPET.servos)
    assert group[0] == one[0]
    # ... and the registers are what the puppet file asks for.
    units = watchdog_units(WATCHDOG_MS)
    for s in PUPPET.servos:
        r = group[0][s.id]
        assert (r["min position"], r["max position"]) == (s.min_ticks, s.max_ticks)
        assert r["torque"] == 1 and r["watchdog"] == units and r["return delay"] == 0
    # Torque on holds a servo where it stands, inside its limits or not (the loop then brings it
    # in under the rate limit): nothing jumps.
    assert group[0][1]["goal"] == PUPPET.servos[0].min_ticks - 100
    assert group[0][2]["goal"] == PUPPET.servos[1].max_ticks + 100
    # Packets (7 of them waiting for replies) whatever the number of servos, against about
    # twenty per servo.
    assert group[1] <= 20 < 15 * len(PUPPET.servos) <= one[1], (group[1], one[1])


def test_a_servo_the_group_cannot_bring_up_is_left_to_the_one_by_one_path(
    tmp_path: Path, puppet_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """Another model (never driven), an absent servo (retried later), a latched hardware
    error (the group leaves it; one by one brings it up and the loop's policy reboots it):
    each is named in the log, and the rest are driven."""
    caplog.set_level(logging.INFO, logger="services.servo")
    assert PUPPET.servos[3].model == "XM430-W350"
    cfg = _bus_config(tmp_path, {4: "xl430"})
    with running_fakebus(servos=len(PUPPET.ids), config=str(cfg), fault_absent=[5]) as fb:
        node = _started(puppet_path, fb.port, False, monkeypatch)
        try:
            status = {s.spec.id: s.status for s in node.servos}
            assert node.bus is not None
            transactions = node.bus.stats.transactions
            torque4 = node.bus.read(4, ADDR_TORQUE_ENABLE)
        finally:
            node.close(0)
    assert status[4] == "wrong_model" and status[5] == "absent"
    assert all(v == "ok" for k, v in status.items() if k not in (4, 5)), status
    assert torque4 == 0  # another model is never driven
    assert transactions < 50, transactions  # the other ten came up together
    assert "servo 5 (trunk_mid_pitch) does not answer" in caplog.text
    assert re.search(r"servo 4 \(\w+\) is model \d+, the puppet file says", caplog.text)


def test_a_big_puppet_comes_up_in_packets_the_sdk_takes() -> None:
    """40 servos: one group read of the configuration block would be a reply of over 2 kB, which
    the SDK refuses (1024 bytes at most) and which would cost a fallback and its timeout; split,
    every read is a fast sync read and every servo comes up. The same for telemetry."""
    import dataclasses

    from hw.dynamixel.sdk_bus import DynamixelBus

    xl = next(s for s in PUPPET.servos if s.model == "XL430-W250")
    specs = [dataclasses.replace(xl, id=i) for i in range(1, 41)]
    with running_fakebus(servos=40) as fb:
        bus = DynamixelBus(fb.port, PUPPET.bus.baud, latency_timer_ms=8)
        bus.open()
        try:
            up = bus.bring_up(specs)
            torque = {i: bus.read(i, ADDR_TORQUE_ENABLE) for i in (1, 20, 40)}
            # The loop's telemetry block (21 bytes a servo: over 1 kB for 40) likewise.
            tel = bus.read_telemetry(range(1, 41))
        finally:
            bus.close()
    assert sorted(up) == list(range(1, 41))
    assert bus.stats.fast_read_fallbacks == 0 and bus.stats.errors == 0, bus.stats.as_dict()
    assert torque == {1: 1, 20: 1, 40: 1}
    assert tel.method == "fast_sync_read" and sorted(tel.readings) == list(range(1, 41)), tel


def test_a_restart_keeps_configured_servos_holding_and_unlocks_only_what_it_writes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A service that comes back finds its servos configured and holding, torque on: their torque
    must stay on (off, a loaded limb sags). Only a servo whose EEPROM must change (servo 3: the
    puppet file's limit moved) has its torque off for the write, and comes back on."""
    import dataclasses

    from hw.dynamixel.sdk_bus import DynamixelBus

    writes: list[tuple[tuple[int, int], dict[int, object]]] = []
    sync_write = DynamixelBus._sync_write

    def record(self: DynamixelBus, address: tuple[int, int], data: dict[int, object]) -> bool:
        writes.append((address, dict(data)))
        return sync_write(self, address, data)  # type: ignore[arg-type]

    moved = [dataclasses.replace(s, max_ticks=s.max_ticks - 10) if s.id == 3 else s for s in PUPPET.servos]
    with running_fakebus(servos=len(PUPPET.ids), config=str(_bus_config(tmp_path))) as fb:
        runs = []
        for specs in (PUPPET.servos, PUPPET.servos, moved):
            bus = DynamixelBus(fb.port, PUPPET.bus.baud, latency_timer_ms=8)
            bus.open()
            writes.clear()
            with monkeypatch.context() as mp:
                mp.setattr(DynamixelBus, "_sync_write", record)
                up = bus.bring_up(specs)
            torque = {i: bus.read(i, ADDR_TORQUE_ENABLE) for i in PUPPET.ids}
            max3 = bus.read(3, ADDR_MAX_POSITION)
            bus.close()  # as a killed service leaves them: torque on
            runs.append((sorted(up), list(writes), torque, max3))
    eeprom = {ADDR_RETURN_DELAY, ADDR_OPERATING_MODE, ADDR_VELOCITY_LIMIT, (ADDR_MAX_POSITION[0], 8)}

    def torque_off(ws: list[tuple[tuple[int, int], dict[int, object]]]) -> set[int]:
        return {i for a, d in ws if a == ADDR_TORQUE_ENABLE for i, v in d.items() if v == 0}

    (up1, w1, t1, _), (up2, w2, t2, _), (up3, w3, t3, max3) = runs
    assert up1 == up2 == up3 == sorted(PUPPET.ids)
    assert torque_off(w1) == set(PUPPET.ids)  # fresh servos: all configured
    assert torque_off(w2) == set() and not [a for a, _ in w2 if a in eeprom]  # the restart
    assert torque_off(w3) == {3} and {i for a, d in w3 if a in eeprom for i in d} == {3}
    assert max3 == PUPPET.servos[2].max_ticks - 10
    assert t1 == t2 == t3 == dict.fromkeys(PUPPET.ids, 1)
